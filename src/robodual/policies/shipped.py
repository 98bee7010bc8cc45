"""Policies that ship with robodual as package data, loadable by name (e.g. the pretrained
generalist `tiny-mt50`) wherever a policy or generalist directory is accepted.

Each lives in `policies/shipped/<name>/`: a policy directory (config.json, normalization.json,
model.safetensors) plus its model card, `README.md` (what it was trained on, how long, on what
machine, what it reaches, the command that reproduces it) and `card.json` (the same facts as
data, with the sha256 of every file of the directory). A file whose hash does not match the card
is refused, never loaded.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from functools import lru_cache
from pathlib import Path

from ..generalist.fingerprint import MODEL_CARD_FILES

SHIPPED_DIR = Path(__file__).resolve().parent / "shipped"
CARD_JSON, CARD_MD = MODEL_CARD_FILES  # never part of a generalist's fingerprint


def shipped_names(root: Path | None = None) -> list[str]:
    """The names of the shipped policies."""
    root = SHIPPED_DIR if root is None else Path(root)
    return sorted(p.name for p in root.iterdir() if (p / CARD_JSON).is_file()) if root.is_dir() else []


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@lru_cache(maxsize=None)
def _verified(d: Path, stamp: tuple) -> None:
    card = read_card(d)
    files = card.get("files")
    if not isinstance(files, dict) or not files:
        raise ValueError(f"shipped policy {d.name}: {d / CARD_JSON} lists no files with their sha256")
    for name, digest in files.items():
        f = d / name
        if not f.is_file():
            raise ValueError(f"shipped policy {d.name}: {name} is missing from {d}")
        got = _sha256(f)
        if got != digest:
            raise ValueError(f"shipped policy {d.name}: {name} has sha256 {got[:16]}..., its card says "
                             f"{digest[:16]}...; the file is corrupt or was replaced, so it is not loaded")


def read_card(d: Path) -> dict:
    try:
        card = json.loads((Path(d) / CARD_JSON).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"shipped policy {Path(d).name}: cannot read its card {Path(d) / CARD_JSON}: {e}") from None
    if not isinstance(card, dict):
        raise ValueError(f"shipped policy {Path(d).name}: {Path(d) / CARD_JSON} is not a JSON object")
    return card


def shipped_policy_dir(name: str, root: Path | None = None) -> Path:
    """The verified directory of the shipped policy `name`; a ValueError naming the shipped ones
    for an unknown name, and for a file whose hash differs from the card."""
    root = SHIPPED_DIR if root is None else Path(root)
    names = shipped_names(root)
    if name not in names:
        raise ValueError(f"no shipped policy named {name!r}; shipped: {', '.join(names) or 'none'}")
    d = root / name
    stamp = tuple((p.name, p.stat().st_mtime_ns, p.stat().st_size) for p in sorted(d.iterdir()) if p.is_file())
    _verified(d, stamp)
    return d


def is_name(path: str | Path) -> bool:
    """Whether `path` reads as a shipped name rather than a path (one component, no suffix)."""
    s = str(path)
    return bool(s) and "/" not in s and "\\" not in s and not s.startswith(".") and not Path(s).exists()


def write_shipped(policy_dir: str | Path, name: str, card: dict, card_md: str, root: Path | None = None) -> Path:
    """Copy the policy directory `policy_dir` to `root/name` with its card (the sha256 of every
    file added to `card["files"]`); replaces an older one of that name."""
    from ..atomic import atomic_directory

    root = SHIPPED_DIR if root is None else Path(root)
    root.mkdir(parents=True, exist_ok=True)
    src = Path(policy_dir)
    with atomic_directory(root / name) as tmp:
        for f in sorted(src.iterdir()):
            if f.is_file():
                shutil.copy2(f, tmp / f.name)
        files = {f.name: _sha256(f) for f in sorted(tmp.iterdir()) if f.is_file()}
        (tmp / CARD_JSON).write_text(json.dumps({**card, "name": name, "files": files}, indent=2) + "\n")
        (tmp / CARD_MD).write_text(card_md)
    return root / name
