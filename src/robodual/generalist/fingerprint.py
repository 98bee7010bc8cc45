"""A stable hash of a saved generalist directory: what ties a cache or a dual-system
specialist to the exact generalist it was made with."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

__all__ = ["MODEL_CARD_FILES", "generalist_fingerprint"]

_FINGERPRINT_VERSION = b"robodual-generalist-fingerprint-v1\n"

# A shipped policy's model card (policies/shipped.py): prose and measured facts about the
# generalist, not part of what it computes, so editing the card never changes its fingerprint.
MODEL_CARD_FILES = ("card.json", "README.md")


def generalist_fingerprint(path: str | os.PathLike) -> str:
    """A stable hash of a saved generalist directory (what ``save_pretrained`` wrote), without loading it.

    Covers config.json (parsed and re-serialised canonically, so formatting does not matter) and the
    bytes of every other non-hidden file below ``path`` (weights, adapters, tokenizer files), each
    with its relative path, except the model card at its top (`MODEL_CARD_FILES`). A base model
    named by path in the config (hf backend + LoRA) enters only through that path.

    A card may pin the fingerprint its files are known by (``card.json``'s ``fingerprint_pin``:
    ``{"files": <this function's value>, "fingerprint": <the pinned value>}``), so that results
    recorded before card files stopped counting keep their hashes; the pin applies only while the
    files still hash to ``files``.
    """
    root = Path(path)
    if not root.is_dir():
        raise ValueError(f"generalist_fingerprint: {root} is not a directory (a saved generalist)")
    config = root / "config.json"
    if not config.is_file():
        raise ValueError(f"generalist_fingerprint: {root} has no config.json; is it a saved generalist?")
    try:
        cfg = json.loads(config.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ValueError(f"generalist_fingerprint: {config} is not valid JSON: {e}") from None
    h = hashlib.sha256(_FINGERPRINT_VERSION)
    h.update(b"config.json\0" + json.dumps(cfg, sort_keys=True, separators=(",", ":")).encode() + b"\0")
    card = {root / name for name in MODEL_CARD_FILES}
    files = sorted(
        p for p in root.rglob("*")
        if p.is_file() and p != config and p not in card
        and not any(part.startswith(".") for part in p.relative_to(root).parts)
    )
    for p in files:
        rel = p.relative_to(root).as_posix()
        h.update(f"{rel}\0{p.stat().st_size}\0".encode())
        with open(p, "rb") as f:
            while chunk := f.read(1 << 22):
                h.update(chunk)
    fingerprint = "sha256:" + h.hexdigest()
    return _pinned(root / MODEL_CARD_FILES[0], fingerprint)


def _pinned(card: Path, fingerprint: str) -> str:
    if not card.is_file():
        return fingerprint
    try:
        pin = json.loads(card.read_text(encoding="utf-8")).get("fingerprint_pin")
    except (OSError, json.JSONDecodeError, AttributeError):
        return fingerprint  # an unreadable card is the loader's to refuse
    if isinstance(pin, dict) and pin.get("files") == fingerprint and isinstance(pin.get("fingerprint"), str):
        return pin["fingerprint"]
    return fingerprint
