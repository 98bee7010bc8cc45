"""Training-time image augmentation."""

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
