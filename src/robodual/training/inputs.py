"""What both trainers read from a dataset: its feature keys, its cameras, its normalisation stats
(checked with errors that say what is wrong), and its columns for sampling."""

from __future__ import annotations

import numpy as np

from ..data import LeRobotDataset
from ..data.frame_store import FrameColumn, open_frame_store
from ..data.lerobot.schema import IMAGE_DTYPES
from ..data.stats import NormStats
from .config import TrainConfig
from .distributed import rank_and_world

STATE_KEY, ACTION_KEY = "observation.state", "action"


def dataset_image_keys(ds: LeRobotDataset, cameras: list[str] | None) -> list[str]:
    keys = ds.image_keys
    if not cameras:
        return keys
    out = []
    for cam in cameras:
        key = cam if cam.startswith("observation.") else f"observation.images.{cam}"
        if key not in keys:
            raise ValueError(f"camera {cam!r} is not in the dataset; it has {keys}")
        out.append(key)
    return out


def dataset_stats(ds: LeRobotDataset, keys: tuple[str, ...]) -> dict[str, NormStats]:
    """Normalisation stats of `keys` from the dataset's meta/stats.json, with errors that say what is wrong."""
    out = {}
    for key in keys:
        if key not in ds.stats:
            raise ValueError(f"dataset {ds.root}: meta/stats.json has no stats for {key!r}")
        try:
            out[key] = NormStats.from_stats(ds.stats[key])
        except (ValueError, TypeError) as e:
            raise ValueError(f"dataset {ds.root}: bad stats for {key!r} in meta/stats.json: {e}") from None
        for name in ("min", "max", "mean", "std"):
            if not np.all(np.isfinite(getattr(out[key], name))):
                raise ValueError(f"dataset {ds.root}: stats for {key!r} have a non-finite {name}")
    return out


def training_columns(ds: LeRobotDataset, keys: list[str], tc: TrainConfig) -> dict[str, np.ndarray | FrameColumn]:
    """The columns ``keys`` for a ChunkSampler: non-image features in memory (small), image features
    as ``tc.frame_store`` says (a FrameColumn of the disk store, or decoded into memory)."""
    keys = list(dict.fromkeys(keys))
    if tc.frame_store == "memory":
        return ds.load_columns(keys)
    image = [k for k in keys if ds.features.get(k, {}).get("dtype") in IMAGE_DTYPES]
    rank, _ = rank_and_world()
    store = open_frame_store(ds, image, tc.frame_store_dir, progress=None if rank == 0 else False)
    columns: dict = ds.load_columns([k for k in keys if k not in image])
    columns.update(store.columns)
    return {k: columns[k] for k in keys}
