"""A cache of one generalist output per dataset frame, for training the specialist.

Running the generalist (a VLA) is by far the most expensive part of dual training; its output for a
frame only depends on the frame's images and instruction, so it is computed once
(:func:`robodual.training.cache_generalist.cache_generalist`) and read back here at every
specialist step.

Layout::

    CACHE/cache_info.json             format version, fingerprints, shapes, dtype, shards, complete flag
    CACHE/shard-00000.safetensors     actions (n, k_g, A) float32, latents (n, L_shard, D) float16/32,
                                      latents_mask (n, L_shard) bool, index (n,) int64
    CACHE/shard-00001.safetensors     ...

Frames are keyed by their *global frame index*: the row of the frame in
``LeRobotDataset.load_columns()`` (episodes in ``dataset_from_index`` order), which is the ``frame``
that :class:`robodual.data.sampler.ChunkSampler` hands out and, for any complete LeRobot dataset, its
``index`` column. ``(episode_index, frame_index)`` maps to it through the episode offsets stored in
cache_info.json (:meth:`GeneralistCache.global_index`).

Shards hold consecutive frame ranges and are committed one at a time: the shard is written to a
temporary file and moved into place with ``os.replace``, then cache_info.json (the commit point) is
atomically rewritten to list it. A killed caching run therefore leaves every listed shard complete;
:class:`GeneralistCacheWriter` resumes after the last listed shard (and deletes anything unlisted).
Each shard pads its latents to its own longest sequence; the reader pads to the longest over all
shards (``max_latents``), masks marking padding False.

This module holds no model code (numpy, torch, safetensors, json only), so the data side can use it.
"""

from __future__ import annotations

import hashlib
import json
import mmap
import os
import re
import struct
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.numpy import save_file

from ..atomic import atomic_write_json, json_default, temp_path
from ..records import GeneralistOutput

__all__ = [
    "CACHE_FORMAT",
    "CACHE_FORMAT_VERSION",
    "INFO_NAME",
    "GeneralistCache",
    "GeneralistCacheWriter",
    "dataset_fingerprint",
]

CACHE_FORMAT = "robodual-generalist-cache"
CACHE_FORMAT_VERSION = 1
INFO_NAME = "cache_info.json"
SHARD_PATTERN = "shard-{:05d}.safetensors"
_SHARD_RE = re.compile(r"shard-\d{5,}\.safetensors$")
_LATENT_DTYPES = {"float16": np.float16, "float32": np.float32}
_ST_DTYPES = {
    "F16": np.float16, "F32": np.float32, "F64": np.float64, "BOOL": np.bool_,
    "U8": np.uint8, "I8": np.int8, "I32": np.int32, "I64": np.int64,
}
_TENSORS = ("actions", "latents", "latents_mask", "index")


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def _canonical(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=json_default).encode()


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _to_numpy(x, what: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach()
        if x.dtype == torch.bfloat16:
            x = x.float()
        return x.cpu().numpy()
    if isinstance(x, np.ndarray):
        return x
    raise TypeError(f"{what} must be a torch.Tensor or numpy array, got {type(x).__name__}")


def _open_dataset(dataset):
    if isinstance(dataset, (str, os.PathLike)):
        from .lerobot_format import LeRobotDataset  # data code, no models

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
    ds = _open_dataset(dataset)
    eps = []
    for e in _sorted_episodes(ds):
        st = ds.episode_stats(int(e["episode_index"]))
        eps.append({"meta": e, "stats": st})
    fields = {
        "codebase_version": ds.info.get("codebase_version"),
        "total_frames": int(ds.num_frames),
        "total_episodes": int(ds.num_episodes),
        "features_hash": _sha256(_canonical(
            {k: {kk: vv for kk, vv in ft.items() if kk != "info"} for k, ft in ds.features.items()}
        )),
        "tasks_hash": _sha256(_canonical(list(ds.tasks))),
        "episodes_hash": _sha256(_canonical(eps)),
    }
    return {"hash": _sha256(_canonical(fields)), "root": str(Path(ds.root).resolve()), **fields}


def _episode_table(dataset) -> dict[str, list[int]]:
    eps = _sorted_episodes(dataset)
    lengths = [int(e["length"]) for e in eps]
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int).tolist() if eps else []
    return {"episode_index": [int(e["episode_index"]) for e in eps], "start": starts, "length": lengths}


