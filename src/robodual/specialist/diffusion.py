"""Diffusion training targets and sampling with classifier-free guidance.

The noise scheduler is a config field (`SpecialistConfig.noise_scheduler_type`, "DDIM" by
default: the paper's 100 training / 5 inference steps, squared-cosine schedule); `make_scheduler`
builds any diffusers scheduler of the DDPM family from the config, and `sample` takes whichever
scheduler object it is given. The paper's appendix A predicts the clean sample rather than the
noise; its equation 2 is written for noise prediction; both (and v-prediction) are supported
through `prediction_type`.

`sample(..., inference=...)` picks how a control step runs: "eager" is the plain module code of
`modeling.py` and the scheduler's own `step`; "fast" is `specialist/inference.py` (same function,
fewer ops; DDIM only) and raises when that does not cover the model or scheduler; "auto" (the
default) is "fast" where covered, else "eager" with a one-time warning saying why; "ort" compiles
the fast path into one ONNX graph for this call (`specialist/graph_runtime.GraphSampler`; CPU,
float32, needs onnxruntime) and raises when it cannot run. Repeated graph calls go through a
`GraphSampler` held by its owner: `SpecialistPolicy` compiles one and, with "auto", prefers it
on a CPU for a single observation (`resolve_inference` says which path a call takes).
"""

from __future__ import annotations

import inspect
import warnings

import torch
from diffusers import DDIMScheduler, DDPMScheduler, SchedulerMixin

from ..records import SpecialistCondition
from . import graph_runtime as _graph
from . import inference as _inference
from .guidance import (  # noqa: F401  (combine, guidance_drop, guided: part of this API)
    combine, denoising_loop, encode_branches, guidance_drop, guided, guided_steps, step_branches)
from .configuration import GUIDABLE, SpecialistConfig, scheduler_class
from .modeling import EncodedCondition, SpecialistModel

INFERENCE_MODES = ("auto", "fast", "eager", "ort")


def make_scheduler(cfg: SpecialistConfig) -> SchedulerMixin:
    """The diffusers scheduler `cfg.noise_scheduler_type` names, built from the config's diffusion
    fields; options the scheduler class does not take (e.g. DPM-Solver's missing clip_sample)
    are left out. DDIM is exactly the paper's: 100 steps, squared cosine, no thresholding; its 5
    inference steps are [99, 74, 50, 25, 0] with the default `timestep_spacing` "linspace"
    ([99, 79, 59, 39, 19] with "trailing"; [80, 60, 40, 20, 0] with "leading", which configs
    saved before the field existed load as)."""
    cls = scheduler_class(cfg.noise_scheduler_type)
    options = dict(
        num_train_timesteps=cfg.num_train_timesteps,
        beta_schedule=cfg.beta_schedule,
        prediction_type=cfg.prediction_type,
        clip_sample=cfg.clip_sample,
        clip_sample_range=1.0,
        set_alpha_to_one=True,
        steps_offset=0,
        timestep_spacing=cfg.timestep_spacing,
    )
    params = inspect.signature(cls.__init__).parameters
    return cls(**{k: v for k, v in options.items() if k in params})


