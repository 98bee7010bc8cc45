"""Run the generalist once over every frame of a dataset and store its outputs (the generalist cache).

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
) -> dict:
    """Run ``generalist.generate`` once on every frame of the dataset and write the cache to ``out``.

    Each frame is given its images (``generalist.config.image_keys``, uint8 (B, H, W, 3)) and its
    episode's task string as the instruction. Batches never straddle shard boundaries, so a resumed
    run feeds the generalist exactly the batches an uninterrupted one would (choose ``shard_frames``
    as a multiple of ``batch_size`` to keep every batch full).

    Refuses (ValueError, before anything is written) when ``out`` holds a cache for another
    generalist or dataset, or is a non-empty folder that is no cache. With ``resume`` an unfinished
    cache continues after its last complete shard (a complete one returns at once); without it, an
    existing cache of the same generalist and dataset is recomputed. An exception (or a kill) leaves
    only complete shards. ``latents_dtype``: "float16" / "float32" (None: the resumed cache's, else
    float16).

    Returns a summary: out, total_frames, computed_frames, skipped_frames, shards, max_latents,
    latents_dtype, seconds, frames_per_s, bytes.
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
    writer = GeneralistCacheWriter(
        out, generalist_fingerprint=generalist_fingerprint, dataset=ds, shard_frames=shard_frames,
        latents_dtype=latents_dtype, resume=resume,
    )
    total = writer.total_frames
    skipped = writer.committed_frames
    t0 = time.perf_counter()
    if not writer.complete:
        source = _FrameSource(ds, image_keys)
        device = _device_of(generalist)
        was_training = generalist.training
        generalist.eval()
        bar = tqdm(total=total, initial=skipped, disable=not progress, desc="cache generalist", unit="frame",
                   dynamic_ncols=True)
        try:
            with torch.inference_mode():
                for s0 in range(skipped, total, writer.shard_frames):
                    s1 = min(s0 + writer.shard_frames, total)
                    for b0 in range(s0, s1, int(batch_size)):
                        b1 = min(b0 + int(batch_size), s1)
                        images, instructions = source.get(b0, b1)
                        images = {k: v.to(device, non_blocking=True) for k, v in images.items()}
                        o = generalist.generate(images, instructions)
                        if o.actions.shape[0] != b1 - b0:
                            raise ValueError(f"generate returned {o.actions.shape[0]} outputs for {b1 - b0} frames")
                        writer.add(o.actions, o.latents, o.latents_mask, start=b0)
                        bar.update(b1 - b0)
                    writer.flush()
            writer.finish()
        finally:
            writer.close()
            source.close()
            bar.close()
            generalist.train(was_training)
    seconds = time.perf_counter() - t0
    cache = GeneralistCache(out)
    computed = total - skipped
    return {
        "out": str(Path(out)),
        "total_frames": total,
        "computed_frames": computed,
        "skipped_frames": skipped,
        "shards": len(cache.info["shards"]),
        "max_latents": cache.max_latents,
        "latents_dtype": cache.latents_dtype,
        "seconds": seconds,
        "frames_per_s": computed / seconds if computed and seconds > 0 else None,
        "bytes": sum((Path(out) / s["file"]).stat().st_size for s in cache.info["shards"]),
    }
