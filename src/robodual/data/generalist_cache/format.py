"""What a generalist cache is on disk, shared by its reader and writer.

File names (``cache_info.json``, ``shard-NNNNN.safetensors``), the format name and version, the
tensors and latent dtypes a shard holds, reading and checking cache_info.json (:func:`load_info`),
what identifies the dataset a cache was made for (:func:`dataset_fingerprint`, its episode
table, and how two fingerprints differ), and which instruction phrasings it holds records for
(:func:`cache_phrasings`, :func:`phrasings_hash`).

Records: a cache holds ``records_per_frame`` (V) records per frame, record ``frame * V + slot``
being the generalist's output for the frame with the ``slot``-th phrasing of its task
(``phrasings[task][slot % len(phrasings[task])]``; slot 0 is always the task string). A cache made
for the task strings only has V = 1, and then a record is a frame, as in format version 1 (which
had no phrasings and still loads).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from ...atomic import json_default

CACHE_FORMAT = "robodual-generalist-cache"
CACHE_FORMAT_VERSION = 2
#: Format versions this robodual reads (1: one record per frame, for the task string).
READABLE_VERSIONS = (1, 2)
#: ``--phrasings`` modes: every training phrasing of each task, or the task string only.
PHRASINGS_MODES = ("all", "task")
INFO_NAME = "cache_info.json"
SHARD_PATTERN = "shard-{:05d}.safetensors"
SHARD_RE = re.compile(r"shard-\d{5,}\.safetensors$")
LATENT_DTYPES = {"float16": np.float16, "float32": np.float32}
TENSORS = ("actions", "latents", "latents_mask", "index")


def canonical_json(obj) -> bytes:
    """``obj`` as compact, key-sorted JSON bytes (what hashes and info comparisons use)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=json_default).encode()


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def open_dataset(dataset):
    """``dataset`` as a LeRobotDataset (a root path is opened; a dataset is returned as is)."""
    if isinstance(dataset, (str, os.PathLike)):
        from ..lerobot import LeRobotDataset  # data code, no models

        return LeRobotDataset(dataset)
    return dataset


def _sorted_episodes(dataset) -> list[dict]:
    return sorted(dataset.episodes, key=lambda e: int(e["dataset_from_index"]))


def dataset_fingerprint(dataset) -> dict[str, Any]:
    """What identifies a LeRobot dataset's content for the cache (``dataset``: LeRobotDataset or root).

    ``hash`` covers the codebase version, frame/episode counts, features, the task strings and the
    committed rows of meta/episodes (locations, lengths, tasks and per-episode stats, which change
    whenever a frame's data does). ``root`` is recorded but not hashed: a dataset copied or moved
    together with its cache keeps its cache.
    """
    ds = open_dataset(dataset)
    eps = []
    for e in _sorted_episodes(ds):
        st = ds.episode_stats(int(e["episode_index"]))
        eps.append({"meta": e, "stats": st})
    fields = {
        "codebase_version": ds.info.get("codebase_version"),
        "total_frames": int(ds.num_frames),
        "total_episodes": int(ds.num_episodes),
        "features_hash": _sha256(canonical_json(
            {k: {kk: vv for kk, vv in ft.items() if kk != "info"} for k, ft in ds.features.items()}
        )),
        "tasks_hash": _sha256(canonical_json(list(ds.tasks))),
        "episodes_hash": _sha256(canonical_json(eps)),
    }
    return {"hash": _sha256(canonical_json(fields)), "root": str(Path(ds.root).resolve()), **fields}


def episode_table(dataset) -> dict[str, list[int]]:
    """Each episode's index, first global frame index and length, in ``dataset_from_index`` order."""
    eps = _sorted_episodes(dataset)
    lengths = [int(e["length"]) for e in eps]
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int).tolist() if eps else []
    return {"episode_index": [int(e["episode_index"]) for e in eps], "start": starts, "length": lengths}


def describe_mismatch(stored: dict, current: dict) -> str:
    """How a cache's stored dataset fingerprint differs from the dataset's, for error messages."""
    diffs = []
    for key in ("codebase_version", "total_frames", "total_episodes", "features_hash", "tasks_hash",
                "episodes_hash"):
        if stored.get(key) != current.get(key):
            a, b = stored.get(key), current.get(key)
            if key.endswith("_hash"):
                diffs.append(key[: -len("_hash")] + " differ")
            else:
                diffs.append(f"{key} {a!r} (cache) vs {b!r} (dataset)")
    return "; ".join(diffs) or "fingerprints differ"


def load_info(path: Path) -> dict:
    """Read ``path``/cache_info.json; ValueError unless it is a cache of this format version."""
    info_path = path / INFO_NAME
    try:
        with open(info_path, encoding="utf-8") as f:
            info = json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"generalist cache {info_path} is not valid JSON: {e}") from None
    if not isinstance(info, dict) or info.get("format") != CACHE_FORMAT:
        raise ValueError(f"{info_path} is not a robodual generalist cache (format {info.get('format')!r})")
    if info.get("format_version") not in READABLE_VERSIONS:
        raise ValueError(
            f"generalist cache {path} has format version {info.get('format_version')!r}; this robodual "
            f"reads versions {list(READABLE_VERSIONS)}: recompute it (delete the folder and run the caching again)"
        )
    if info["format_version"] == 1:  # one record per frame, for the task string
        info.setdefault("records_per_frame", 1)
        info.setdefault("phrasings", None)
        info.setdefault("phrasings_hash", None)
        info.setdefault("total_records", info.get("total_frames"))
    return info


def cache_phrasings(dataset, mode: str) -> dict[str, list[str]]:
    """The phrasings a cache holds records for, per task string (in ``dataset.tasks`` order).

    ``mode`` "task": the task string only; "all": the task string first, then the task's other
    training phrasings (``dataset.phrasings()``, meta/robodual_phrasings.json) in their order.
    """
    if mode not in PHRASINGS_MODES:
        raise ValueError(f"phrasings must be one of {list(PHRASINGS_MODES)}, got {mode!r}")
    ds = open_dataset(dataset)
    if mode == "task":
        return {t: [t] for t in ds.tasks}
    table = ds.phrasings()
    return {t: [t, *(p for p in table[t] if p != t)] for t in ds.tasks}


def phrasings_hash(phrasings: dict[str, list[str]]) -> str:
    """What identifies a cache's phrasings (task strings, their phrasings and order)."""
    return _sha256(canonical_json(phrasings))


def records_per_frame(phrasings: dict[str, list[str]]) -> int:
    """V: the most phrasings of any task (records per frame of a cache holding ``phrasings``)."""
    return max((len(p) for p in phrasings.values()), default=1)


class CacheInfoFields:
    """The cache_info.json fields the reader and the writer both expose (from `self.info`)."""

    info: dict

    @property
    def total_frames(self) -> int:
        return int(self.info["total_frames"])

    @property
    def records_per_frame(self) -> int:
        """V: records per frame (1 for a cache of the task strings only)."""
        return int(self.info["records_per_frame"])

    @property
    def total_records(self) -> int:
        return int(self.info["total_records"])

    @property
    def phrasings(self) -> dict[str, list[str]] | None:
        """{task: [phrasing, ...]} the records were computed for, the task string first (None: a
        format-1 cache, task strings only)."""
        return self.info["phrasings"]
