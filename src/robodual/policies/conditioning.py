"""Turning generalist outputs into the specialist's per-step condition: the shifted window and
the latency-aware training pairs."""

from __future__ import annotations

import numpy as np
import torch

#: How latency-aware training pairs frames (SpecialistTrainConfig.latency_pairing).
LATENCY_PAIRINGS = ("specialist", "generalist")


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


def latency_pairs(
    frames: np.ndarray, episode_start: np.ndarray, max_offset: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Latency-aware augmentation (paper section 3.2): pair each specialist frame with an older
    generalist frame.

    frames: global indices s of the frames the specialist sees, drawn uniformly by the caller (so
    every frame is trained on equally often); episode_start: the first frame of each frame's
    episode. Per sample tau is uniform in [0, max_offset], independent of s, and the generalist saw
    frame t = s - tau; near an episode's start tau is clipped to s - start (never the
    specialist's frame), so the pairing stays inside one episode.
    Returns (t, tau).
    """
    if max_offset < 0:
        raise ValueError(f"latency augmentation: max offset must be >= 0, got {max_offset}")
    frames = np.asarray(frames, dtype=np.int64)
    tau = rng.integers(0, max_offset + 1, size=len(frames))
    tau = np.minimum(tau, frames - episode_start[frames]).astype(np.int64)
    return frames - tau, tau


def latency_pairs_generalist_first(
    frames: np.ndarray, episode_end: np.ndarray, max_offset: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's released code's pairing, kept only as an ablation arm: `frames` are the
    generalist's frames t (drawn uniformly), tau is uniform in [0, max_offset] and the specialist
    sees s = t + tau clipped to the episode's last frame. It skews the specialist's frames towards
    episode ends (the first frame is drawn 1 / (max_offset + 1) as often as uniform, the last one
    1 + max_offset / 2 times), and clipped samples have tau correlated with the end.
    Returns (s, tau) with tau = s - t."""
    if max_offset < 0:
        raise ValueError(f"latency augmentation: max offset must be >= 0, got {max_offset}")
    frames = np.asarray(frames, dtype=np.int64)
    tau = rng.integers(0, max_offset + 1, size=len(frames))
    s = np.minimum(frames + tau, episode_end[frames] - 1).astype(np.int64)
    return s, s - frames
