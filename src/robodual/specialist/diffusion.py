"""Diffusion training targets and DDIM sampling with classifier-free guidance.

Uses diffusers' DDIMScheduler (100 training steps, 5 inference steps, squared-cosine schedule).
The paper's appendix A predicts the clean sample rather than the noise; its equation 2 is
written for noise prediction, and both are supported through `prediction_type`.
"""

from __future__ import annotations

import dataclasses

import torch
from diffusers import DDIMScheduler

from ..records import SpecialistCondition
from .configuration import SpecialistConfig
from . import fast as _fast
from .modeling import EncodedCondition, SpecialistModel


def make_scheduler(cfg: SpecialistConfig) -> DDIMScheduler:
    return DDIMScheduler(
        num_train_timesteps=cfg.num_train_timesteps,
        beta_schedule=cfg.beta_schedule,
        prediction_type=cfg.prediction_type,
        clip_sample=cfg.clip_sample,
        clip_sample_range=1.0,
        set_alpha_to_one=True,
        steps_offset=0,
    )


def training_loss(
    model: SpecialistModel | torch.nn.Module,
    cfg: SpecialistConfig,
    scheduler: DDIMScheduler,
    actions: torch.Tensor,
    cond: SpecialistCondition,
    action_mask: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Denoising loss on normalised actions (B, k_s, A); action_mask (B, k_s) marks real (not padded) steps.

    `model` may be a DistributedDataParallel wrapper of the SpecialistModel. Each condition is
    dropped per sample with its configured probability, so the unconditional branch used by
    guidance is trained too.
    """
    B, device = actions.shape[0], actions.device
    rand = lambda *shape: torch.rand(*shape, generator=generator, device=device)  # noqa: E731
    noise = torch.randn(actions.shape, generator=generator, device=device, dtype=actions.dtype)
    t = torch.randint(0, scheduler.config.num_train_timesteps, (B,), generator=generator, device=device)
    noisy = scheduler.add_noise(actions, noise, t)
    drop = {
        "proprio": rand(B) < cfg.proprio_drop_prob,
        "latents": rand(B) < cfg.latents_drop_prob,
        "generalist_actions": rand(B) < cfg.generalist_actions_drop_prob,
    }
    pred = model(noisy, t, cond, drop)
    if cfg.prediction_type == "sample":
        target = actions
    elif cfg.prediction_type == "epsilon":
        target = noise
    else:
        target = scheduler.get_velocity(actions, noise, t)
    err = (pred.float() - target.float()).pow(2).mean(-1)
    if action_mask is None:
        return err.mean()
    m = action_mask.float()
    return (err * m).sum() / m.sum().clamp_min(1.0)


def guidance_drop(cfg: SpecialistConfig, batch: int, device: torch.device) -> dict[str, torch.Tensor]:
    """The unconditional branch: every guided condition replaced by its null."""
    return {c: torch.ones(batch, dtype=torch.bool, device=device) for c in cfg.guided_conditions}


def guided(cond_out: torch.Tensor, uncond_out: torch.Tensor, scale: float) -> torch.Tensor:
    """Classifier-free guidance: uncond + scale * (cond - uncond)."""
    return uncond_out + scale * (cond_out - uncond_out)


class DDIMSteps:
    """`DDIMScheduler.step` for the deterministic (eta = 0) sampler, with the per-step
    coefficients computed once per `set_timesteps` instead of once per call.

    The coefficients are the same 0-d tensors, combined by the same operations in the same order
    as in diffusers' `DDIMScheduler.step`, so results are bitwise identical (checked by
    tests/test_bench.py). Configurations it does not reproduce (dynamic thresholding, a scheduler
    other than DDIMScheduler) fall back to `scheduler.step`.
    """

    def __init__(self, scheduler: DDIMScheduler, num_inference_steps: int, device: torch.device | str | None = None):
        scheduler.set_timesteps(num_inference_steps, device=device)
        self.scheduler = scheduler
        self.timesteps = scheduler.timesteps
        c = scheduler.config
        self.prediction_type = c.prediction_type
        self.clip = float(c.clip_sample_range) if c.clip_sample else None
        self.exact = (
            type(scheduler) is DDIMScheduler
            and not c.thresholding
            and c.prediction_type in ("epsilon", "sample", "v_prediction")
        )
        self.coefs: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = []
        self._n = len(self.timesteps)
        if not self.exact:
            return
        ratio = c.num_train_timesteps // scheduler.num_inference_steps
        for t in self.timesteps.tolist():
            prev = t - ratio
            a_t = scheduler.alphas_cumprod[t]
            a_prev = scheduler.alphas_cumprod[prev] if prev >= 0 else scheduler.final_alpha_cumprod
            b_t = 1 - a_t
            # eta = 0: std_dev_t = 0, so the direction coefficient is (1 - a_prev - 0) ** 0.5
            self.coefs.append((a_t ** (0.5), b_t ** (0.5), a_prev ** (0.5), (1 - a_prev) ** (0.5)))

    def __len__(self) -> int:
        return self._n

    def step(
        self, i: int, model_output: torch.Tensor, sample: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """x_{t_i} -> x_{t_{i+1}} (the `prev_sample` of `scheduler.step(model_output, timesteps[i], sample)`)."""
        if not self.exact:
            return self.scheduler.step(model_output, self.timesteps[i], sample, generator=generator).prev_sample
        sa, sb, sa_prev, dir_coef = self.coefs[i]
        if self.prediction_type == "sample":
            x0 = model_output
            eps = (sample - sa * x0) / sb
        elif self.prediction_type == "epsilon":
            x0 = (sample - sb * model_output) / sa
            eps = model_output
        else:  # v_prediction
            x0 = sa * sample - sb * model_output
            eps = sa * model_output + sb * sample
        if self.clip is not None:
            x0 = x0.clamp(-self.clip, self.clip)
        return sa_prev * x0 + dir_coef * eps


def encode_for_sampling(
    model: SpecialistModel, cond: SpecialistCondition, guidance_scale: float | None = None
) -> tuple[EncodedCondition, bool]:
    """The per-control-step part of sampling: sensor encoders + resampler (run once, shared by
    both guidance branches) and the condition / cross-attention keys and values.

    Returns the encoded condition (2B rows with guidance: conditional first) and whether guidance
    is used.
    """
    cfg = model.cfg
    scale = cfg.guidance_scale if guidance_scale is None else guidance_scale
    B, device = cond.batch_size, cond.proprio.device
    sensor_tokens = model.encode_sensors(cond.images)
    use_cfg = scale != 1.0 and len(cfg.guided_conditions) > 0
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


def denoise_loop(
    model: SpecialistModel,
    scheduler: DDIMScheduler,
    enc: EncodedCondition,
    x: torch.Tensor,
    *,
    use_cfg: bool,
    guidance_scale: float | None = None,
    num_inference_steps: int | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """The DDIM loop from the initial noise x (B, k_s, A) to the clean sample, given `enc`."""
    cfg = model.cfg
    scale = cfg.guidance_scale if guidance_scale is None else guidance_scale
    device = x.device
    steps = num_inference_steps or cfg.num_inference_steps
    ddim = DDIMSteps(scheduler, steps, device=device)
    repeats = 2 if use_cfg else 1
    if _fast.supports(model):
        run = _fast.FastDenoiser(model, enc, ddim.timesteps, repeats)
    else:
        def run(i: int, x: torch.Tensor) -> torch.Tensor:
            inp = torch.cat([x] * repeats) if repeats > 1 else x
            return model.denoise(inp, ddim.timesteps[i].expand(inp.shape[0]).to(device), enc)

    for i in range(len(ddim)):
        out = run(i, x)
        if use_cfg:
            out = guided(*out.chunk(2), scale)
        x = ddim.step(i, out, x, generator)
    return x


@torch.no_grad()
def sample(
    model: SpecialistModel,
    scheduler: DDIMScheduler,
    cond: SpecialistCondition,
    *,
    guidance_scale: float | None = None,
    num_inference_steps: int | None = None,
    generator: torch.Generator | None = None,
    noise: torch.Tensor | None = None,
) -> torch.Tensor:
    """Sample a normalised action chunk (B, k_s, A).

    The condition is encoded once (sensor tokens and the cross-attention keys/values are shared
    by every denoising step); with guidance both branches run as one batch of 2B. The denoiser
    runs through `specialist.fast.FastDenoiser` (same function, fewer ops) when the model
    supports it, and the DDIM update through `DDIMSteps` (bitwise equal to `scheduler.step`).
    """
    cfg = model.cfg
    with torch.inference_mode():
        enc, use_cfg = encode_for_sampling(model, cond, guidance_scale)
        dtype = enc.cond_vec.dtype
        B, device = cond.batch_size, cond.proprio.device
        x = noise if noise is not None else torch.randn(
            B, cfg.chunk_size, cfg.action_dim, generator=generator, device=device, dtype=dtype
        )
        x = denoise_loop(
            model, scheduler, enc, x, use_cfg=use_cfg, guidance_scale=guidance_scale,
            num_inference_steps=num_inference_steps, generator=generator,
        )
    # a normal tensor (not an inference tensor), so callers may modify it in place
    return x.clone()
