"""Random batches of (observation, future action chunk) from a dataset's columns.

Batches are gathered with vectorised numpy indexing rather than per-item collation: on a
2-core machine this is the difference between data loading and training being the bottleneck.
Image columns may be in-memory arrays or :class:`robodual.data.frame_store.FrameColumn` (read from
disk frame by frame); both give the same arrays.

Under torchrun each rank draws from its own contiguous shard of the frames
(:func:`shard_range`): the global batch is a stratified draw over the whole dataset, and each
rank reads (and keeps in the page cache) only its share of a frame store.
"""

from __future__ import annotations

import numpy as np


def shard_range(num_frames: int, rank: int = 0, world_size: int = 1) -> tuple[int, int]:
    """The frames [lo, hi) that ``rank`` of ``world_size`` samples from: contiguous, disjoint, covering
    every frame, sizes differing by at most one (a single process gets all of them)."""
    if not (0 <= rank < world_size):
        raise ValueError(f"rank must be in [0, world_size={world_size}), got {rank}")
    if num_frames < world_size:
        raise ValueError(f"the dataset has {num_frames} frames, fewer than the {world_size} processes training on it")
    return rank * num_frames // world_size, (rank + 1) * num_frames // world_size


class ChunkSampler:
    """Frame t -> its observation and the actions t .. t + chunk_size - 1 of the same episode.

    Steps past the episode's end repeat its last action and are marked False in `action_mask`.
    `rank`/`world_size`: :meth:`draw` and :meth:`sample` pick frames from this rank's shard only
    (:func:`shard_range`); :meth:`gather` takes any frame. With one process the draws are exactly
    ``rng.integers(0, num_frames, size)``.
    """

    def __init__(
        self,
        columns: dict[str, np.ndarray],
        *,
        image_keys: list[str],
        state_key: str = "observation.state",
        action_key: str = "action",
        chunk_size: int = 8,
        rank: int = 0,
        world_size: int = 1,
    ):
        for key in [*image_keys, state_key, action_key, "episode_index", "task_index"]:
            if key not in columns:
                raise ValueError(f"dataset has no feature {key!r}; it has {sorted(columns)}")
        self.columns = columns
        self.image_keys = list(image_keys)
        self.state_key, self.action_key = state_key, action_key
        self.chunk_size = chunk_size
        ep = np.asarray(columns["episode_index"])
        self.num_frames = len(ep)
        if self.num_frames == 0:
            raise ValueError("dataset has no frames")
        # Exclusive end of each frame's episode (frames are stored episode after episode).
        change = np.flatnonzero(np.diff(ep)) + 1
        bounds = np.concatenate([change, [self.num_frames]])
        starts = np.concatenate([[0], bounds[:-1]])
        lengths = bounds - starts
        self.episode_end = np.repeat(bounds, lengths)
        self.episode_start = np.repeat(starts, lengths)  # each frame's episode's first frame
        self.shard = shard_range(self.num_frames, rank, world_size)

    def __len__(self) -> int:
        return self.num_frames

    def gather(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        idx = np.asarray(idx, dtype=np.int64)
        steps = idx[:, None] + np.arange(self.chunk_size)[None]
        end = self.episode_end[idx][:, None]
        mask = steps < end
        steps = np.minimum(steps, end - 1)
        out = {
            "state": self.columns[self.state_key][idx].astype(np.float32),
            "actions": self.columns[self.action_key][steps].astype(np.float32),
            "action_mask": mask,
            "task_index": np.asarray(self.columns["task_index"])[idx],
            "frame": idx,
        }
        for k in self.image_keys:
            out[k] = self.columns[k][idx]
        return out

    def draw(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """``batch_size`` frames drawn uniformly (with replacement) from this rank's shard."""
        lo, hi = self.shard
        idx = rng.integers(0, hi - lo, size=batch_size)
        return idx + lo if lo else idx

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        return self.gather(self.draw(batch_size, rng))
