"""Part files of a sharded caching run: the batches one rank computed, before they join the cache.

In a caching run over several processes (torchrun), each rank but the first computes a contiguous
run of the cache's batches and writes them as part files into the cache's hidden ``.parts`` folder;
the first rank then adds them, batch by batch in record order, to its
:class:`~robodual.data.generalist_cache.GeneralistCacheWriter`, so the shards are exactly those a
single process writes. A part file holds whole batches as the generalist returned them (no
padding, no dtype conversion: the writer converts them when they are added, as it would in one
process) and is written atomically; the folder is removed once merged, and a new run deletes any
left by a killed one. cache_info.json never lists part files, so they never make a cache look
complete.
"""

from __future__ import annotations

import re
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save_file

from ...atomic import atomic_file

PARTS_DIR = ".parts"
PART_PATTERN = "rank-{:05d}-{:05d}.safetensors"
_KEY = re.compile(r"^(\d{12})/(actions|latents|latents_mask)$")


def parts_dir(cache_path: str | Path) -> Path:
    return Path(cache_path) / PARTS_DIR


def reset_parts(cache_path: str | Path) -> Path:
    """Delete a killed run's part files and create an empty parts folder; returns it."""
    d = parts_dir(cache_path)
    remove_parts(cache_path)
    d.mkdir(parents=True)
    return d


def remove_parts(cache_path: str | Path) -> None:
    shutil.rmtree(parts_dir(cache_path), ignore_errors=True)


class PartWriter:
    """Buffers one rank's batches and writes a part file every ``part_records`` records (and on
    :meth:`close`)."""

    def __init__(self, cache_path: str | Path, rank: int, part_records: int):
        self.dir = parts_dir(cache_path)
        self.rank, self.part_records = int(rank), max(1, int(part_records))
        self._buf: dict[str, np.ndarray] = {}
        self._n = 0
        self.files = 0

    def add(self, start: int, actions: np.ndarray, latents: np.ndarray, latents_mask: np.ndarray) -> None:
        """One batch of records from record ``start`` on (numpy arrays as the generalist returned them)."""
        key = f"{int(start):012d}"
        for name, arr in (("actions", actions), ("latents", latents), ("latents_mask", latents_mask)):
            self._buf[f"{key}/{name}"] = np.ascontiguousarray(arr)
        self._n += int(actions.shape[0])
        if self._n >= self.part_records:
            self._write()

    def _write(self) -> None:
        if not self._buf:
            return
        with atomic_file(self.dir / PART_PATTERN.format(self.rank, self.files)) as tmp:
            save_file(self._buf, str(tmp))
        self.files += 1
        self._buf, self._n = {}, 0

    def close(self) -> None:
        """Write what is buffered."""
        self._write()


def read_parts(cache_path: str | Path, rank: int) -> Iterator[tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
    """Rank ``rank``'s batches in record order: (start, actions, latents, latents_mask), one part file
    in memory at a time."""
    d = parts_dir(cache_path)
    k = 0
    while (path := d / PART_PATTERN.format(int(rank), k)).is_file():
        tensors = load_file(str(path))
        starts = sorted({m.group(1) for m in map(_KEY.match, tensors) if m})
        for s in starts:
            yield int(s), tensors[f"{s}/actions"], tensors[f"{s}/latents"], tensors[f"{s}/latents_mask"]
        del tensors
        k += 1
