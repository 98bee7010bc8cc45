"""Training-time augmentation: image shifts, and noise on the generalist's actions."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Pad by edge replication and crop back at a random offset per sample (DrQ-style shift)."""
    if pad <= 0:
        return images
    B, C, H, W = images.shape
    padded = F.pad(images, (pad,) * 4, mode="replicate")
    dx = torch.randint(0, 2 * pad + 1, (B,), generator=generator, device=images.device)
    dy = torch.randint(0, 2 * pad + 1, (B,), generator=generator, device=images.device)
    rows = (dy[:, None] + torch.arange(H, device=images.device)[None])  # (B, H)
    cols = (dx[:, None] + torch.arange(W, device=images.device)[None])  # (B, W)
    b = torch.arange(B, device=images.device)[:, None, None]
    out = padded.permute(0, 2, 3, 1)[b, rows[:, :, None], cols[:, None, :]]  # (B, H, W, C)
    return out.permute(0, 3, 1, 2).contiguous()


def perturb_generalist_actions(actions: torch.Tensor, std: float, tokenizer, generator: torch.Generator | None = None
                               ) -> torch.Tensor:
    """The generalist's discretized chunk with Gaussian noise of `std` (normalised action units) on
    every entry, snapped back to the bin centres the generalist can emit (`tokenizer.discretize`,
    clipped to [-1, 1]), so the specialist trains on generalist actions as wrong as they are on
    frames the generalist never saw, in the form it meets at control time. std 0 returns
    `actions` itself and draws nothing."""
    if std <= 0:
        return actions
    noise = torch.randn(actions.shape, generator=generator, device=actions.device, dtype=torch.float32)
    return tokenizer.discretize(actions.float() + std * noise).to(actions.dtype)
