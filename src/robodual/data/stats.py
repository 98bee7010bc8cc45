"""Feature statistics in LeRobot's v3.0 layout, and the normalizer policies use.

Statistics follow what LeRobot stores in ``meta/stats.json`` and in the ``stats/<feature>/<stat>``
columns of ``meta/episodes/*.parquet``:

* keys ``min``, ``max``, ``mean``, ``std`` (population std), ``count`` and the quantiles
  ``q01``, ``q10``, ``q50``, ``q90``, ``q99``;
* a vector feature of shape ``(N, d)`` gets stats of shape ``(d,)``; a scalar per frame
  (``(N,)``) gets shape ``(1,)``; ``count`` is always shape ``(1,)`` (number of frames);
* an image feature ``(N, H, W, 3)`` uint8 gets per-channel stats of shape ``(3, 1, 1)`` scaled
  to ``[0, 1]``, and ``count`` is the number of frames that went in (LeRobot samples a subset
  of each episode's frames, see :func:`sample_indices`).

Aggregation over episodes (:func:`aggregate_stats`) is LeRobot's: count-weighted mean, pooled
variance, min of mins, max of maxes, count-weighted average of quantiles (an approximation, as in
LeRobot).

Quantiles here are exact (numpy's linear interpolation); LeRobot estimates them with a
5000-bin histogram, so values may differ in the last digits but mean the same thing.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np

DEFAULT_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(round(q * 100)):02d}" for q in DEFAULT_QUANTILES)
STAT_KEYS = ("min", "max", "mean", "std", "count", *QUANTILE_KEYS)

__all__ = [
    "DEFAULT_QUANTILES",
    "QUANTILE_KEYS",
    "STAT_KEYS",
    "NormStats",
    "aggregate_feature_stats",
    "aggregate_stats",
    "compute_stats",
    "image_stats_subsample",
    "sample_indices",
]


# ----------------------------------------------------------------------------------------------
# computing
# ----------------------------------------------------------------------------------------------
def estimate_num_samples(
    dataset_len: int, min_num_samples: int = 100, max_num_samples: int = 10_000, power: float = 0.75
) -> int:
    """How many frames of an episode LeRobot uses for image stats (same heuristic)."""
    if dataset_len < min_num_samples:
        min_num_samples = dataset_len
    return max(min_num_samples, min(int(dataset_len**power), max_num_samples))


def sample_indices(data_len: int) -> np.ndarray:
    """Evenly spaced frame indices used for per-episode image stats (LeRobot's choice)."""
    num = estimate_num_samples(data_len)
    return np.round(np.linspace(0, data_len - 1, num)).astype(np.int64)


def image_stats_subsample(images: np.ndarray) -> np.ndarray:
    """Frames (and, for large images, pixels) LeRobot would compute image stats on.

    ``images``: ``(T, H, W, C)`` uint8. Returns ``(n, h, w, C)``. Images of 300 px or more per side are
    strided down to about 150 px, as LeRobot's ``auto_downsample_height_width`` does.
    """
    images = np.asarray(images)
    sub = images[sample_indices(len(images))]
    _, h, w, _ = sub.shape
    if max(h, w) >= 300:
        factor = int(w / 150) if w > h else int(h / 150)
        sub = sub[:, ::factor, ::factor]
    return sub


def _quantiles_from_sorted_counts(counts: np.ndarray, qs) -> np.ndarray:
    """Exact np.quantile(..., method="linear") from a histogram of integer values 0..K-1."""
    cum = np.cumsum(counts)
    n = int(cum[-1])
    out = []
    for q in qs:
        pos = q * (n - 1)
        lo = int(math.floor(pos))
        frac = pos - lo
        v_lo = int(np.searchsorted(cum, lo, side="right"))
        v_hi = int(np.searchsorted(cum, min(lo + 1, n - 1), side="right"))
        out.append(v_lo + frac * (v_hi - v_lo))
    return np.asarray(out, dtype=np.float64)


def _image_stats(images: np.ndarray) -> dict[str, np.ndarray]:
    if images.ndim != 4:
        raise ValueError(f"image stats need an array (N, H, W, C), got shape {images.shape}")
    n, _, _, c = images.shape
    if images.dtype == np.uint8:
        flat = images.reshape(-1, c)
        stats: dict[str, list] = {k: [] for k in ("min", "max", "mean", "std", *QUANTILE_KEYS)}
        for ch in range(c):
            counts = np.bincount(flat[:, ch], minlength=256).astype(np.float64)
            vals = np.arange(256, dtype=np.float64)
            total = counts.sum()
            mean = (counts * vals).sum() / total
            var = (counts * (vals - mean) ** 2).sum() / total
            nz = np.nonzero(counts)[0]
            stats["min"].append(float(nz[0]))
            stats["max"].append(float(nz[-1]))
            stats["mean"].append(mean)
            stats["std"].append(math.sqrt(max(var, 0.0)))
            for key, qv in zip(QUANTILE_KEYS, _quantiles_from_sorted_counts(counts, DEFAULT_QUANTILES)):
                stats[key].append(qv)
        out = {k: np.asarray(v, dtype=np.float64).reshape(c, 1, 1) / 255.0 for k, v in stats.items()}
    else:
        # float images assumed already in [0, 1]
        flat = images.reshape(-1, c).astype(np.float64)
        out = {
            "min": flat.min(0),
            "max": flat.max(0),
            "mean": flat.mean(0),
            "std": flat.std(0),
        }
        qv = np.quantile(flat, DEFAULT_QUANTILES, axis=0)
        for i, key in enumerate(QUANTILE_KEYS):
            out[key] = qv[i]
        out = {k: v.reshape(c, 1, 1) for k, v in out.items()}
    ordered = {k: out[k] for k in ("min", "max", "mean", "std")}
    ordered["count"] = np.array([n], dtype=np.int64)
    for key in QUANTILE_KEYS:
        ordered[key] = out[key]
    return ordered


def compute_stats(array, *, is_image: bool | None = None) -> dict[str, np.ndarray]:
    """Stats of one feature over frames, in LeRobot's layout (see module docstring).

    ``array``: ``(N,)`` or ``(N, d)`` numeric (vector feature), or ``(N, H, W, 3)`` (image; uint8 in
    0..255 or float in [0, 1]). ``is_image=None`` treats a 4-D array as an image. The caller decides
    which frames go in (LeRobot uses :func:`image_stats_subsample` for images).
    """
    arr = np.asarray(array)
    if arr.ndim == 0 or arr.shape[0] == 0:
        raise ValueError(f"compute_stats needs at least one frame, got shape {arr.shape}")
    if is_image is None:
        is_image = arr.ndim == 4
    if is_image:
        return _image_stats(arr)
    if arr.dtype == np.bool_:
        arr = arr.astype(np.float64)
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"compute_stats needs numeric data, got dtype {arr.dtype}")
    n = arr.shape[0]
    x = arr.reshape(n, -1).astype(np.float64)
    stats = {
        "min": x.min(0),
        "max": x.max(0),
        "mean": x.mean(0),
        "std": x.std(0),
        "count": np.array([n], dtype=np.int64),
    }
    qv = np.quantile(x, DEFAULT_QUANTILES, axis=0)
    for i, key in enumerate(QUANTILE_KEYS):
        stats[key] = qv[i]
    return stats


