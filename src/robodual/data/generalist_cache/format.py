"""What a generalist cache is on disk, shared by its reader and writer.

File names (``cache_info.json``, ``shard-NNNNN.safetensors``), the format name and version, the
tensors and latent dtypes a shard holds, reading and checking cache_info.json (:func:`load_info`),
and what identifies the dataset a cache was made for (:func:`dataset_fingerprint`, its episode
table, and how two fingerprints differ).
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
CACHE_FORMAT_VERSION = 1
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
    if info.get("format_version") != CACHE_FORMAT_VERSION:
        raise ValueError(
            f"generalist cache {path} has format version {info.get('format_version')!r}; this robodual "
            f"reads version {CACHE_FORMAT_VERSION}: recompute it (delete the folder and run the caching again)"
        )
    return info
