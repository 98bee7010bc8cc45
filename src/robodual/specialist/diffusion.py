"""Diffusion training targets and DDIM sampling with classifier-free guidance.

Uses diffusers' DDIMScheduler (100 training steps, 5 inference steps, squared-cosine schedule).
The paper's appendix A predicts the clean sample rather than the noise; its equation 2 is
written for noise prediction, and both are supported through `prediction_type`.
"""

from __future__ import annotations

import torch
from diffusers import DDIMScheduler

from ..records import SpecialistCondition
from .configuration import SpecialistConfig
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
    by every denoising step); with guidance both branches run as one batch of 2B.
    """
    cfg = model.cfg
    scale = cfg.guidance_scale if guidance_scale is None else guidance_scale
    B, device = cond.batch_size, cond.proprio.device
    sensor_tokens = model.encode_sensors(cond.images)
    enc: EncodedCondition = model.encode_condition(cond, sensor_tokens=sensor_tokens)
    use_cfg = scale != 1.0 and len(cfg.guided_conditions) > 0
    if use_cfg:
        uncond = model.encode_condition(cond, guidance_drop(cfg, B, device), sensor_tokens=sensor_tokens)
        enc = enc.repeat_for_guidance(uncond)
    dtype = enc.cond_vec.dtype
    x = noise if noise is not None else torch.randn(
        B, cfg.chunk_size, cfg.action_dim, generator=generator, device=device, dtype=dtype
    )
    scheduler.set_timesteps(num_inference_steps or cfg.num_inference_steps, device=device)
    for t in scheduler.timesteps:
        inp = torch.cat([x, x]) if use_cfg else x
        out = model.denoise(inp, t.expand(inp.shape[0]).to(device), enc)
        if use_cfg:
            out = guided(*out.chunk(2), scale)
        x = scheduler.step(out, t, x, generator=generator).prev_sample
    return x