# ----------------------------------------------------------------------------------------------
# aggregating
# ----------------------------------------------------------------------------------------------
def aggregate_feature_stats(stats_list: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Combine one feature's stats from several parts (episodes) as LeRobot's aggregate does."""
    if not stats_list:
        raise ValueError("aggregate_feature_stats needs at least one stats dict")
    means = np.stack([np.asarray(s["mean"], dtype=np.float64) for s in stats_list])
    variances = np.stack([np.asarray(s["std"], dtype=np.float64) ** 2 for s in stats_list])
    counts = np.array([float(np.asarray(s["count"]).reshape(-1)[0]) for s in stats_list])
    total = counts.sum()
    if total <= 0:
        raise ValueError("aggregate_feature_stats: total count is 0")
    w = counts.reshape(-1, *([1] * (means.ndim - 1)))
    total_mean = (means * w).sum(axis=0) / total
    total_var = ((variances + (means - total_mean) ** 2) * w).sum(axis=0) / total
    out = {
        "min": np.min(np.stack([np.asarray(s["min"], dtype=np.float64) for s in stats_list]), axis=0),
        "max": np.max(np.stack([np.asarray(s["max"], dtype=np.float64) for s in stats_list]), axis=0),
        "mean": total_mean,
        "std": np.sqrt(np.maximum(total_var, 0.0)),
        "count": np.array([int(round(total))], dtype=np.int64),
    }
    qkeys = [k for k in stats_list[0] if k.startswith("q") and k[1:].isdigit()]
    for key in qkeys:
        if all(key in s for s in stats_list):
            qv = np.stack([np.asarray(s[key], dtype=np.float64) for s in stats_list])
            out[key] = (qv * w).sum(axis=0) / total
    return out


def aggregate_stats(stats_list: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Aggregate ``[{feature: {stat: array}}, ...]`` (e.g. per-episode stats) into one dict.

    The result has the union of features; each feature is aggregated over the parts that have it.
    """
    keys: list[str] = []
    for stats in stats_list:
        for k in stats:
            if k not in keys:
                keys.append(k)
    return {k: aggregate_feature_stats([s[k] for s in stats_list if k in s]) for k in keys}


# ----------------------------------------------------------------------------------------------
# normalizing
# ----------------------------------------------------------------------------------------------
def _is_torch(x) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def _as_array(v) -> np.ndarray:
    if _is_torch(v):
        v = v.detach().cpu().numpy()
    return np.asarray(v, dtype=np.float64)


#: The min-max range floor of new statistics (see NormStats).
RANGE_FLOOR = 1e-4


@dataclass(eq=False)
class NormStats:
    """Per-dimension stats of one feature, and the normalization policies apply to it.

    ``mode="min_max"`` (default) maps ``[min, max]`` to ``[-1, 1]``; dimensions whose range is below
    ``eps``, the range floor, map to 0 and unnormalize back to their centre value: they were (nearly)
    constant in the data, and scaling by their tiny range would blow any deviation up (a range of
    2e-6 would map an input 1e-4 off to 100). The floor is ``RANGE_FLOOR`` (1e-4, as Diffusion
    Policy's ``range_eps``) for new statistics; it is saved with them, and statistics saved without
    it load with the 1e-8 they were made with, so existing checkpoints act the same.
    ``mode="mean_std"`` maps to ``(x - mean) / std`` (std guarded by ``eps``).

    ``normalize``/``unnormalize`` accept numpy arrays or torch tensors whose trailing dimensions
    broadcast against the stats, and return the same kind (torch: same device and dtype; numpy:
    the input's float dtype, float32 for integer input).
    """

    mean: np.ndarray
    std: np.ndarray
    min: np.ndarray
    max: np.ndarray
    mode: str = "min_max"
    eps: float = RANGE_FLOOR
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self):
        self.mean = _as_array(self.mean)
        self.std = _as_array(self.std)
        self.min = _as_array(self.min)
        self.max = _as_array(self.max)
        if self.mode not in ("min_max", "mean_std"):
            raise ValueError(f"NormStats mode must be 'min_max' or 'mean_std', got {self.mode!r}")
        shapes = {self.mean.shape, self.std.shape, self.min.shape, self.max.shape}
        if len(shapes) != 1:
            raise ValueError(
                f"NormStats arrays must share one shape, got mean {self.mean.shape}, std {self.std.shape}, "
                f"min {self.min.shape}, max {self.max.shape}"
            )

    # -- construction / serialization --------------------------------------------------------
    @classmethod
    def identity(cls, dim: int) -> NormStats:
        """Stats under which [-1, 1] maps to itself (min_max) and normalisation is the identity
        (mean_std): for models with random weights, in benchmarks and tests."""
        z = np.zeros(int(dim))
        return cls(mean=z, std=z + 1, min=z - 1, max=z + 1)

    @classmethod
    def from_stats(cls, stats: dict[str, Any], mode: str = "min_max", eps: float = RANGE_FLOOR) -> NormStats:
        """From one feature's stats dict (as in ``LeRobotDataset.stats[key]``)."""
        missing = [k for k in ("mean", "std", "min", "max") if k not in stats]
        if missing:
            raise ValueError(f"stats dict lacks {missing}; has {sorted(stats)}")
        return cls(stats["mean"], stats["std"], stats["min"], stats["max"], mode=mode, eps=eps)

    def to_dict(self) -> dict:
        return {
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "min": self.min.tolist(),
            "max": self.max.tolist(),
            "mode": self.mode,
            "eps": self.eps,
        }

    @classmethod
    def from_dict(cls, d: dict) -> NormStats:
        return cls(
            np.asarray(d["mean"], dtype=np.float64),
            np.asarray(d["std"], dtype=np.float64),
            np.asarray(d["min"], dtype=np.float64),
            np.asarray(d["max"], dtype=np.float64),
            mode=d.get("mode", "min_max"),
            eps=float(d["eps"]),  # a file saved before it was recorded: policies.pretrained.migrate
        )

    @property
    def shape(self) -> tuple[int, ...]:
        return self.mean.shape

    # -- math ----------------------------------------------------------------------------------
    def _params_np(self) -> dict[str, np.ndarray]:
        p = self._cache.get("np")
        if p is None:
            rng = self.max - self.min
            const = rng < self.eps
            p = {
                "min": self.min,
                "range": np.where(const, 1.0, rng),
                "const": const,
                "center": (self.min + self.max) / 2.0,
                "mean": self.mean,
                "std": np.maximum(self.std, self.eps),
            }
            self._cache["np"] = p
        return p

    def _params_like(self, x):
        p = self._params_np()
        if not _is_torch(x):
            return p
        import torch

        dtype = x.dtype if x.is_floating_point() else torch.float32
        key = ("torch", str(x.device), str(dtype))
        tp = self._cache.get(key)
        if tp is None:
            tp = {
                k: torch.as_tensor(v, device=x.device)
                if v.dtype == np.bool_
                else torch.as_tensor(v, dtype=dtype, device=x.device)
                for k, v in p.items()
            }
            self._cache[key] = tp
        return tp

    @staticmethod
    def _float(x):
        if _is_torch(x):
            import torch

            return x if x.is_floating_point() else x.to(torch.float32)
        x = np.asarray(x)
        return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float32)

    def _cast_np(self, x: np.ndarray, p: dict) -> dict:
        return {k: (v if v.dtype == np.bool_ else v.astype(x.dtype, copy=False)) for k, v in p.items()}

    def normalize(self, x):
        x = self._float(x)
        p = self._params_like(x)
        if not _is_torch(x):
            p = self._cast_np(x, p)
        if self.mode == "mean_std":
            return (x - p["mean"]) / p["std"]
        y = 2.0 * (x - p["min"]) / p["range"] - 1.0
        if _is_torch(x):
            import torch

            return torch.where(p["const"], torch.zeros_like(y), y)
        return np.where(p["const"], np.zeros((), dtype=y.dtype), y).astype(x.dtype, copy=False)

    def unnormalize(self, y):
        y = self._float(y)
        p = self._params_like(y)
        if not _is_torch(y):
            p = self._cast_np(y, p)
        if self.mode == "mean_std":
            return y * p["std"] + p["mean"]
        x = (y + 1.0) / 2.0 * p["range"] + p["min"]
        if _is_torch(y):
            import torch

            return torch.where(p["const"], p["center"], x)
        return np.where(p["const"], p["center"], x).astype(y.dtype, copy=False)
