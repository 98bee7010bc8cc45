"""Turning generalist outputs into the specialist's per-step condition: the shifted window."""

from __future__ import annotations

import torch


def shifted_window(gen_actions: torch.Tensor, age: int, chunk_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Align a generalist chunk with the specialist chunk that starts `age` ticks after its observation.

    gen_actions: (B, k_g, A); gen_actions[:, j] is the action for tick t_g + j. The specialist at
    tick t_g + age predicts ticks t_g + age .. t_g + age + chunk_size - 1, so it is conditioned on
    gen_actions[:, age : age + chunk_size]; steps past the generalist's horizon are masked out
    (all of them once age >= k_g). Returns (actions (B, chunk_size, A), mask (B, chunk_size)).
    """
    if age < 0:
        raise ValueError(f"age must be >= 0 ticks, got {age}")
    B, k_g, A = gen_actions.shape
    out = gen_actions.new_zeros(B, chunk_size, A)
    mask = torch.zeros(B, chunk_size, dtype=torch.bool, device=gen_actions.device)
    n = max(0, min(chunk_size, k_g - age))
    if n:
        out[:, :n] = gen_actions[:, age : age + n]
        mask[:, :n] = True
    return out, mask
