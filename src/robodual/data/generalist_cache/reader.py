"""Reading a generalist cache: :class:`GeneralistCache` returns the records of any global frame indices.

Shards are memory-mapped on first use, one map per shard (:class:`_Shard` parses the safetensors
header itself, so a shard costs one descriptor and no up-front load); each shard's latents are padded
to its own longest sequence, and the reader pads every batch to the longest over all shards
(``max_latents``), the mask marking padding False.
"""

from __future__ import annotations

import json
import mmap
import os
import struct
from pathlib import Path

import numpy as np
import torch

from ...records import GeneralistOutput
from .format import (
    INFO_NAME,
    LATENT_DTYPES,
    TENSORS,
    CacheInfoFields,
    dataset_fingerprint,
    describe_mismatch,
    load_info,
)

_ST_DTYPES = {
    "F16": np.float16, "F32": np.float32, "F64": np.float64, "BOOL": np.bool_,
    "U8": np.uint8, "I8": np.int8, "I32": np.int32, "I64": np.int64,
}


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
        for key in TENSORS:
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


class GeneralistCache(CacheInfoFields):
    """Reads a generalist cache: batches of records for arbitrary global frame indices.

    ``get(indices)`` -> :class:`GeneralistOutput` with actions (B, k_g, A) float32, latents
    (B, max_latents, D) in the stored dtype (or ``latents_dtype``) and latents_mask (B, max_latents)
    bool; ``trim=True`` drops trailing columns that are padding in every row of the batch.
    ``slots`` (B,) picks each frame's phrasing slot (default 0, the task string; see
    :meth:`slot_table`). ``get_numpy`` returns the same as numpy arrays (plus ``index``, the record
    indices). Shards are memory-mapped on first use (the OS page cache holds them; nothing is
    loaded up front) and the reader pickles without its maps, so DataLoader workers reopen their own.

    ``check(generalist_fingerprint, dataset, phrasings=None)`` raises ValueError unless the cache is
    complete and was made by that generalist for that dataset (and holds records for ``phrasings``).
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not (self.path / INFO_NAME).is_file():
            raise FileNotFoundError(f"{self.path} is not a generalist cache ({INFO_NAME} is missing)")
        self.info = load_info(self.path)
        shards = self.info["shards"]
        self._starts = np.array([int(s["start"]) for s in shards], dtype=np.int64)
        self._stops = np.array([int(s["stop"]) for s in shards], dtype=np.int64)
        if len(shards) and (self._starts[0] != 0 or np.any(self._starts[1:] != self._stops[:-1])):
            raise ValueError(f"generalist cache {self.path}: shards do not cover consecutive frames from 0")
        self._lens = [int(s["latents_len"]) for s in shards]
        self._open: list[_Shard | None] = [None] * len(shards)
        self._lat_dtype = np.dtype(LATENT_DTYPES[self.info["latents_dtype"]])
        ep = self.info["episodes"]
        self._ep_start = {int(e): int(s) for e, s in zip(ep["episode_index"], ep["start"])}
        self._ep_len = {int(e): int(n) for e, n in zip(ep["episode_index"], ep["length"])}

    # -- description -----------------------------------------------------------------------------
    @property
    def num_records(self) -> int:
        """Records present (all of them, ``total_records``, once complete)."""
        return int(self._stops[-1]) if len(self._stops) else 0

    @property
    def num_frames(self) -> int:
        """Frames whose every record is present (all of the dataset's once complete)."""
        return self.num_records // self.records_per_frame

    @property
    def complete(self) -> bool:
        return bool(self.info["complete"]) and self.num_records == self.total_records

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
                f"records/frame={self.records_per_frame}, "
                f"k_g={self.info['k_g']}, A={self.info['action_dim']}, L<={self.max_latents}, "
                f"D={self.info['latent_dim']}, {self.latents_dtype}, complete={self.complete})")

    # -- validation ------------------------------------------------------------------------------
    def check(self, generalist_fingerprint: str, dataset, phrasings: dict[str, list[str]] | None = None) -> None:
        """Raise ValueError unless complete and made by ``generalist_fingerprint`` for ``dataset``,
        and (``phrasings``: {task: [phrasing, ...]}) holding a record for each of those phrasings."""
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
                f"{current['root']!r}: {describe_mismatch(stored, current)}); recompute it for this dataset"
            )
        if not self.complete:
            raise ValueError(
                f"generalist cache {self.path} is incomplete ({self.num_records} of {self.total_records} "
                "records); run cache_generalist again to resume it"
            )
        if phrasings is not None:
            self.slot_table(phrasings)

    def slot_table(self, phrasings: dict[str, list[str]]) -> dict[str, list[int]]:
        """Each task's phrasings -> their slots in this cache; ValueError if one has no record."""
        held = self.phrasings or {t: [t] for t in phrasings}
        out, missing = {}, []
        for task, texts in phrasings.items():
            have = {p: j for j, p in enumerate(held.get(task, []))}
            missing += [(task, p) for p in texts if p not in have]
            out[task] = [have.get(p, -1) for p in texts]
        if missing:
            task, p = missing[0]
            raise ValueError(
                f"generalist cache {self.path} was made for other phrasings: it has no record for {p!r} "
                f"(task {task!r}; {len(missing)} phrasings missing); recompute it with --phrasings all "
                "for the dataset's current phrasings"
            )
        return out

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

    def get_numpy(self, indices, *, slots=None, trim: bool = False) -> dict[str, np.ndarray]:
        """Like :meth:`get`, as numpy arrays: actions, latents, latents_mask, index (record indices)."""
        frames = np.asarray(indices, dtype=np.int64).reshape(-1)
        B = frames.shape[0]
        if B and (frames.min() < 0 or frames.max() >= self.num_frames):
            bad = frames[(frames < 0) | (frames >= self.num_frames)]
            raise IndexError(f"frame indices {bad[:5].tolist()} are not in the cache (frames 0..{self.num_frames - 1})")
        V = self.records_per_frame
        if slots is None:
            idx = frames * V
        else:
            sl = np.broadcast_to(np.asarray(slots, dtype=np.int64).reshape(-1), (B,))
            if B and (sl.min() < 0 or sl.max() >= V):
                raise IndexError(f"phrasing slots must be in 0..{V - 1}, got {sl[(sl < 0) | (sl >= V)][:5].tolist()}")
            idx = frames * V + sl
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

    def get(self, indices, *, slots=None, latents_dtype: torch.dtype | None = None,
            trim: bool = False) -> GeneralistOutput:
        """Records of the frames with these global indices (each with its phrasing slot; default 0,
        the task string), as one batched GeneralistOutput."""
        b = self.get_numpy(indices, slots=slots, trim=trim)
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
