"""OpenVLA-style action tokens: each normalised degree of freedom in [-1, 1] falls in one of 256
uniform bins, and bin b is the token id `vocab_size - n_bins + b` (the last n_bins ids)."""

from __future__ import annotations

import torch


class ActionTokenizer:
    def __init__(self, vocab_size: int, n_bins: int = 256, low: float = -1.0, high: float = 1.0):
        if vocab_size < n_bins + 1:
            raise ValueError(
                f"vocabulary of {vocab_size} tokens is too small for {n_bins} action ids plus other tokens"
            )
        self.vocab_size, self.n_bins, self.low, self.high = vocab_size, n_bins, low, high
        self.first_id = vocab_size - n_bins
        width = (high - low) / n_bins
        self.centers = low + width * (torch.arange(n_bins, dtype=torch.float32) + 0.5)

    def bins(self, actions: torch.Tensor) -> torch.Tensor:
        """Normalised actions -> bin indices in [0, n_bins); values outside [low, high] are clipped."""
        x = (actions.clamp(self.low, self.high) - self.low) / (self.high - self.low)
        return (x * self.n_bins).long().clamp_(0, self.n_bins - 1)

    def encode(self, actions: torch.Tensor) -> torch.Tensor:
        return self.bins(actions) + self.first_id

    def is_action(self, ids: torch.Tensor) -> torch.Tensor:
        return (ids >= self.first_id) & (ids < self.vocab_size)

    def decode(self, ids: torch.Tensor) -> torch.Tensor:
        """Token ids -> bin centres; ids that are not action tokens raise."""
        if not bool(self.is_action(ids).all()):
            raise ValueError("decode() got ids outside the action-token range")
        return self.centers.to(ids.device)[ids - self.first_id]

    def discretize(self, actions: torch.Tensor) -> torch.Tensor:
        """Actions -> the bin centres the generalist could have produced."""
        return self.centers.to(actions.device)[self.bins(actions)]