def _alphas_cumprod(scheduler, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    ac = getattr(scheduler, "alphas_cumprod", None)
    if ac is None:
        raise ValueError(f"{type(scheduler).__name__} has no alphas_cumprod; training needs a DDPM-style scheduler")
    return ac.to(device=like.device, dtype=like.dtype)[t].view(-1, *[1] * (like.ndim - 1))


def add_noise(scheduler, actions: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The forward process of section 3.3, a_t = sqrt(abar_t) a_0 + sqrt(1 - abar_t) eps.

    DDIM's and DDPM's `add_noise` compute exactly this and are used as they are; other schedulers'
    `add_noise` either index their current inference schedule (DPM-Solver) or work in sigma space
    (Euler), so the formula is applied to their `alphas_cumprod` (sampling then feeds the model
    `scheduler.scale_model_input(x, t)`, which is this same variance-preserving sample).
    """
    if isinstance(scheduler, (DDIMScheduler, DDPMScheduler)):
        return scheduler.add_noise(actions, noise, t)
    a = _alphas_cumprod(scheduler, t, actions)
    return a ** 0.5 * actions + (1 - a) ** 0.5 * noise


def training_loss(
    model: SpecialistModel | torch.nn.Module,
    cfg: SpecialistConfig,
    scheduler: SchedulerMixin,
    actions: torch.Tensor,
    cond: SpecialistCondition,
    action_mask: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Denoising loss on normalised actions (B, k_s, A); action_mask (B, k_s) marks real (not padded) steps.

    `model` may be a DistributedDataParallel wrapper of the SpecialistModel. Conditions are
    dropped per sample as `condition_drops` says, so both guidance branches sampling evaluates
    are trained.
    """
    B, device = actions.shape[0], actions.device
    noise = torch.randn(actions.shape, generator=generator, device=device, dtype=actions.dtype)
    t = torch.randint(0, scheduler.config.num_train_timesteps, (B,), generator=generator, device=device)
    noisy = add_noise(scheduler, actions, noise, t)
    drop = condition_drops(cfg, B, generator, device)
    pred = model(noisy, t, cond, drop)
    if cfg.prediction_type == "sample":
        target = actions
    elif cfg.prediction_type == "epsilon":
        target = noise
    elif isinstance(scheduler, (DDIMScheduler, DDPMScheduler)):
        target = scheduler.get_velocity(actions, noise, t)
    else:
        a = _alphas_cumprod(scheduler, t, actions)
        target = a ** 0.5 * noise - (1 - a) ** 0.5 * actions
    err = (pred.float() - target.float()).pow(2).mean(-1)
    if action_mask is None:
        return err.mean()
    m = action_mask.float()
    return (err * m).sum() / m.sum().clamp_min(1.0)


def condition_drops(
    cfg: SpecialistConfig, batch: int, generator: torch.Generator | None = None, device: torch.device | str | None = None
) -> dict[str, torch.Tensor]:
    """The training drops: condition name (every entry of GUIDABLE) -> (batch,) bool, True drops it.

    A sample is unconditional with probability `cfg.uncond_prob` (the paper's 0.1): then every
    guided condition is dropped together, the exact branch `guidance_drop` builds at sampling;
    of those, a share `cfg.uncond_stale_prob` drops the generalist actions too, the
    unconditional branch of a stale tick (empty window). Independently of that, each condition
    is dropped alone with its `*_drop_prob` (generalist actions 0.1: the conditional branch of a
    stale tick; proprio and latents 0 by default). With the defaults and guided_conditions
    (proprio, latents): 81% of samples fully conditional, 9% conditional without generalist
    actions, 4.5% unconditional with them and 5.5% fully null.

    Drawing independent drops per condition at 0.1 instead would train the joint drop that
    guidance uses on ~1% of samples and the fully null one on ~0.1%, and guidance at scale 3
    (3 cond - 2 uncond) doubles every error of that branch. The draws come from `generator`
    in a fixed order (5 uniform vectors), so training stays deterministic.
    """
    rand = lambda: torch.rand(batch, generator=generator, device=device)  # noqa: E731
    probs = {
        "proprio": cfg.proprio_drop_prob,
        "latents": cfg.latents_drop_prob,
        "generalist_actions": cfg.generalist_actions_drop_prob,
    }
    drop = {c: rand() < probs[c] for c in GUIDABLE}
    uncond = rand() < cfg.uncond_prob
    stale = uncond & (rand() < cfg.uncond_stale_prob)
    for c in cfg.guided_conditions:
        drop[c] = drop[c] | uncond
    drop["generalist_actions"] = drop["generalist_actions"] | stale
    return drop


# --- choosing the inference path --------------------------------------------------------------
_warned: set[str] = set()  # reasons already reported by inference="auto"


def use_fast_path(model: SpecialistModel, scheduler, inference: str) -> bool:
    """Resolve `inference` for this model and scheduler (None: the model alone, for encoding).

    "eager" -> False; "fast" (and "ort", whose graph is the fast path) -> True, or a ValueError
    naming what the fast path does not cover; "auto" -> whether it is covered, warning once per
    reason when it is not.
    """
    if inference not in INFERENCE_MODES:
        raise ValueError(f"inference must be one of {INFERENCE_MODES}, got {inference!r}")
    if inference == "eager":
        return False
    reason = _inference.supports(model, scheduler)
    if reason is None:
        return True
    if inference in ("fast", "ort"):
        raise ValueError(
            f"inference={inference!r}: specialist/inference.py does not cover this: {reason}. "
            "Use inference='eager' (the plain module code), or 'auto' to fall back to it with a warning."
        )
    if reason not in _warned:
        _warned.add(reason)
        warnings.warn(
            f"specialist sampling runs the plain module code (inference='eager'): the fast path of "
            f"specialist/inference.py does not cover this: {reason}. Pass inference='eager' to choose it explicitly.",
            stacklevel=2,
        )
    return False


def graph_reason(model: SpecialistModel, scheduler, cond: SpecialistCondition) -> str | None:
    """Why this call cannot run through ONNX Runtime (None: it can)."""
    if not _graph.onnxruntime_available():
        return "onnxruntime is not installed (pip install onnxruntime)"
    devices = {t.device.type for t in (cond.proprio, *cond.images.values(), cond.latents, cond.generalist_actions)
               if isinstance(t, torch.Tensor)}
    if devices - {"cpu"}:
        return f"the condition is on {sorted(devices)}; the graph runs on the CPU"
    if cond.proprio.dtype != torch.float32:
        return f"the condition is {cond.proprio.dtype}; the graph takes float32"
    if next(model.parameters()).device.type != "cpu":
        return "the model is not on the CPU"
    return _graph.graph_refusal(model, scheduler)


def resolve_inference(model: SpecialistModel, scheduler, inference: str, cond: SpecialistCondition) -> str:
    """The path a policy's control step takes for this call: "ort" (its compiled graph), "fast" or
    "eager". "auto" takes the graph for a single observation (batch 1, the control loop's case)
    where it can run, and the fast path for a batch, where the graph's gain over it is gone (at
    the paper's size and batch 4 the graph is the slower of the two)."""
    if inference == "ort":
        reason = graph_reason(model, scheduler, cond)
        if reason is not None:
            raise ValueError(f"inference='ort' cannot run: {reason}. Use inference='fast' or 'auto'.")
        return "ort"
    fast = use_fast_path(model, scheduler, inference)
    if inference == "auto" and fast and cond.batch_size == 1 and graph_reason(model, scheduler, cond) is None:
        return "ort"
    return "fast" if fast else "eager"


# --- sampling ---------------------------------------------------------------------------------
def encode_for_sampling(
    model: SpecialistModel, cond: SpecialistCondition, guidance_scale: float | None = None, *, inference: str = "auto"
) -> tuple[EncodedCondition, bool]:
    """The per-control-step part of sampling: sensor encoders + resampler (run once, shared by
    both guidance branches) and the condition / cross-attention keys and values.

    Returns the encoded condition (2B rows with guidance: conditional first) and whether guidance
    is used. `inference` as in `sample` (only the model is checked here).
    """
    return encode_branches(model, cond, guidance_scale, use_fast_path(model, None, inference))


def denoise_loop(
    model: SpecialistModel,
    scheduler: SchedulerMixin,
    enc: EncodedCondition,
    x: torch.Tensor,
    *,
    use_cfg: bool,
    guidance_scale: float | None = None,
    num_inference_steps: int | None = None,
    generator: torch.Generator | None = None,
    inference: str = "auto",
) -> torch.Tensor:
    """The denoising loop from the initial noise x (B, k_s, A) to the clean sample, given `enc`."""
    fast = use_fast_path(model, scheduler, inference)
    return _denoise(model, scheduler, enc, x, use_cfg, guidance_scale, num_inference_steps, generator, fast)


def _denoise(model, scheduler, enc, x, use_cfg, guidance_scale, num_inference_steps, generator, fast: bool):
    cfg = model.cfg
    scale = cfg.guidance_scale if guidance_scale is None else guidance_scale
    steps = num_inference_steps or cfg.num_inference_steps
    if fast:  # the precomputed denoiser and DDIM coefficients of specialist/inference.py
        ddim = _inference.DDIMSteps(scheduler, steps, device=x.device)
        denoiser = _inference.FastDenoiser(model, enc, ddim.timesteps, 2 if use_cfg else 1)
        branches = step_branches(use_cfg, guided_steps(cfg, ddim.timesteps))
        return denoising_loop(denoiser, lambda i, out, x: ddim.step(i, out, x, generator), x, branches, scale)
    # eager: the plain module code and the scheduler's own step, as in a diffusers pipeline
    scheduler.set_timesteps(steps, device=x.device)
    sigma0 = scheduler.init_noise_sigma
    if not (isinstance(sigma0, (int, float)) and sigma0 == 1):
        x = x * sigma0
    timesteps = scheduler.timesteps
    enc_cond = enc.head(x.shape[0]) if use_cfg else enc  # the conditional branch's rows

    def denoiser(i: int, x: torch.Tensor, n: int) -> torch.Tensor:
        t = timesteps[i]
        inp = scheduler.scale_model_input(torch.cat([x] * n) if n > 1 else x, t)
        return model.denoise(inp, t.expand(inp.shape[0]).to(x.device), enc if n == 2 else enc_cond)

    def stepper(i: int, out: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return scheduler.step(out, timesteps[i], x, generator=generator).prev_sample

    return denoising_loop(denoiser, stepper, x, step_branches(use_cfg, guided_steps(cfg, timesteps)), scale)


@torch.no_grad()
def sample(
    model: SpecialistModel,
    scheduler: SchedulerMixin,
    cond: SpecialistCondition,
    generator: torch.Generator | None = None,
    *,
    inference: str = "auto",
    guidance_scale: float | None = None,
    num_inference_steps: int | None = None,
    noise: torch.Tensor | None = None,
) -> torch.Tensor:
    """Sample a normalised action chunk (B, k_s, A).

    The condition is encoded once (sensor tokens and the cross-attention keys/values are shared
    by every denoising step); with guidance both branches run as one batch of 2B on the guided
    steps (`guidance_interval`), the conditional B rows alone on the others.
    inference: "auto" (default: "fast" where covered, else "eager") | "fast" | "eager" | "ort" (a
    graph compiled for this call), see the module doc.
    noise: the initial sample (default: drawn from `generator`); schedulers whose initial noise
    is not unit-variance (Euler) scale it by their `init_noise_sigma`.
    """
    cfg = model.cfg
    if inference == "ort":
        resolve_inference(model, scheduler, inference, cond)  # refuses, with the reason, where it cannot run
        x = noise if noise is not None else torch.randn(
            cond.batch_size, cfg.chunk_size, cfg.action_dim, generator=generator, device=cond.proprio.device)
        return _graph.GraphSampler(model, scheduler).sample(cond, x, guidance_scale=guidance_scale,
                                                             num_inference_steps=num_inference_steps)
    path = "fast" if use_fast_path(model, scheduler, inference) else "eager"
    fast = path == "fast"
    with torch.inference_mode():
        enc, use_cfg = encode_branches(model, cond, guidance_scale, fast)
        dtype = enc.cond_vec.dtype
        B, device = cond.batch_size, cond.proprio.device
        x = noise if noise is not None else torch.randn(
            B, cfg.chunk_size, cfg.action_dim, generator=generator, device=device, dtype=dtype
        )
        x = _denoise(model, scheduler, enc, x, use_cfg, guidance_scale, num_inference_steps, generator, fast)
    # a normal tensor (not an inference tensor), so callers may modify it in place
    return x.clone()
