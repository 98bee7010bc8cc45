"""A stable hash of a saved generalist directory: what ties a cache or a dual-system
specialist to the exact generalist it was made with."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

__all__ = ["generalist_fingerprint"]

_FINGERPRINT_VERSION = b"robodual-generalist-fingerprint-v1\n"


def generalist_fingerprint(path: str | os.PathLike) -> str:
    """A stable hash of a saved generalist directory (what ``save_pretrained`` wrote), without loading it.

    Covers config.json (parsed and re-serialised canonically, so formatting does not matter) and the
    bytes of every other non-hidden file below ``path`` (weights, adapters, tokenizer files), each
    with its relative path. A base model named by path in the config (hf backend + LoRA) enters only
    through that path.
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
    files = sorted(
        p for p in root.rglob("*")
        if p.is_file() and p != config and not any(part.startswith(".") for part in p.relative_to(root).parts)
    )
    for p in files:
        rel = p.relative_to(root).as_posix()
        h.update(f"{rel}\0{p.stat().st_size}\0".encode())
        with open(p, "rb") as f:
            while chunk := f.read(1 << 22):
                h.update(chunk)
    return "sha256:" + h.hexdigest()
