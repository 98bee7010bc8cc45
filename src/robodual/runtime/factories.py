"""Generalists a worker process can build (`WorkerSpec.factory` names one of these)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


def load_generalist(path: str, device: str = "cpu"):
    """A trained generalist from its run or policy directory."""
    from ..policies.generalist_policy import GeneralistPolicy

    return GeneralistPolicy.from_pretrained(path, device=device).generalist


#: The benchmark's timing generalist: the tiny backend's code at a realistic size (~300M
#: parameters in its decoder: 24 layers of width 1024), random weights. Decoding cost depends
#: on the architecture, not on the weights.
TIMING_CONFIG: dict[str, Any] = dict(
    width=1024, layers=24, heads=16, vision_layers=2, patch_size=16, image_size=224, action_dim=7,
    chunk_size=8, text_max_tokens=16,
)


def timing_generalist(device: str = "cpu", seed: int = 0, image_key: str = "observation.images.rgb",
                      **overrides: Any):
    from ..data.stats import NormStats
    from ..generalist.configuration import GeneralistConfig
    from ..generalist.tiny import TinyGeneralist

    cfg = GeneralistConfig(backend="tiny", image_keys=[image_key], **{**TIMING_CONFIG, **overrides})
    cfg.validate()
    z = np.zeros(cfg.action_dim)
    stats = {"action": NormStats(mean=z, std=z + 1, min=z - 1, max=z + 1)}
    torch.manual_seed(seed)
    return TinyGeneralist(cfg, stats).to(device).eval()
