"""Run the generalist once over every frame of a dataset (with each training phrasing of the
frame's task) and store its outputs (the generalist cache), in one process or sharded over the
processes of a torchrun job.

Specialist training then reads the outputs with :class:`robodual.data.generalist_cache.GeneralistCache`
instead of running the VLA at every step.
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from ..data.generalist_cache import GeneralistCache, GeneralistCacheWriter
from ..data.generalist_cache.format import cache_phrasings, records_per_frame
from ..data.generalist_cache.parts import PartWriter, read_parts, remove_parts, reset_parts
from ..data import LeRobotDataset
from ..generalist.fingerprint import generalist_fingerprint

__all__ = ["cache_generalist", "generalist_fingerprint"]

class _FrameSource:
    """Images + instruction of consecutive global frame ranges, loaded an episode at a time.

    The next episode is decoded in a background thread while the generalist runs on the current one.
    """

    def __init__(self, ds: LeRobotDataset, image_keys: list[str], prefetch: bool = True):
        self.ds = ds
        self.keys = [*image_keys, "task_index"]
        eps = sorted(ds.episodes, key=lambda e: int(e["dataset_from_index"]))
        self.ep_ids = [int(e["episode_index"]) for e in eps]
        lengths = np.array([int(e["length"]) for e in eps], dtype=np.int64)
        self.stops = np.cumsum(lengths)
        self.starts = self.stops - lengths
        self._loaded: dict[int, dict[str, np.ndarray] | Future] = {}
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="cache-prefetch") if prefetch else None

    def _request(self, pos: int):
        if pos in self._loaded or pos >= len(self.ep_ids):
            return
        if self._pool is not None:
            self._loaded[pos] = self._pool.submit(self.ds.episode_frames, self.ep_ids[pos], self.keys)
        else:
            self._loaded[pos] = self.ds.episode_frames(self.ep_ids[pos], self.keys)

    def _episode(self, pos: int) -> dict[str, np.ndarray]:
        self._request(pos)
        v = self._loaded[pos]
        if isinstance(v, Future):
            v = self._loaded[pos] = v.result()
        return v

    def get(self, start: int, stop: int) -> tuple[dict[str, torch.Tensor], list[str]]:
        first = int(np.searchsorted(self.stops, start, side="right"))
        last = int(np.searchsorted(self.stops, stop - 1, side="right"))
        for pos in [p for p in self._loaded if p < first]:  # episodes already passed
            v = self._loaded.pop(pos)
            if isinstance(v, Future):
                v.cancel()
        parts = []
        for pos in range(first, last + 1):
            ep = self._episode(pos)
            a, b = max(start, self.starts[pos]) - self.starts[pos], min(stop, self.stops[pos]) - self.starts[pos]
            parts.append({k: v[a:b] for k, v in ep.items()})
        self._request(last + 1)
        cols = {k: np.concatenate([p[k] for p in parts]) if len(parts) > 1 else parts[0][k] for k in self.keys}
        images = {k: torch.from_numpy(np.ascontiguousarray(cols[k])) for k in self.keys[:-1]}
        return images, self.ds.frame_tasks(cols["task_index"])

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        self._loaded.clear()


def _device_of(module: torch.nn.Module) -> torch.device:
    for t in module.parameters():
        return t.device
    for t in module.buffers():
        return t.device
    return torch.device("cpu")


def _process_group():
    """torch.distributed when this process is one of several (torchrun), else None."""
    import torch.distributed as dist

    return dist if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1 else None


def _plan(start: int, total: int, shard: int, batch: int) -> list[tuple[int, int, bool]]:
    """The caching run's batches (b0, b1, ends_a_shard) from record ``start`` on; never across shards."""
    out = []
    for s0 in range(start, total, shard):
        s1 = min(s0 + shard, total)
        out += [(b0, min(b0 + batch, s1), min(b0 + batch, s1) == s1) for b0 in range(s0, s1, batch)]
    return out


