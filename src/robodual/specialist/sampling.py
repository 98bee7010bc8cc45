"""How the specialist samples an action chunk at deploy time: one home for the sampling settings.

`SamplingOptions` holds the guidance scale and interval, the DDIM timestep spacing, the number of
denoising steps and the inference runtime. A field left None is the checkpoint's (its
`SpecialistConfig`, what it was trained and measured with). A policy takes options with
`set_sampling` (evaluation, serving and export choose them); they are never written back into
the checkpoint's config.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from .configuration import TIMESTEP_SPACINGS, SpecialistConfig, valid_guidance_interval
from .diffusion import INFERENCE_MODES


def _fail(name: str, expected: str, value: Any) -> None:
    raise ValueError(f"sampling options: {name} must be {expected}, got {value!r}")


@dataclass(frozen=True)
class SamplingOptions:
    """Deploy-time sampling settings; None: the checkpoint's.

    Args:
        guidance_scale: classifier-free guidance scale (1: none; the paper's is 3).
        guidance_interval: (low, high): the noise levels t / (T - 1) guidance applies to
            ((0, 1): every step, the paper's).
        timestep_spacing: which training steps DDIM visits, one of TIMESTEP_SPACINGS.
        num_inference_steps: denoising steps (the paper's 5).
        inference: how sampling runs, one of `diffusion.INFERENCE_MODES` ("auto": the ONNX graph
            on a CPU with onnxruntime for a single observation, else the fast path where it
            covers the model, else the plain module code).
    """

    guidance_scale: float | None = None
    guidance_interval: tuple[float, float] | None = None
    timestep_spacing: str | None = None
    num_inference_steps: int | None = None
    inference: str = "auto"

    def __post_init__(self) -> None:
        if isinstance(self.guidance_interval, list):  # as JSON and TOML store it
            object.__setattr__(self, "guidance_interval", tuple(self.guidance_interval))
        g = self.guidance_scale
        if g is not None and (isinstance(g, bool) or not isinstance(g, (int, float)) or not math.isfinite(g) or g < 0):
            _fail("guidance_scale", "a finite number >= 0", g)
        gi = self.guidance_interval
        if gi is not None and not valid_guidance_interval(gi):
            _fail("guidance_interval", "two numbers low, high with 0 <= low <= high <= 1", gi)
        if self.timestep_spacing is not None and self.timestep_spacing not in TIMESTEP_SPACINGS:
            _fail("timestep_spacing", f"one of {TIMESTEP_SPACINGS}", self.timestep_spacing)
        n = self.num_inference_steps
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            _fail("num_inference_steps", "an integer >= 1", n)
        if self.inference not in INFERENCE_MODES:
            _fail("inference", f"one of {INFERENCE_MODES}", self.inference)

    def overrides(self) -> dict[str, Any]:
        """The SpecialistConfig fields these options set."""
        fields = ("guidance_scale", "guidance_interval", "timestep_spacing", "num_inference_steps")
        return {k: getattr(self, k) for k in fields if getattr(self, k) is not None}

    def apply_to(self, cfg: SpecialistConfig) -> SpecialistConfig:
        """A copy of `cfg` that samples with these options (`cfg` itself is left as it is)."""
        out = dataclasses.replace(cfg, **{k: (float(v) if k == "guidance_scale" else v)
                                          for k, v in self.overrides().items()})
        out.validate()
        return out

    def resolved(self, cfg: SpecialistConfig) -> "SamplingOptions":
        """Every field set: these options' where given, else `cfg`'s."""
        eff = self.apply_to(cfg)
        return SamplingOptions(eff.guidance_scale, tuple(eff.guidance_interval), eff.timestep_spacing,
                               eff.num_inference_steps, self.inference)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        if d["guidance_interval"] is not None:
            d["guidance_interval"] = list(d["guidance_interval"])
        return d
