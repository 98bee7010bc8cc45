"""What both trainers read from a dataset: its feature keys, its cameras and its normalisation stats,
checked with errors that say what is wrong."""

from __future__ import annotations

import numpy as np

from ..data import LeRobotDataset
from ..data.stats import NormStats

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