class _Batches:
    """The generalist's outputs for record ranges: record ``r`` is frame ``r // V`` with phrasing
    ``(r % V) % n`` of its task's n. Pairs repeated within a batch (a task with fewer phrasings than
    V) are computed once."""

    def __init__(self, generalist, source: _FrameSource, phrasings: dict[str, list[str]], V: int):
        self.gen, self.source, self.phrasings, self.V = generalist, source, phrasings, V
        self.device = _device_of(generalist)

    def __call__(self, r0: int, r1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        V = self.V
        f0, f1 = r0 // V, (r1 - 1) // V + 1
        images, tasks = self.source.get(f0, f1)
        pairs = []
        for r in range(r0, r1):
            texts = self.phrasings[tasks[r // V - f0]]
            pairs.append((r // V - f0, texts[(r % V) % len(texts)]))
        unique = list(dict.fromkeys(pairs))
        if len(unique) != f1 - f0 or any(f != i for i, (f, _) in enumerate(unique)):
            sel = torch.tensor([f for f, _ in unique], dtype=torch.long)
            images = {k: v[sel] for k, v in images.items()}
        images = {k: v.to(self.device, non_blocking=True) for k, v in images.items()}
        o = self.gen.generate(images, [t for _, t in unique])
        if o.actions.shape[0] != len(unique):
            raise ValueError(f"generate returned {o.actions.shape[0]} outputs for {len(unique)} inputs")
        out = tuple(_numpy(x) for x in (o.actions, o.latents, o.latents_mask))
        if len(unique) != len(pairs):
            where = {p: i for i, p in enumerate(unique)}
            inv = np.array([where[p] for p in pairs])
            out = tuple(x[inv] for x in out)
        return out


def _numpy(x: torch.Tensor) -> np.ndarray:
    x = x.detach()
    return (x.float() if x.dtype == torch.bfloat16 else x).cpu().numpy()


def cache_generalist(
    generalist,
    generalist_fingerprint: str,
    dataset_root,
    out,
    *,
    batch_size: int = 32,
    shard_frames: int = 2048,
    progress: bool = True,
    resume: bool = True,
    latents_dtype: str | None = None,
    phrasings: str = "all",
) -> dict:
    """Run ``generalist.generate`` on every frame of the dataset and write the cache to ``out``.

    Each frame is given its images (``generalist.config.image_keys``, uint8 (B, H, W, 3)) and, as
    the instruction, each of its task's phrasings in turn: ``phrasings`` "all" stores one record per
    (frame, training phrasing) (the task string first, then the dataset's
    meta/robodual_phrasings.json; training with instruction augmentation reads the drawn phrasing's
    record), "task" one per frame for the task string (a fraction of the compute and disk: one over
    the number of phrasings). Batches (``batch_size`` records) never straddle shard boundaries
    (``shard_frames`` records each), so a resumed run feeds the generalist exactly the batches an
    uninterrupted one would (choose ``shard_frames`` as a multiple of ``batch_size`` to keep every
    batch full).

    Under torchrun (a process group of several ranks) the batches are split into one contiguous run
    per rank; every rank but the first writes its outputs as part files into ``out``/.parts, and
    after all have finished the first rank adds them to the cache in order: the shards are
    byte-for-byte those of a single process with the same arguments (given a generalist that
    computes the same on each rank). ``out`` must then be on a file system every rank sees. A
    failure on any rank is raised on every rank (ValueError for refusals), and nothing but complete
    shards is left; a killed run leaves the cache incomplete and resumable.

    Refuses (ValueError, before anything is written) when ``out`` holds a cache for another
    generalist, dataset or phrasings, or is a non-empty folder that is no cache. With ``resume`` an
    unfinished cache continues after its last complete shard (a complete one returns at once);
    without it, an existing cache of the same generalist and dataset is recomputed. An exception
    (or a kill) leaves only complete shards. ``latents_dtype``: "float16" / "float32" (None: the
    resumed cache's, else float16).

    Returns a summary: out, total_frames, records_per_frame, total_records, computed_records,
    skipped_records, world_size, rank_records (this rank's), shards, max_latents, latents_dtype,
    seconds, records_per_s, bytes.
    """
    if int(batch_size) <= 0:
        raise ValueError(f"batch_size must be > 0, got {batch_size}")
    ds = LeRobotDataset(dataset_root)
    image_keys = list(getattr(generalist.config, "image_keys", None) or [])
    missing = [k for k in image_keys if k not in ds.image_keys]
    if not image_keys or missing:
        raise ValueError(
            f"the generalist reads cameras {image_keys} but dataset {ds.root} has image features {ds.image_keys}"
        )
    phr = cache_phrasings(ds, phrasings)
    V = records_per_frame(phr)
    pg = _process_group()
    rank, world = (pg.get_rank(), pg.get_world_size()) if pg else (0, 1)

    writer, (skipped, total, shard, complete) = _open(pg, rank, out, generalist_fingerprint, ds, shard_frames,
                                                      latents_dtype, resume, phr)

    t0 = time.perf_counter()
    plan = [] if complete else _plan(skipped, total, shard, int(batch_size))
    mine = plan[rank * len(plan) // world:(rank + 1) * len(plan) // world]
    try:
        if not complete:
            failure = _compute(generalist, ds, image_keys, phr, V, mine, writer, out, rank, shard, progress)
            _raise_everywhere(pg, failure, "computing")
            merged = None
            if rank == 0:
                try:
                    for q in range(1, world):
                        _merge(writer, out, q, plan[q * len(plan) // world:(q + 1) * len(plan) // world])
                    writer.finish()
                except Exception as e:  # noqa: BLE001 (handed to every rank)
                    merged = e
            _raise_everywhere(pg, merged, "merging")
    finally:
        if writer is not None:
            writer.close()
        if pg and rank == 0:
            remove_parts(out)
    return _summary(out, total, skipped, world, sum(b1 - b0 for b0, b1, _ in mine), time.perf_counter() - t0)


def _open(pg, rank: int, out, fingerprint: str, ds, shard_frames: int, latents_dtype, resume: bool, phr):
    """The first rank opens (and so validates) the cache; the others follow its answer. Returns
    (the writer, None on other ranks; (committed records, total records, shard size, complete))."""
    writer, state = None, None
    if rank == 0:
        try:
            writer = GeneralistCacheWriter(
                out, generalist_fingerprint=fingerprint, dataset=ds, shard_frames=shard_frames,
                latents_dtype=latents_dtype, resume=resume, phrasings=phr,
            )
            if pg:
                reset_parts(out)
            state = (None, writer.committed_records, writer.total_records, writer.shard_frames, writer.complete)
        except ValueError as e:
            state = (str(e), 0, 0, 0, False)
    if pg:
        box = [state]
        pg.broadcast_object_list(box, src=0)
        state = box[0]
    if state[0] is not None:
        raise ValueError(state[0])
    return writer, state[1:]


def _raise_everywhere(pg, failure: BaseException | None, what: str) -> None:
    """A failure on any rank raised on every rank (one process: the failure itself)."""
    if pg:
        _raise_any(pg, failure, what)
    elif failure is not None:
        raise failure


def _summary(out, total: int, skipped: int, world: int, mine_records: int, seconds: float) -> dict:
    """What `cache_generalist` returns."""
    cache = GeneralistCache(out)
    computed = total - skipped
    return {
        "out": str(Path(out)),
        "total_frames": cache.total_frames,
        "records_per_frame": cache.records_per_frame,
        "total_records": total,
        "computed_records": computed,
        "skipped_records": skipped,
        "world_size": world,
        "rank_records": mine_records,
        "shards": len(cache.info["shards"]),
        "max_latents": cache.max_latents,
        "latents_dtype": cache.latents_dtype,
        "seconds": seconds,
        "records_per_s": computed / seconds if computed and seconds > 0 else None,
        "bytes": sum((Path(out) / s["file"]).stat().st_size for s in cache.info["shards"]),
    }


def _compute(generalist, ds, image_keys, phr, V, mine, writer, out, rank, shard, progress) -> BaseException | None:
    """This rank's batches: into the cache (first rank, whose run comes first) or into part files.
    Returns the exception that stopped it (a KeyboardInterrupt propagates)."""
    if not mine:
        return None
    source = _FrameSource(ds, image_keys)
    run = _Batches(generalist, source, phr, V)
    parts = PartWriter(out, rank, shard) if writer is None else None
    was_training = generalist.training
    generalist.eval()
    n = sum(b1 - b0 for b0, b1, _ in mine)
    bar = tqdm(total=n, disable=not progress or rank != 0, desc="cache generalist", unit="record",
               dynamic_ncols=True)
    try:
        with torch.inference_mode():
            for b0, b1, ends_shard in mine:
                a, z, m = run(b0, b1)
                if parts is not None:
                    parts.add(b0, a, z, m)
                else:
                    writer.add(a, z, m, start=b0)
                    if ends_shard:
                        writer.flush()
                bar.update(b1 - b0)
        if parts is not None:
            parts.close()
    except Exception as e:  # noqa: BLE001 (returned, so every rank learns of it)
        return e
    finally:
        source.close()
        bar.close()
        generalist.train(was_training)
    return None


def _merge(writer: GeneralistCacheWriter, out, rank: int, batches: list[tuple[int, int, bool]]) -> None:
    """Add rank ``rank``'s part files to the cache, checking they hold exactly its batches."""
    got = read_parts(out, rank)
    for b0, b1, ends_shard in batches:
        start, a, z, m = next(got, (None, None, None, None))
        if start != b0 or a.shape[0] != b1 - b0:
            raise ValueError(f"generalist cache {out}: rank {rank}'s part files lack records {b0}..{b1 - 1}")
        writer.add(a, z, m, start=b0)
        if ends_shard:
            writer.flush()


def _raise_any(pg, failure: BaseException | None, what: str) -> None:
    """Every rank learns whether any failed (a collective, so also a barrier) and raises if one did."""
    msgs = [None] * pg.get_world_size()
    pg.all_gather_object(msgs, None if failure is None else f"{type(failure).__name__}: {failure}")
    if failure is not None:
        raise failure
    bad = [(r, m) for r, m in enumerate(msgs) if m is not None]
    if bad:
        r, m = bad[0]
        raise ValueError(f"caching the generalist failed on rank {r} while {what}: {m}")
