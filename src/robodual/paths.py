"""Where robodual keeps files of its own outside any run or dataset directory: one user cache
directory, ``$XDG_CACHE_HOME/robodual`` (``~/.cache/robodual`` when the variable is unset), as the
XDG base-directory specification asks. Exported graphs, the pretraining recipes' runs and the frame
stores of read-only datasets live under it, each in its own sub-directory."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["user_cache_dir"]


def user_cache_dir(*parts: str) -> Path:
    """``<$XDG_CACHE_HOME or ~/.cache>/robodual/<parts...>`` (not created)."""
    base = os.environ.get("XDG_CACHE_HOME", "").strip()
    root = Path(base) if base and Path(base).is_absolute() else Path("~/.cache").expanduser()
    return root.joinpath("robodual", *parts)
