"""Turning generalist outputs into the specialist's per-step condition: the shifted window and
the latency-aware training offsets."""

from __future__ import annotations

import numpy as np
import torch


def shifted_window(
    gen_actions: torch.Tensor, age: int | torch.Tensor, chunk_size: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Align a generalist chunk with the specialist chunk that starts `age` ticks after its observation.

    gen_actions: (B, k_g, A); gen_actions[:, j] is the action for tick t_g + j. The specialist at
    tick t_g + age predicts ticks t_g + age .. t_g + age + chunk_size - 1, so it is conditioned on
    gen_actions[:, age : age + chunk_size]: the first `age` actions were consumed while the
    generalist's output was on its way (the paper's "keep the last k_g - tau actions"). Steps past
    the generalist's horizon are masked out (all of them once age >= k_g).

    age: one int for the whole batch, or a (B,) tensor of per-sample ages (training).
    Returns (actions (B, chunk_size, A), mask (B, chunk_size)); masked steps are zero.
    """
    B, k_g, A = gen_actions.shape
    age_t = torch.as_tensor(age, device=gen_actions.device, dtype=torch.long)
    if age_t.ndim == 0:
        age_t = age_t.expand(B)
    if age_t.shape != (B,):
        raise ValueError(f"age must be an int or a ({B},) tensor, got shape {tuple(age_t.shape)}")
    if bool((age_t < 0).any()):
        raise ValueError(f"age must be >= 0 ticks, got {age_t.min().item()}")
    idx = age_t[:, None] + torch.arange(chunk_size, device=gen_actions.device)[None]  # (B, k_s)
    mask = idx < k_g
    picked = torch.gather(gen_actions, 1, idx.clamp(max=k_g - 1)[..., None].expand(B, chunk_size, A))
    return picked * mask[..., None].to(picked.dtype), mask


def latency_offsets(
    frames: np.ndarray, episode_end: np.ndarray, max_offset: int, rng: np.random.Generator
) -> np.ndarray:
    """Latency-aware augmentation (paper section 3.2): per sample an offset tau in [0, max_offset].

    frames: global indices t of the frames the generalist saw; episode_end: exclusive end of each
    frame's episode. The specialist then sees frame t + tau; offsets that would leave the episode
    are clipped to its last frame (tau = end - 1 - t), so the pairing stays inside one episode.
    """
    if max_offset < 0:
        raise ValueError(f"latency augmentation: max offset must be >= 0, got {max_offset}")
    tau = rng.integers(0, max_offset + 1, size=len(frames))
    return np.minimum(tau, episode_end[frames] - 1 - frames).astype(np.int64)
