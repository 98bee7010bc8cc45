"""Random batches of (observation, future action chunk) from an in-memory dataset.

Batches are gathered with vectorised numpy indexing rather than per-item collation: on a
2-core machine this is the difference between data loading and training being the bottleneck.
"""

from __future__ import annotations

import numpy as np


class ChunkSampler:
    """Frame t -> its observation and the actions t .. t + chunk_size - 1 of the same episode.

    Steps past the episode's end repeat its last action and are marked False in `action_mask`.
    """

    def __init__(
        self,
        columns: dict[str, np.ndarray],
        *,
        image_keys: list[str],
        state_key: str = "observation.state",
        action_key: str = "action",
        chunk_size: int = 8,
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

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        return self.gather(rng.integers(0, self.num_frames, size=batch_size))
