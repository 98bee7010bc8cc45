"""The benchmarks' timing generalist, which a runtime worker can build (`WorkerSpec.factory`
"robodual.evaluation.timing_generalist:timing_generalist")."""

from __future__ import annotations

from typing import Any

import torch


#: The benchmark's timing generalist: the tiny backend's code at a realistic size (~300M
#: parameters in its decoder: 24 layers of width 1024), random weights. Decoding cost depends
#: on the architecture, not on the weights.
TIMING_CONFIG: dict[str, Any] = dict(
    width=1024, layers=24, heads=16, vision_layers=2, patch_size=16, image_size=224, action_dim=7,
    chunk_size=8, text_max_tokens=16,
)


def timing_generalist(device: str = "cpu", seed: int = 0, image_key: str = "observation.images.rgb",
                      **overrides: Any):
    from ..generalist.configuration import TinyGeneralistConfig
    from ..generalist.tiny import TinyGeneralist

    cfg = TinyGeneralistConfig(image_keys=[image_key], **{**TIMING_CONFIG, **overrides})
    torch.manual_seed(seed)
    return TinyGeneralist(cfg).to(device).eval()