def _describe_mismatch(stored: dict, current: dict) -> str:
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


def _load_info(path: Path) -> dict:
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


# ----------------------------------------------------------------------------------------------
# writer
# ----------------------------------------------------------------------------------------------
class GeneralistCacheWriter:
    """Appends generalist outputs, frame after frame in global-index order, as committed shards.

    ``GeneralistCacheWriter(path, generalist_fingerprint=..., dataset=...)`` opens (or creates) the
    cache in ``path``. It refuses, before writing anything, when ``path`` holds a cache made by
    another generalist or for another dataset, or is a non-empty folder that is not a cache. With
    ``resume=True`` an unfinished cache for the same generalist and dataset continues after its last
    committed shard (:attr:`next_frame`); with ``resume=False`` its shards are deleted first.

    ``add(actions, latents, latents_mask)`` buffers a batch (torch or numpy; (B, k_g, A),
    (B, L, D), (B, L)) and commits a shard every ``shard_frames`` frames; ``flush()`` commits what
    is buffered; ``finish()`` commits the rest and marks the cache complete once every frame is in.
    ``close()`` (also on leaving a ``with`` block) discards an uncommitted buffer.

    ``latents_dtype``: "float16" (half the disk and page cache; values beyond float16's range are
    refused) or "float32"; None keeps the dtype of the cache being resumed (float16 for a new one).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        generalist_fingerprint: str,
        dataset,
        shard_frames: int = 2048,
        latents_dtype: str | None = None,
        resume: bool = True,
    ):
        if not isinstance(generalist_fingerprint, str) or not generalist_fingerprint:
            raise ValueError("generalist_fingerprint must be a non-empty string")
        if int(shard_frames) <= 0:
            raise ValueError(f"shard_frames must be > 0, got {shard_frames}")
        if latents_dtype is not None and latents_dtype not in _LATENT_DTYPES:
            raise ValueError(f"latents_dtype must be one of {sorted(_LATENT_DTYPES)}, got {latents_dtype!r}")
        self.path = Path(path)
        self.shard_frames = int(shard_frames)
        ds = _open_dataset(dataset)
        dfp = dataset_fingerprint(ds)
        if dfp["total_frames"] == 0:
            raise ValueError(f"dataset {ds.root} has no frames to cache")

        existing = None
        if self.path.exists():
            if not self.path.is_dir():
                raise ValueError(f"generalist cache path {self.path} exists and is not a directory")
            if (self.path / INFO_NAME).exists():
                existing = _load_info(self.path)
                existing_raw = _canonical(existing)
            else:
                foreign = [p.name for p in self.path.iterdir() if not p.name.startswith(".")]
                if foreign:
                    raise ValueError(
                        f"{self.path} is not empty and holds no generalist cache ({INFO_NAME} is missing; "
                        f"found {sorted(foreign)[:5]}); refusing to write into it: choose an empty or new folder"
                    )
        if existing is not None:
            if existing.get("generalist_fingerprint") != generalist_fingerprint:
                raise ValueError(
                    f"{self.path} holds a generalist cache made by another generalist (fingerprint "
                    f"{existing.get('generalist_fingerprint')!r}, this one is {generalist_fingerprint!r}); "
                    "refusing to overwrite it: choose another output folder or delete that one"
                )
            stored = existing.get("dataset", {})
            if stored.get("hash") != dfp["hash"]:
                raise ValueError(
                    f"{self.path} holds a generalist cache for another dataset "
                    f"({stored.get('root')!r}; {_describe_mismatch(stored, dfp)}); "
                    "refusing to overwrite it: choose another output folder or delete that one"
                )
            old_dtype = existing["latents_dtype"]
            if resume and latents_dtype is not None and existing["shards"] and old_dtype != latents_dtype:
                raise ValueError(
                    f"{self.path}: the cache being resumed stores latents as {existing['latents_dtype']}, "
                    f"not {latents_dtype}; pass latents_dtype={existing['latents_dtype']!r}, or resume=False to redo it"
                )

        # --- nothing has been written up to here ---
        self.path.mkdir(parents=True, exist_ok=True)
        if existing is not None and resume:
            info = existing
            if not info["shards"]:
                info["latents_dtype"] = latents_dtype or info.get("latents_dtype") or "float16"
            info["dataset"] = dfp  # the same content; refresh root if it moved
            if info["complete"] and info["shards"] and int(info["shards"][-1]["stop"]) != info["total_frames"]:
                info["complete"] = False
        else:
            info = {
                "format": CACHE_FORMAT,
                "format_version": CACHE_FORMAT_VERSION,
                "generalist_fingerprint": generalist_fingerprint,
                "dataset": dfp,
                "total_frames": dfp["total_frames"],
                "episodes": _episode_table(ds),
                "k_g": None,
                "action_dim": None,
                "latent_dim": None,
                "max_latents": 0,
                "latents_dtype": latents_dtype or "float16",
                "shards": [],
                "complete": False,
            }
        for s in info["shards"]:
            if not (self.path / s["file"]).is_file():
                raise ValueError(
                    f"generalist cache {self.path}: listed shard {s['file']} is missing; delete the folder "
                    "or pass resume=False to recompute it"
                )
        self.info = info
        self._np_dtype = _LATENT_DTYPES[info["latents_dtype"]]
        self._buf: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._buffered = 0
        if info is not existing or _canonical(info) != existing_raw:
            atomic_write_json(self.info, self.path / INFO_NAME)  # before deleting what it no longer lists
        listed = {s["file"] for s in info["shards"]}
        for p in self.path.iterdir():  # leftovers of a killed run: temp files, unlisted shards
            if p.is_file() and ((p.name.startswith(".") and p.name.endswith(".tmp"))
                                or (_SHARD_RE.match(p.name) and p.name not in listed)):
                p.unlink()

    # -- state -----------------------------------------------------------------------------------
    @property
    def total_frames(self) -> int:
        return int(self.info["total_frames"])

    @property
    def committed_frames(self) -> int:
        return int(self.info["shards"][-1]["stop"]) if self.info["shards"] else 0

    @property
    def next_frame(self) -> int:
        """Global index of the next frame :meth:`add` expects."""
        return self.committed_frames + self._buffered

    @property
    def complete(self) -> bool:
        return bool(self.info["complete"])

    # -- writing ---------------------------------------------------------------------------------
    def add(self, actions, latents, latents_mask, *, start: int | None = None) -> None:
        """Buffer the outputs for frames ``next_frame .. next_frame + B - 1`` (``start``: checked)."""
        if self.complete:
            raise RuntimeError(f"generalist cache {self.path} is complete; nothing more can be added")
        if start is not None and int(start) != self.next_frame:
            raise ValueError(f"add: got frames from {start}, but the cache expects frame {self.next_frame} next")
        a = _to_numpy(actions, "actions")
        z = _to_numpy(latents, "latents")
        m = _to_numpy(latents_mask, "latents_mask")
        if a.ndim != 3 or z.ndim != 3 or m.ndim != 2:
            raise ValueError(
                f"add: expected actions (B, k_g, A), latents (B, L, D), latents_mask (B, L); got "
                f"{a.shape}, {z.shape}, {m.shape}"
            )
        B = a.shape[0]
        if z.shape[0] != B or m.shape != z.shape[:2]:
            raise ValueError(f"add: inconsistent shapes actions {a.shape}, latents {z.shape}, mask {m.shape}")
        if B == 0:
            return
        if self.next_frame + B > self.total_frames:
            raise ValueError(f"add: {B} frames from {self.next_frame} overrun the dataset's {self.total_frames}")
        for key, got in (("k_g", a.shape[1]), ("action_dim", a.shape[2]), ("latent_dim", z.shape[2])):
            want = self.info[key]
            if want is None:
                self.info[key] = int(got)
            elif int(got) != want:
                raise ValueError(f"add: {key} {got} differs from the cache's {want}")
        if not np.isfinite(a).all():
            raise ValueError("add: generalist actions contain NaN or inf")
        if not np.isfinite(z).all():
            raise ValueError("add: generalist latents contain NaN or inf")
        a = a.astype(np.float32, copy=True)
        with np.errstate(over="ignore"):
            zc = z.astype(self._np_dtype, copy=True)
        if self._np_dtype == np.float16 and not np.isfinite(zc).all():
            raise ValueError(
                f"add: latents exceed float16's range (max |value| {float(np.abs(z).max()):.4g} > 65504); "
                "cache them with latents_dtype='float32'"
            )
        m = m.astype(np.bool_, copy=True)
        # queue, splitting at shard boundaries
        pos = 0
        while pos < B:
            take = min(B - pos, self.shard_frames - self._buffered)
            self._buf.append((a[pos:pos + take], zc[pos:pos + take], m[pos:pos + take]))
            self._buffered += take
            pos += take
            if self._buffered == self.shard_frames:
                self.flush()

    def flush(self) -> None:
        """Commit the buffered frames as one shard (no-op when nothing is buffered)."""
        if not self._buffered:
            return
        n = self._buffered
        L = max(z.shape[1] for _, z, _ in self._buf)
        D = self.info["latent_dim"]
        actions = np.concatenate([a for a, _, _ in self._buf])
        latents = np.zeros((n, L, D), dtype=self._np_dtype)
        mask = np.zeros((n, L), dtype=np.bool_)
        row = 0
        for _, z, m in self._buf:
            latents[row:row + len(z), : z.shape[1]] = z
            mask[row:row + len(z), : m.shape[1]] = m
            row += len(z)
        start = self.committed_frames
        index = np.arange(start, start + n, dtype=np.int64)
        number = len(self.info["shards"])
        name = SHARD_PATTERN.format(number)
        final = self.path / name
        tmp = temp_path(final)
        try:
            save_file(
                {"actions": actions, "latents": latents, "latents_mask": mask, "index": index}, str(tmp),
                metadata={"format": CACHE_FORMAT, "start": str(start), "stop": str(start + n)},
            )
            _fsync_file(tmp)
            os.replace(tmp, final)
        finally:
            if tmp.exists():
                tmp.unlink()
        self.info["shards"].append({"file": name, "start": start, "stop": start + n, "latents_len": L})
        self.info["max_latents"] = max(int(self.info["max_latents"]), L)
        atomic_write_json(self.info, self.path / INFO_NAME)  # the commit point
        self._buf, self._buffered = [], 0

    def finish(self) -> dict:
        """Commit the rest; mark the cache complete (every dataset frame must be in). Returns the info."""
        self.flush()
        if self.committed_frames != self.total_frames:
            raise ValueError(
                f"finish: the cache holds {self.committed_frames} of the dataset's {self.total_frames} frames"
            )
        if not self.info["complete"]:
            self.info["complete"] = True
            atomic_write_json(self.info, self.path / INFO_NAME)
        return self.info

    def close(self) -> None:
        """Drop uncommitted frames (the cache stays resumable from its last shard)."""
        self._buf, self._buffered = [], 0

    def __enter__(self) -> GeneralistCacheWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return (f"GeneralistCacheWriter({str(self.path)!r}, frames={self.committed_frames}/{self.total_frames}, "
                f"shards={len(self.info['shards'])})")


# ----------------------------------------------------------------------------------------------
# reader
# ----------------------------------------------------------------------------------------------
class _Shard:
    """One shard file memory-mapped once (one mmap, one descriptor), its tensors as numpy views."""

    def __init__(self, path: Path):
        self.path = path
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(8)
            if len(head) < 8:
                raise ValueError(f"generalist cache shard {path} is truncated")
            (n,) = struct.unpack("<Q", head)
            if n > size - 8:
                raise ValueError(f"generalist cache shard {path} is truncated or not safetensors")
            header = json.loads(f.read(n))
            self._mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        base = 8 + n
        self.arrays: dict[str, np.ndarray] = {}
        for key in _TENSORS:
            if key not in header:
                raise ValueError(f"generalist cache shard {path} lacks tensor {key!r}")
            h = header[key]
            dtype = np.dtype(_ST_DTYPES[h["dtype"]])
            shape = tuple(int(s) for s in h["shape"])
            b, e = (int(o) for o in h["data_offsets"])
            count = int(np.prod(shape))
            if e - b != count * dtype.itemsize or base + e > size:
                raise ValueError(f"generalist cache shard {path}: tensor {key!r} is truncated or inconsistent")
            if count == 0:
                self.arrays[key] = np.zeros(shape, dtype)
            else:
                self.arrays[key] = np.frombuffer(self._mm, dtype=dtype, count=count, offset=base + b).reshape(shape)

    def close(self) -> None:
        self.arrays = {}
        try:
            self._mm.close()
        except BufferError:  # a caller still holds a view; the map goes with it
            pass


class GeneralistCache:
    """Reads a generalist cache: batches of records for arbitrary global frame indices.

    ``get(indices)`` -> :class:`GeneralistOutput` with actions (B, k_g, A) float32, latents
    (B, max_latents, D) in the stored dtype (or ``latents_dtype``) and latents_mask (B, max_latents)
    bool; ``trim=True`` drops trailing columns that are padding in every row of the batch.
    ``get_numpy`` returns the same as numpy arrays (plus ``index``). Shards are memory-mapped on
    first use (the OS page cache holds them; nothing is loaded up front) and the reader pickles
    without its maps, so DataLoader workers reopen their own.

    ``check(generalist_fingerprint, dataset)`` raises ValueError unless the cache is complete and was
    made by that generalist for that dataset.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not (self.path / INFO_NAME).is_file():
            raise FileNotFoundError(f"{self.path} is not a generalist cache ({INFO_NAME} is missing)")
        self.info = _load_info(self.path)
        shards = self.info["shards"]
        self._starts = np.array([int(s["start"]) for s in shards], dtype=np.int64)
        self._stops = np.array([int(s["stop"]) for s in shards], dtype=np.int64)
        if len(shards) and (self._starts[0] != 0 or np.any(self._starts[1:] != self._stops[:-1])):
            raise ValueError(f"generalist cache {self.path}: shards do not cover consecutive frames from 0")
        self._lens = [int(s["latents_len"]) for s in shards]
        self._open: list[_Shard | None] = [None] * len(shards)
        self._lat_dtype = np.dtype(_LATENT_DTYPES[self.info["latents_dtype"]])
        ep = self.info["episodes"]
        self._ep_start = {int(e): int(s) for e, s in zip(ep["episode_index"], ep["start"])}
        self._ep_len = {int(e): int(n) for e, n in zip(ep["episode_index"], ep["length"])}

    # -- description -----------------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        """Frames present (all of the dataset's once complete)."""
        return int(self._stops[-1]) if len(self._stops) else 0

    @property
    def total_frames(self) -> int:
        return int(self.info["total_frames"])

    @property
    def complete(self) -> bool:
        return bool(self.info["complete"]) and self.num_frames == self.total_frames

    @property
    def generalist_fingerprint(self) -> str:
        return self.info["generalist_fingerprint"]

    @property
    def k_g(self) -> int:
        return int(self.info["k_g"])

    @property
    def action_dim(self) -> int:
        return int(self.info["action_dim"])

    @property
    def latent_dim(self) -> int:
        return int(self.info["latent_dim"])

    @property
    def max_latents(self) -> int:
        return int(self.info["max_latents"])

    @property
    def latents_dtype(self) -> str:
        return self.info["latents_dtype"]

    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        return (f"GeneralistCache({str(self.path)!r}, frames={self.num_frames}/{self.total_frames}, "
                f"k_g={self.info['k_g']}, A={self.info['action_dim']}, L<={self.max_latents}, "
                f"D={self.info['latent_dim']}, {self.latents_dtype}, complete={self.complete})")

    # -- validation ------------------------------------------------------------------------------
    def check(self, generalist_fingerprint: str, dataset) -> None:
        """Raise ValueError unless complete and made by ``generalist_fingerprint`` for ``dataset``."""
        if self.generalist_fingerprint != generalist_fingerprint:
            raise ValueError(
                f"generalist cache {self.path} was made by another generalist (fingerprint "
                f"{self.generalist_fingerprint!r}, expected {generalist_fingerprint!r}); recompute it "
                "with cache_generalist for this generalist"
            )
        stored = self.info.get("dataset", {})
        current = dataset_fingerprint(dataset)
        if stored.get("hash") != current["hash"]:
            raise ValueError(
                f"generalist cache {self.path} was made for another dataset ({stored.get('root')!r}, not "
                f"{current['root']!r}: {_describe_mismatch(stored, current)}); recompute it for this dataset"
            )
        if not self.complete:
            raise ValueError(
                f"generalist cache {self.path} is incomplete ({self.num_frames} of {self.total_frames} "
                "frames); run cache_generalist again to resume it"
            )

    # -- lookup ----------------------------------------------------------------------------------
    def global_index(self, episode_index, frame_index) -> np.ndarray:
        """(episode_index, frame_index) pairs (broadcast) -> global frame indices (int64)."""
        ep, fr = np.broadcast_arrays(np.asarray(episode_index, dtype=np.int64), np.asarray(frame_index, dtype=np.int64))
        out = np.empty(ep.shape, dtype=np.int64)
        for e in np.unique(ep):
            if int(e) not in self._ep_start:
                raise IndexError(f"episode {int(e)} is not in the cached dataset")
            sel = ep == e
            f = fr[sel]
            if f.size and (f.min() < 0 or f.max() >= self._ep_len[int(e)]):
                raise IndexError(f"frame index out of range for episode {int(e)} (length {self._ep_len[int(e)]})")
            out[sel] = self._ep_start[int(e)] + f
        return out

    def _shard(self, i: int) -> _Shard:
        s = self._open[i]
        if s is None:
            s = self._open[i] = _Shard(self.path / self.info["shards"][i]["file"])
            n = self._stops[i] - self._starts[i]
            if s.arrays["index"].shape[0] != n or s.arrays["latents"].shape[1] != self._lens[i]:
                raise ValueError(f"generalist cache shard {s.path} does not match {INFO_NAME}")
        return s

    def get_numpy(self, indices, *, trim: bool = False) -> dict[str, np.ndarray]:
        """Like :meth:`get`, as numpy arrays: actions, latents, latents_mask, index."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        B = idx.shape[0]
        if B and (idx.min() < 0 or idx.max() >= self.num_frames):
            bad = idx[(idx < 0) | (idx >= self.num_frames)]
            raise IndexError(f"frame indices {bad[:5].tolist()} are not in the cache (frames 0..{self.num_frames - 1})")
        k, A, D = (int(self.info[x] or 0) for x in ("k_g", "action_dim", "latent_dim"))
        sid = np.searchsorted(self._stops, idx, side="right")
        groups = [(int(s), np.flatnonzero(sid == s)) for s in np.unique(sid)] if len(self._stops) > 1 else (
            [(0, np.arange(B))] if B else [])
        actions = np.empty((B, k, A), dtype=np.float32)
        mask = np.zeros((B, self.max_latents), dtype=np.bool_)
        rows_of = []
        for s, sel in groups:
            sh = self._shard(s)
            rows = idx[sel] - self._starts[s]
            rows_of.append((sh, sel, rows, self._lens[s]))
            actions[sel] = sh.arrays["actions"][rows]
            mask[sel, : self._lens[s]] = sh.arrays["latents_mask"][rows]
        L = self.max_latents
        if trim:
            cols = np.flatnonzero(mask.any(axis=0))
            L = int(cols[-1]) + 1 if cols.size else 0
            mask = mask[:, :L]
        if len(rows_of) == 1 and rows_of[0][3] >= L:  # one shard: gather straight into the output
            sh, _, rows, _ = rows_of[0]
            src = sh.arrays["latents"]
            latents = src[rows, :L] if L < src.shape[1] else src[rows]
        else:
            latents = np.zeros((B, L, D), dtype=self._lat_dtype)
            for sh, sel, rows, ls in rows_of:
                w = min(ls, L)
                latents[sel, :w] = sh.arrays["latents"][rows, :w]
        return {"actions": actions, "latents": latents, "latents_mask": np.ascontiguousarray(mask), "index": idx}

    def get(self, indices, *, latents_dtype: torch.dtype | None = None, trim: bool = False) -> GeneralistOutput:
        """Records of the frames with these global indices, as one batched GeneralistOutput."""
        b = self.get_numpy(indices, trim=trim)
        lat = torch.from_numpy(b["latents"])
        if latents_dtype is not None:
            lat = lat.to(latents_dtype)
        return GeneralistOutput(
            actions=torch.from_numpy(b["actions"]), latents=lat, latents_mask=torch.from_numpy(b["latents_mask"]),
        )

    def close(self) -> None:
        for s in self._open:
            if s is not None:
                s.close()
        self._open = [None] * len(self._open)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_open"] = [None] * len(self._open)
        return state

    def __enter__(self) -> GeneralistCache:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

