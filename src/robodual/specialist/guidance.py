"""Classifier-free guidance at sampling time: the unconditional branch (every guided condition
replaced by its null), the encoding of both branches as one batch, and their combination.

Training's side of guidance (which conditions are dropped, how often) is
`diffusion.condition_drops`; both read `SpecialistConfig.guided_conditions`.
"""

from __future__ import annotations

import dataclasses

import torch

from ..records import SpecialistCondition
from . import inference as _inference
from .configuration import SpecialistConfig
from .modeling import EncodedCondition, SpecialistModel


def guidance_drop(cfg: SpecialistConfig, batch: int, device: torch.device) -> dict[str, torch.Tensor]:
    """The unconditional branch: every guided condition replaced by its null."""
    return {c: torch.ones(batch, dtype=torch.bool, device=device) for c in cfg.guided_conditions}


def guided(cond_out: torch.Tensor, uncond_out: torch.Tensor, scale: float) -> torch.Tensor:
    """Classifier-free guidance: uncond + scale * (cond - uncond)."""
    return uncond_out + scale * (cond_out - uncond_out)


def guided_steps(cfg: SpecialistConfig, timesteps) -> list[bool]:
    """For each sampling step (its timestep t), whether guidance applies: t / (T - 1) inside
    `cfg.guidance_interval` (T = num_train_timesteps); the other steps take the conditional
    branch alone."""
    low, high = cfg.guidance_interval
    top = max(1, cfg.num_train_timesteps - 1)
    return [low <= float(t) / top <= high for t in timesteps]


def combine(out: torch.Tensor, scale: float) -> torch.Tensor:
    """The guided output of a step from its stacked branches (conditional rows first). A step
    outside the guidance interval runs the conditional rows alone (`step_branches`)."""
    cond_out, uncond_out = out.chunk(2)
    return guided(cond_out, uncond_out, scale)


def step_branches(use_cfg: bool, guided_steps: list[bool]) -> list[int]:
    """The branches each sampling step runs: both (2) on a guided step, else the conditional
    one (1), whose output is the step's output: an unguided step costs half a guided one."""
    return [2 if use_cfg and g else 1 for g in guided_steps]


def denoising_loop(denoiser, stepper, x: torch.Tensor, branches: list[int], scale: float) -> torch.Tensor:
    """The one sampling loop, from the initial noise x to the clean sample, on every path (eager,
    fast, and the ONNX graph, which traces it):

        for each step i: out = denoiser(i, x, branches[i]); x = stepper(i, guided out, x)

    denoiser(i, x, n): the model output at step i for x, both guidance branches stacked
    (conditional rows first) when n == 2, the conditional rows alone when n == 1;
    stepper(i, out, x): the scheduler's update from step i to the next listed timestep."""
    for i, n in enumerate(branches):
        out = denoiser(i, x, n)
        x = stepper(i, combine(out, scale) if n == 2 else out, x)
    return x


def uses_guidance(cfg: SpecialistConfig, scale: float) -> bool:
    """Whether sampling at `scale` runs the unconditional branch (scale 1 is the conditional model)."""
    return scale != 1.0 and len(cfg.guided_conditions) > 0


def encode_branches(model: SpecialistModel, cond: SpecialistCondition, guidance_scale: float | None,
                    fast: bool) -> tuple[EncodedCondition, bool]:
    """The per-control-step encoding: sensor encoders + resamplers (run once, shared by both
    branches) and the condition / cross-attention keys and values; with guidance 2B rows,
    conditional first. fast: sensors through specialist/inference.py. Returns (enc, guided?)."""
    cfg = model.cfg
    scale = cfg.guidance_scale if guidance_scale is None else guidance_scale
    B, device = cond.batch_size, cond.proprio.device
    sensor_tokens = _inference.encode_sensors(model, cond.images) if fast else model.encode_sensors(cond.images)
    use_cfg = uses_guidance(cfg, scale)
    if not use_cfg:
        return model.encode_condition(cond, sensor_tokens=sensor_tokens), use_cfg
    # Both branches in one call: the condition stacked twice with the guided conditions dropped
    # for the second copy only. Same rows as enc.repeat_for_guidance(uncond) (the drop is per
    # sample), but the condition projections and every block's context keys/values run once.
    drop = {k: torch.cat([torch.zeros_like(v), v]) for k, v in guidance_drop(cfg, B, device).items()}
    sensor_tokens = None if sensor_tokens is None else torch.cat([sensor_tokens, sensor_tokens])
    enc = model.encode_condition(_stack_twice(cond), drop, sensor_tokens=sensor_tokens)
    return enc, use_cfg


def _stack_twice(cond: SpecialistCondition) -> SpecialistCondition:
    def twice(v):
        if isinstance(v, torch.Tensor):
            return torch.cat([v, v])
        if isinstance(v, dict):
            return {k: twice(x) for k, x in v.items()}
        return v

    return dataclasses.replace(cond, **{f.name: twice(getattr(cond, f.name)) for f in dataclasses.fields(cond)})
