"""Training-time augmentation: image shifts and colour jitter, and noise on the generalist's actions."""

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


#: RGB -> YIQ (luma, two chroma axes) and back: a hue shift is a rotation of the chroma plane.
_YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])


def color_jitter(images: torch.Tensor, strength: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Per-sample brightness, contrast, saturation and hue jitter of float (B, 3, H, W) images in
    [0, 1], as LeRobot's default image transforms (brightness and contrast x[0.8, 1.2],
    saturation x[0.5, 1.5], hue +-0.05 turn) at `strength` 1, scaled linearly by it (0: off, the
    images themselves, nothing drawn). Applied in that order; the result is clipped to [0, 1]."""
    if strength <= 0:
        return images
    B, dev = images.shape[0], images.device

    def factor(width: float) -> torch.Tensor:
        u = torch.rand(B, generator=generator, device=dev) * 2 - 1
        return (1 + width * strength * u).to(images.dtype)[:, None, None, None]

    x = images * factor(0.2)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * factor(0.2) + mean
    gray = (x * _YIQ[0].to(x)[None, :, None, None]).sum(1, keepdim=True)
    x = (x - gray) * factor(0.5) + gray
    angle = (torch.rand(B, generator=generator, device=dev) * 2 - 1) * 0.05 * strength * 2 * torch.pi
    yiq = torch.einsum("ij,bjhw->bihw", _YIQ.to(x), x)
    c, s = torch.cos(angle).to(x.dtype)[:, None, None], torch.sin(angle).to(x.dtype)[:, None, None]
    i, q = yiq[:, 1], yiq[:, 2]
    yiq = torch.stack([yiq[:, 0], c * i - s * q, s * i + c * q], dim=1)
    x = torch.einsum("ij,bjhw->bihw", torch.linalg.inv(_YIQ).to(x), yiq)
    return x.clamp_(0.0, 1.0)


def augment_images(images: torch.Tensor, tc, generator: torch.Generator | None = None) -> torch.Tensor:
    """A training run's image augmentation (`TrainConfig.random_shift`, `color_jitter`)."""
    return color_jitter(random_shift(images, tc.random_shift, generator), tc.color_jitter, generator)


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
