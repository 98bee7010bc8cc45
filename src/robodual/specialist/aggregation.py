"""Exponential temporal aggregation of overlapping action chunks (paper appendix A, after ACT).

Every control step the specialist predicts a chunk of k_s actions; the action executed at step
t averages all predictions made for t, with weights w_i = exp(-m i) where w_0 belongs to the
oldest prediction.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class TemporalAggregator:
    def __init__(self, chunk_size: int, m: float = 0.1):
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        self.chunk_size = chunk_size
        self.m = m
        self._chunks: deque[tuple[int, np.ndarray]] = deque()  # (step the chunk was predicted at, chunk)
        self.step = 0

    def reset(self) -> None:
        self._chunks.clear()
        self.step = 0

    def add(self, chunk: np.ndarray) -> None:
        """Register the chunk predicted at the current step; chunk[j] is meant for step + j."""
        chunk = np.asarray(chunk)
        if chunk.ndim != 2 or chunk.shape[0] > self.chunk_size:
            raise ValueError(f"chunk must be (<= {self.chunk_size}, action_dim), got {chunk.shape}")
        self._chunks.append((self.step, chunk))

    def pop(self) -> np.ndarray:
        """The aggregated action for the current step; advances to the next step."""
        while self._chunks and self._chunks[0][0] + len(self._chunks[0][1]) <= self.step:
            self._chunks.popleft()
        if not self._chunks:
            raise RuntimeError("no prediction covers the current step; call add() first")
        preds = np.stack([c[self.step - s] for s, c in self._chunks])  # oldest first
        w = np.exp(-self.m * np.arange(len(preds)))
        self.step += 1
        return (w[:, None] * preds).sum(0) / w.sum()
