"""Camera images as model inputs."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def images_to_tensor(images: np.ndarray | torch.Tensor, size: int, device: torch.device | str) -> torch.Tensor:
    """Camera images -> float (B, C, size, size) in [0, 1] on `device`.

    Takes uint8 (B, H, W, C) or (H, W, C) arrays or tensors, or float (B, C, H, W) tensors already in
    [0, 1] (e.g. augmented in training), which are only moved and resized.
    """
    x = torch.as_tensor(images, device=device)
    if x.is_floating_point() and x.ndim == 4 and x.shape[1] == 3:
        pass  # already (B, 3, H, W) in [0, 1]
    else:
        if x.ndim == 3:
            x = x[None]
        if x.ndim != 4:
            raise ValueError(f"images must be (B, H, W, C) or (H, W, C), got shape {tuple(x.shape)}")
        x = x.permute(0, 3, 1, 2).float().div_(255.0)
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x
