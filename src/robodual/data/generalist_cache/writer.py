"""Writing a generalist cache: :class:`GeneralistCacheWriter` appends outputs as committed shards.

Shards hold consecutive record ranges (a record is a frame with one of its task's phrasings,
:mod:`.format`) and are committed one at a time: each shard is written
atomically (:func:`robodual.atomic.atomic_file`), then cache_info.json, the commit point, is
atomically rewritten to list it. A killed caching run therefore leaves every listed shard complete;
the writer resumes after the last listed shard and deletes anything unlisted. Opening refuses, before
writing anything, a folder that holds another generalist's cache, a cache for another dataset, or
anything that is not a cache, or a cache made for other phrasings.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import save_file

from ...atomic import atomic_file, atomic_write_json
from .format import (
    CACHE_FORMAT,
    CACHE_FORMAT_VERSION,
    INFO_NAME,
    LATENT_DTYPES,
    SHARD_PATTERN,
    SHARD_RE,
    CacheInfoFields,
    cache_phrasings,
    canonical_json,
    dataset_fingerprint,
    describe_mismatch,
    episode_table,
    load_info,
    open_dataset,
    phrasings_hash,
    records_per_frame,
)


def _to_numpy(x, what: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach()
        if x.dtype == torch.bfloat16:
            x = x.float()
        return x.cpu().numpy()
    if isinstance(x, np.ndarray):
        return x
    raise TypeError(f"{what} must be a torch.Tensor or numpy array, got {type(x).__name__}")


class GeneralistCacheWriter(CacheInfoFields):
    """Appends generalist outputs, record after record in order, as committed shards.

    ``GeneralistCacheWriter(path, generalist_fingerprint=..., dataset=...)`` opens (or creates) the
    cache in ``path``. It refuses, before writing anything, when ``path`` holds a cache made by
    another generalist, for another dataset or for other phrasings, or is a non-empty folder that is
    not a cache. With ``resume=True`` an unfinished cache for the same generalist, dataset and
    phrasings continues after its last committed shard (:attr:`next_record`); with ``resume=False``
    its shards are deleted first.

    ``phrasings``: {task string: [phrasing, ...]} with the task string first for every task of the
    dataset (:func:`.format.cache_phrasings`); None: the task strings only (one record per frame).
    Record ``frame * V + slot`` (V = :attr:`records_per_frame`) is the frame with phrasing
    ``slot % n`` of its task's n.

    ``add(actions, latents, latents_mask)`` buffers a batch of records (torch or numpy;
    (B, k_g, A), (B, L, D), (B, L)) and commits a shard every ``shard_frames`` records; ``flush()``
    commits what is buffered; ``finish()`` commits the rest and marks the cache complete once every
    record is in. ``close()`` (also on leaving a ``with`` block) discards an uncommitted buffer.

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
        phrasings: dict[str, list[str]] | None = None,
    ):
        if not isinstance(generalist_fingerprint, str) or not generalist_fingerprint:
            raise ValueError("generalist_fingerprint must be a non-empty string")
        if int(shard_frames) <= 0:
            raise ValueError(f"shard_frames must be > 0, got {shard_frames}")
        if latents_dtype is not None and latents_dtype not in LATENT_DTYPES:
            raise ValueError(f"latents_dtype must be one of {sorted(LATENT_DTYPES)}, got {latents_dtype!r}")
        self.path = Path(path)
        self.shard_frames = int(shard_frames)
        ds = open_dataset(dataset)
        dfp = dataset_fingerprint(ds)
        if dfp["total_frames"] == 0:
            raise ValueError(f"dataset {ds.root} has no frames to cache")
        if phrasings is None:
            phrasings = cache_phrasings(ds, "task")
        bad = [t for t in ds.tasks if not phrasings.get(t) or phrasings[t][0] != t]
        if bad or set(phrasings) != set(ds.tasks):
            raise ValueError(
                f"phrasings must map each task of dataset {ds.root} to its phrasings, the task string first "
                f"(wrong or missing for {bad[:3] or sorted(set(phrasings) ^ set(ds.tasks))[:3]})"
            )
        phrasings = {t: list(phrasings[t]) for t in ds.tasks}
        phash = phrasings_hash(phrasings)

        existing = None
        if self.path.exists():
            if not self.path.is_dir():
                raise ValueError(f"generalist cache path {self.path} exists and is not a directory")
            if (self.path / INFO_NAME).exists():
                existing = load_info(self.path)
                existing_raw = canonical_json(existing)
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
                    f"({stored.get('root')!r}; {describe_mismatch(stored, dfp)}); "
                    "refusing to overwrite it: choose another output folder or delete that one"
                )
            old_phr = existing.get("phrasings") or {t: [t] for t in ds.tasks}  # format 1: task strings
            if phrasings_hash(old_phr) != phash:
                raise ValueError(
                    f"{self.path} holds a generalist cache made for other phrasings ("
                    f"{records_per_frame(old_phr)} per frame, this run asks for {records_per_frame(phrasings)}; "
                    "the phrasings differ); refusing to overwrite it: choose another output folder or delete that one"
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
            if info["format_version"] == 1:  # a one-record-per-frame cache keeps its layout as version 2
                info.update(format_version=CACHE_FORMAT_VERSION, phrasings=phrasings, phrasings_hash=phash,
                            records_per_frame=1, total_records=info["total_frames"])
            if info["complete"] and info["shards"] and int(info["shards"][-1]["stop"]) != info["total_records"]:
                info["complete"] = False
        else:
            info = {
                "format": CACHE_FORMAT,
                "format_version": CACHE_FORMAT_VERSION,
                "generalist_fingerprint": generalist_fingerprint,
                "dataset": dfp,
                "total_frames": dfp["total_frames"],
                "records_per_frame": records_per_frame(phrasings),
                "total_records": dfp["total_frames"] * records_per_frame(phrasings),
                "phrasings": phrasings,
                "phrasings_hash": phash,
                "episodes": episode_table(ds),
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
        self._np_dtype = LATENT_DTYPES[info["latents_dtype"]]
        self._buf: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._buffered = 0
        if info is not existing or canonical_json(info) != existing_raw:
            atomic_write_json(self.info, self.path / INFO_NAME)  # before deleting what it no longer lists
        listed = {s["file"] for s in info["shards"]}
        for p in self.path.iterdir():  # leftovers of a killed run: temp files, unlisted shards
            if p.is_file() and ((p.name.startswith(".") and p.name.endswith(".tmp"))
                                or (SHARD_RE.match(p.name) and p.name not in listed)):
                p.unlink()

    # -- state -----------------------------------------------------------------------------------
    @property
    def committed_records(self) -> int:
        return int(self.info["shards"][-1]["stop"]) if self.info["shards"] else 0

    @property
    def next_record(self) -> int:
        """Index of the next record :meth:`add` expects (the global frame index when V = 1)."""
        return self.committed_records + self._buffered

    @property
    def complete(self) -> bool:
        return bool(self.info["complete"])

    # -- writing ---------------------------------------------------------------------------------
    def add(self, actions, latents, latents_mask, *, start: int | None = None) -> None:
        """Buffer the outputs for records ``next_record .. next_record + B - 1`` (``start``: checked)."""
        if self.complete:
            raise RuntimeError(f"generalist cache {self.path} is complete; nothing more can be added")
        if start is not None and int(start) != self.next_record:
            raise ValueError(f"add: got records from {start}, but the cache expects record {self.next_record} next")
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
        if self.next_record + B > self.total_records:
            raise ValueError(f"add: {B} records from {self.next_record} overrun the cache's {self.total_records}")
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
        """Commit the buffered records as one shard (no-op when nothing is buffered)."""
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
        start = self.committed_records
        index = np.arange(start, start + n, dtype=np.int64)
        number = len(self.info["shards"])
        name = SHARD_PATTERN.format(number)
        with atomic_file(self.path / name) as tmp:
            save_file(
                {"actions": actions, "latents": latents, "latents_mask": mask, "index": index}, str(tmp),
                metadata={"format": CACHE_FORMAT, "start": str(start), "stop": str(start + n)},
            )
        self.info["shards"].append({"file": name, "start": start, "stop": start + n, "latents_len": L})
        self.info["max_latents"] = max(int(self.info["max_latents"]), L)
        atomic_write_json(self.info, self.path / INFO_NAME)  # the commit point
        self._buf, self._buffered = [], 0

    def finish(self) -> dict:
        """Commit the rest; mark the cache complete (every record must be in). Returns the info."""
        self.flush()
        if self.committed_records != self.total_records:
            raise ValueError(
                f"finish: the cache holds {self.committed_records} of its {self.total_records} records"
            )
        if not self.info["complete"]:
            self.info["complete"] = True
            atomic_write_json(self.info, self.path / INFO_NAME)
        return self.info

    def close(self) -> None:
        """Drop uncommitted records (the cache stays resumable from its last shard)."""
        self._buf, self._buffered = [], 0

    def __enter__(self) -> GeneralistCacheWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return (f"GeneralistCacheWriter({str(self.path)!r}, records={self.committed_records}/{self.total_records}, "
                f"shards={len(self.info['shards'])})")
