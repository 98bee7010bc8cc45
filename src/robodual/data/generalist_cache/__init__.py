"""A cache of the generalist's outputs per dataset frame (and training phrasing), for training the
specialist.

Running the generalist (a VLA) is by far the most expensive part of dual training; its output for a
frame only depends on the frame's images and instruction, so it is computed once
(:func:`robodual.training.cache_generalist.cache_generalist`, one process or sharded under
torchrun) and read back here at every specialist step.

Layout::

    CACHE/cache_info.json             format version, fingerprints, phrasings, shapes, dtype, shards,
                                      complete flag
    CACHE/shard-00000.safetensors     actions (n, k_g, A) float32, latents (n, L_shard, D) float16/32,
                                      latents_mask (n, L_shard) bool, index (n,) int64 (record indices)
    CACHE/shard-00001.safetensors     ...

A record is a frame with one instruction phrasing: ``records_per_frame`` (V) records per frame,
record ``frame * V + slot`` for the ``slot``-th of the task's phrasings listed in cache_info.json
(slot 0 the task string; a task with fewer than V repeats them). A cache made for the task strings
only (``--phrasings task``, and every format-1 cache) has V = 1: a record is a frame. The phrasings
are part of the cache's identity: a writer refuses a cache made for other phrasings, and
:meth:`GeneralistCache.check` (``phrasings=``) one that lacks a phrasing training draws.

Frames are keyed by their *global frame index*: the row of the frame in
``LeRobotDataset.load_columns()`` (episodes in ``dataset_from_index`` order), which is the ``frame``
that :class:`robodual.data.sampler.ChunkSampler` hands out and, for any complete LeRobot dataset, its
``index`` column. ``(episode_index, frame_index)`` maps to it through the episode offsets stored in
cache_info.json (:meth:`GeneralistCache.global_index`).

Shards hold consecutive record ranges and are committed one at a time: the shard is written to a
temporary file and moved into place with ``os.replace``, then cache_info.json (the commit point) is
atomically rewritten to list it. A killed caching run therefore leaves every listed shard complete;
:class:`GeneralistCacheWriter` resumes after the last listed shard (and deletes anything unlisted).
Each shard pads its latents to its own longest sequence; the reader pads to the longest over all
shards (``max_latents``), masks marking padding False.

This package holds no model code (numpy, torch, safetensors, json only), so the data side can use it.

Modules: :mod:`.format` (file names, format version, cache_info.json checks, dataset fingerprints,
phrasings), :mod:`.reader` (:class:`GeneralistCache`), :mod:`.writer` (:class:`GeneralistCacheWriter`),
:mod:`.parts` (the part files of a sharded run, merged into shards by its first rank).
"""

from .format import CACHE_FORMAT, CACHE_FORMAT_VERSION, INFO_NAME, SHARD_PATTERN, dataset_fingerprint
from .reader import GeneralistCache
from .writer import GeneralistCacheWriter

__all__ = [
    "CACHE_FORMAT",
    "CACHE_FORMAT_VERSION",
    "INFO_NAME",
    "SHARD_PATTERN",
    "GeneralistCache",
    "GeneralistCacheWriter",
    "dataset_fingerprint",
]
