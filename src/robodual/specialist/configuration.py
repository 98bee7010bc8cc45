"""Configuration of the DiT specialist (paper section 3.2, appendices A and B, Table 5).

Every hyper-parameter the paper names is a field whose default is the paper's value; `paper()`
is exactly Table 5 and `cpu()` is a small variant that trains within minutes on two CPU cores.
Both dataclasses validate themselves on construction (`__post_init__` calls `validate()`); call
`validate()` again only after mutating a field.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

ENCODERS = ("vit", "hf")
GUIDABLE = ("proprio", "latents", "generalist_actions")
PREDICTION_TYPES = ("sample", "epsilon", "v_prediction")
BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
TIMESTEP_SPACINGS = ("leading", "trailing", "linspace")
LATENT_CONDITIONINGS = ("cross_attention", "film", "in_context")
# The spacing a config saved before `timestep_spacing` existed was sampled with: the scheduler
# class's own default (diffusers' DDIM and DDPM: "leading"; DPM-Solver, Euler, UniPC: "linspace").
_LEGACY_SPACING = {"DDIMScheduler": "leading", "DDPMScheduler": "leading", "DPMSolverMultistepScheduler": "linspace"}
# Short names of the schedulers the project uses (LeRobot's diffusion config spells them so); any
# other diffusers scheduler class is accepted by its class name, with or without "Scheduler".
SCHEDULER_ALIASES = {
    "DDIM": "DDIMScheduler",
    "DDPM": "DDPMScheduler",
    "DPMSolverMultistep": "DPMSolverMultistepScheduler",
}
_CHECKED_SCHEDULERS = set(SCHEDULER_ALIASES.values())  # known good, no diffusers import to validate


def scheduler_class_name(name: str) -> str:
    """"DDIM" / "DDIMScheduler" -> "DDIMScheduler" (the diffusers class name)."""
    name = SCHEDULER_ALIASES.get(name, name)
    return name if name.endswith("Scheduler") else name + "Scheduler"


def scheduler_class(name: str) -> type:
    """The diffusers scheduler class for `noise_scheduler_type`, or a ValueError saying why not.

    A usable class is a diffusers `SchedulerMixin` with `add_noise`, `set_timesteps` and `step`
    whose constructor takes num_train_timesteps, beta_schedule and prediction_type (the DDPM
    family: DDIM, DDPM, DPM-Solver, UniPC, PNDM, Euler, ...; not flow-matching schedulers).
    """
    import diffusers

    cls_name = scheduler_class_name(name)
    cls = getattr(diffusers, cls_name, None)
    if cls_name == "DDIMScheduler":  # diffusers' DDIM stepping to the next listed timestep (#11347)
        from .schedulers import DDIMScheduler as cls
    if not (isinstance(cls, type) and issubclass(cls, diffusers.SchedulerMixin)):
        raise ValueError(
            f"specialist config: noise_scheduler_type {name!r} is not a diffusers scheduler "
            f"(looked for diffusers.{cls_name}); expected one of {sorted(SCHEDULER_ALIASES)} or a diffusers "
            "scheduler class name such as 'UniPCMultistepScheduler'"
        )
    params = inspect.signature(cls.__init__).parameters
    missing = [p for p in ("num_train_timesteps", "beta_schedule", "prediction_type") if p not in params]
    lacks = [m for m in ("add_noise", "set_timesteps", "step") if not callable(getattr(cls, m, None))]
    if missing or lacks:
        raise ValueError(
            f"specialist config: noise_scheduler_type {name!r} ({cls_name}) is not a DDPM-style noise scheduler "
            f"(constructor lacks {missing}, methods lack {lacks}); expected a scheduler like DDIM, DDPM or DPMSolverMultistep"
        )
    return cls


def legacy_timestep_spacing(name: str) -> str:  # used by policies.pretrained.migrate
    """The timestep spacing scheduler `name` used before `SpecialistConfig.timestep_spacing`
    existed: the class's own default ("leading" for DDIM and DDPM). "leading" for a name that
    is no usable scheduler (validation then names the bad `noise_scheduler_type`)."""
    if not isinstance(name, str) or not name:
        return "leading"
    cls_name = scheduler_class_name(name)
    if cls_name in _LEGACY_SPACING:
        return _LEGACY_SPACING[cls_name]
    try:
        default = inspect.signature(scheduler_class(name).__init__).parameters.get("timestep_spacing")
    except ValueError:
        return "leading"
    value = None if default is None else default.default
    return value if value in TIMESTEP_SPACINGS else "leading"


def _fail(owner: str, name: str, expected: str, value: Any) -> None:
    raise ValueError(f"{owner}: {name} must be {expected}, got {value!r}")


#: The interval of a config saved before `guidance_interval` existed, and the paper's: every step.
LEGACY_GUIDANCE_INTERVAL = (0.0, 1.0)


def valid_guidance_interval(v: Any) -> bool:
    """Whether v is a `guidance_interval`: two numbers (low, high), 0 <= low <= high <= 1."""
    return (isinstance(v, (tuple, list)) and len(v) == 2
            and all(not isinstance(x, bool) and isinstance(x, (int, float)) and 0 <= x <= 1 for x in v)
            and v[0] <= v[1])


def _positive_int(owner: str, obj: Any, *names: str) -> None:
    for name in names:
        v = getattr(obj, name)
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            _fail(owner, name, "a positive integer", v)


def _positive_float(owner: str, obj: Any, *names: str) -> None:
    for name in names:
        v = getattr(obj, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            _fail(owner, name, "a positive number", v)


def _bool(owner: str, obj: Any, *names: str) -> None:
    for name in names:
        if not isinstance(getattr(obj, name), bool):
            _fail(owner, name, "True or False", getattr(obj, name))


def _probability(owner: str, obj: Any, *names: str) -> None:
    for name in names:
        v = getattr(obj, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v < 1.0:
            _fail(owner, name, "a probability in [0, 1)", v)


@dataclass
class SensorConfig:
    """One image-like sensor: its own encoder followed by a perceiver resampler (section 3.2).

    Args:
        name: the dataset feature key of the sensor, e.g. "observation.images.corner2"; unique
            within a SpecialistConfig.
        channels: input channels (3 for RGB; depth or tactile maps have their own count; the
            ViT's patchify layer takes any, section 3.2).
        image_size: square input resolution in pixels. Paper: 224 (appendix B).
        encoder: "vit" trains a ViT from scratch (the paper's encoder for non-RGB modalities);
            "hf" loads a frozen pretrained vision model, e.g. the paper's DINO for RGB (section
            3.2), from `pretrained_path`.
        pretrained_path: local Hugging Face model directory (with config.json); needed by "hf".
        layers: ViT layers. Paper: 6 (Table 5, sensory encoders).
        heads: ViT attention heads (also the resampler's when they divide its width). Paper: 8
            (Table 5).
        width: ViT hidden size. Paper: 256 (Table 5).
        mlp_ratio: ViT MLP hidden size / width. Paper: 4 (Table 5).
        patch_size: ViT patch size; image_size must be a multiple. Paper: 16, i.e. 196 tokens at
            224 px (Table 5, appendix B).
        resampler_tokens: learned queries of the perceiver resampler, i.e. tokens per sensor.
            Paper: 8 (Table 5, section 3.2).
        resampler_layers: resampler attention-pooling + MLP layers. Paper: 1 (Table 5).
        resampler_mlp_ratio: resampler MLP hidden size / width. Paper: 4 (Table 5).
    """

    name: str
    channels: int = 3
    image_size: int = 224
    encoder: str = "vit"
    pretrained_path: str | None = None
    layers: int = 6
    heads: int = 8
    width: int = 256
    mlp_ratio: float = 4.0
    patch_size: int = 16
    resampler_tokens: int = 8
    resampler_layers: int = 1
    resampler_mlp_ratio: float = 4.0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            _fail("sensor config", "name", "a non-empty string (the dataset feature key)", self.name)
        owner = f"sensor {self.name!r}"
        if self.encoder not in ENCODERS:
            _fail(owner, "encoder", f"one of {ENCODERS}", self.encoder)
        if self.encoder == "hf" and not self.pretrained_path:
            _fail(owner, "pretrained_path", "a local model directory for encoder 'hf'", self.pretrained_path)
        _positive_int(owner, self, "channels", "image_size", "layers", "heads", "width", "patch_size",
                      "resampler_tokens", "resampler_layers")
        _positive_float(owner, self, "mlp_ratio", "resampler_mlp_ratio")
        if self.encoder == "vit" and self.image_size % self.patch_size:
            _fail(owner, "image_size", f"a multiple of patch_size {self.patch_size}", self.image_size)
        if self.width % self.heads:
            _fail(owner, "width", f"divisible by heads {self.heads}", self.width)


@dataclass
class SpecialistConfig:
    """The DiT specialist (section 3.2). Data shapes (action_dim, proprio_dim, sensors) come from the dataset.

    Args:
        action_dim: action size A; one action is one token (section 3.2: a 7-DoF action is a
            "pixel with seven channels").
        proprio_dim: size of the proprioceptive state.
        chunk_size: predicted actions per step k_s. Paper: 8 ("Action Steps", Table 5; appendix A).
        layers: DiT blocks. Paper: 6 (Table 5).
        heads: DiT attention heads; width / heads must be even (RoPE). Paper: 8 (Table 5).
        width: DiT hidden size. Paper: 256 (Table 5).
        mlp_ratio: DiT MLP hidden size / width. Paper: 4 (Table 5).
        dropout: dropout in the DiT attention and MLP. Not in the paper: 0.
        sensors: one SensorConfig per image-like input, each with its own encoder + resampler.
        use_proprio: condition on the proprio state (MLP + time embedding -> adaLN, section 3.2).
        use_sensors: condition on the sensors' resampled tokens (cross-attention).
        use_latents: condition on generalist latents, or the instruction's text embedding in a
            specialist-only policy (how: `latent_conditioning`).
        latent_conditioning: how the latents condition the DiT: "cross_attention" (paper: they
            are keys and values of every block's cross-attention, beside the sensor tokens),
            "film" (their masked mean, through an MLP, is added to the adaLN condition vector, as
            the proprio state is) or "in_context" (they are keys and values of every block's
            self-attention, before the action tokens, which all see them); the paper's ablation of
            the conditioning method (Fig. abl_conditioning (c)). Only "cross_attention" runs on
            the fast path and the ONNX graph; the others sample eagerly.
        use_generalist_actions: condition on the generalist's discretised actions, concatenated
            with the noisy actions (section 3.2).
        latent_dim: width of the latent condition tokens (the generalist's hidden size, or the
            text embedding's).
        noise_scheduler_type: the diffusers noise scheduler for training and sampling: "DDIM"
            (paper, appendix A), "DDPM", "DPMSolverMultistep", or any diffusers scheduler class
            name of the DDPM family, with or without "Scheduler" (e.g. "UniPCMultistep").
            `diffusion.make_scheduler` builds it from the fields below; checkpoints saved without
            this field load as "DDIM".
        num_train_timesteps: diffusion steps T in training. Paper: 100 (appendix A, section 3.3).
        num_inference_steps: denoising steps at inference. Paper: 5 (appendix A).
        timestep_spacing: how the inference steps are picked among the training steps, one of
            TIMESTEP_SPACINGS. Not in the paper: "linspace", [99, 74, 50, 25, 0] for 5 of 100
            steps (the first starts where the input is pure noise, the last ends at t = 0);
            "trailing" gives [99, 79, 59, 39, 19], "leading" (diffusers' DDIM default) [80, 60,
            40, 20, 0]. Each DDIM update lands on the next listed timestep
            (`schedulers.DDIMScheduler`). A config saved without this field loads with the
            scheduler's own default ("leading" for DDIM), which it was trained and evaluated with.
            Measurements: docs/specialist.md, docs/experiments.md.
        beta_schedule: noise schedule, one of BETA_SCHEDULES. Not stated in the paper:
            "squaredcos_cap_v2" (as Diffusion Policy).
        prediction_type: what the denoiser predicts: "sample" (the paper's choice, appendix A),
            "epsilon" (the paper's equation 2) or "v_prediction".
        clip_sample: clip the predicted clean sample to [-1, 1] (actions are normalised to it)
            in schedulers that take the option (DDIM, DDPM). Not in the paper: True.
        uncond_prob: classifier-free guidance drop rate: per training sample, the chance that
            every condition of `guided_conditions` is dropped together, i.e. the exact
            unconditional branch sampling evaluates (`diffusion.guidance_drop`). Paper: 0.1, the
            "condition drop chance" (appendix B). Independent per-condition drops at that rate
            would train the joint drop on only ~1% of samples.
        uncond_stale_prob: share of those unconditional samples whose generalist actions are
            dropped too: the unconditional branch of a stale tick (the generalist's output is
            older than the shifted window, so the window is empty). Not in the paper: 0.5, so
            both unconditional branches the runtime uses are trained about equally (5% of
            samples each with the defaults). Irrelevant when guided_conditions holds
            "generalist_actions" (then every unconditional sample drops them).
        proprio_drop_prob: extra chance to drop the proprio condition alone in training,
            independent of `uncond_prob`. Not in the paper: 0 (the paper's 0.1 is
            `uncond_prob`); configs saved with 0.1 (the earlier independent scheme) keep it, in
            addition to `uncond_prob`.
        latents_drop_prob: extra chance to drop the generalist latents alone in training, as
            `proprio_drop_prob`. Not in the paper: 0.
        generalist_actions_drop_prob: chance to drop the discretised generalist actions in
            training, independent of the other conditions. Not in the paper: 0.1; it trains the
            conditional branch the runtime falls back to when the generalist's output is older
            than the shifted window.
        guidance_scale: classifier-free guidance scale w_g (1 disables guidance). Paper: 3
            (appendix A).
        guidance_interval: (low, high): the denoising steps guidance applies to, by noise level
            t / (num_train_timesteps - 1) of the step's timestep (1 = pure noise, 0 = clean);
            the other steps take the conditional branch alone (guidance over a limited interval,
            Kynkaanniemi et al. 2024). Default (0.8, 1.0): the first of 5 steps, with every
            spacing. The paper guides every step, (0.0, 1.0): the `paper()` preset's, and what a
            config saved without this field loads as. Measurements: docs/specialist.md.
        guided_conditions: the conditions replaced by their null in the unconditional branch,
            entries of GUIDABLE. Paper: generalist latents and proprio (appendix A).
        aggregation_m: temporal aggregation weights w_i = exp(-m i), w_0 for the oldest
            prediction. Paper: 0.1 (appendix A).
        lr: AdamW learning rate. Paper: 1e-4 (appendix B).
        weight_decay: AdamW weight decay. Paper: 1e-3 (appendix B).
        betas: AdamW betas. Not in the paper: (0.95, 0.999), as Diffusion Policy.
    """

    action_dim: int = 7
    proprio_dim: int = 7
    chunk_size: int = 8
    layers: int = 6
    heads: int = 8
    width: int = 256
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    sensors: list[SensorConfig] = field(default_factory=list)
    use_proprio: bool = True
    use_sensors: bool = True
    use_latents: bool = True
    use_generalist_actions: bool = True
    latent_conditioning: str = "cross_attention"
    latent_dim: int = 384
    noise_scheduler_type: str = "DDIM"
    num_train_timesteps: int = 100
    num_inference_steps: int = 5
    timestep_spacing: str = "linspace"
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "sample"
    clip_sample: bool = True
    uncond_prob: float = 0.1
    uncond_stale_prob: float = 0.5
    proprio_drop_prob: float = 0.0
    latents_drop_prob: float = 0.0
    generalist_actions_drop_prob: float = 0.1
    guidance_scale: float = 3.0
    guidance_interval: tuple[float, float] = (0.8, 1.0)
    guided_conditions: tuple[str, ...] = ("proprio", "latents")
    aggregation_m: float = 0.1
    lr: float = 1e-4
    weight_decay: float = 1e-3
    betas: tuple[float, float] = (0.95, 0.999)

    def __post_init__(self) -> None:
        if isinstance(self.guided_conditions, list):  # as JSON stores it
            self.guided_conditions = tuple(self.guided_conditions)
        self.betas = tuple(self.betas)
        if isinstance(self.guidance_interval, list):  # as JSON stores it
            self.guidance_interval = tuple(self.guidance_interval)
        self.validate()

    def validate(self) -> None:
        owner = "specialist config"
        _positive_int(owner, self, "action_dim", "proprio_dim", "chunk_size", "layers", "heads", "width",
                      "latent_dim", "num_train_timesteps", "num_inference_steps")
        _positive_float(owner, self, "mlp_ratio", "lr")
        if isinstance(self.weight_decay, bool) or not isinstance(self.weight_decay, (int, float)) \
                or not 0 <= self.weight_decay < float("inf"):
            _fail(owner, "weight_decay", "a finite number >= 0", self.weight_decay)
        if len(self.betas) != 2 or not all(isinstance(b, (int, float)) and 0 <= b < 1 for b in self.betas):
            _fail(owner, "betas", "two numbers in [0, 1)", self.betas)
        _bool(owner, self, "use_proprio", "use_sensors", "use_latents", "use_generalist_actions", "clip_sample")
        if self.latent_conditioning not in LATENT_CONDITIONINGS:
            _fail(owner, "latent_conditioning", f"one of {LATENT_CONDITIONINGS}", self.latent_conditioning)
        _probability(owner, self, "dropout", "uncond_prob", "proprio_drop_prob", "latents_drop_prob",
                     "generalist_actions_drop_prob")
        s = self.uncond_stale_prob  # a share of the unconditional samples: 1 (always stale) is allowed
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not 0.0 <= s <= 1.0:
            _fail(owner, "uncond_stale_prob", "a probability in [0, 1]", s)
        if self.width % self.heads or (self.width // self.heads) % 2:
            _fail(owner, "width", f"a multiple of heads {self.heads} with an even head size (RoPE)", self.width)
        if not isinstance(self.noise_scheduler_type, str) or not self.noise_scheduler_type:
            _fail(owner, "noise_scheduler_type", f"a diffusers scheduler name, e.g. one of {sorted(SCHEDULER_ALIASES)}",
                  self.noise_scheduler_type)
        if scheduler_class_name(self.noise_scheduler_type) not in _CHECKED_SCHEDULERS:
            scheduler_class(self.noise_scheduler_type)  # raises, naming the field, if unusable
        if self.num_inference_steps > self.num_train_timesteps:
            _fail(owner, "num_inference_steps", f"<= num_train_timesteps ({self.num_train_timesteps})",
                  self.num_inference_steps)
        if self.timestep_spacing not in TIMESTEP_SPACINGS:
            _fail(owner, "timestep_spacing", f"one of {TIMESTEP_SPACINGS}", self.timestep_spacing)
        if self.beta_schedule not in BETA_SCHEDULES:
            _fail(owner, "beta_schedule", f"one of {BETA_SCHEDULES}", self.beta_schedule)
        if self.prediction_type not in PREDICTION_TYPES:
            _fail(owner, "prediction_type", f"one of {PREDICTION_TYPES}", self.prediction_type)
        g = self.guidance_scale
        if isinstance(g, bool) or not isinstance(g, (int, float)) or not math.isfinite(g) or g < 0:
            _fail(owner, "guidance_scale", "a number >= 0 (1 = no guidance)", g)
        gi = self.guidance_interval
        if not (isinstance(gi, tuple) and valid_guidance_interval(gi)):
            _fail(owner, "guidance_interval", "two numbers (low, high) with 0 <= low <= high <= 1", gi)
        if not isinstance(self.guided_conditions, tuple):
            _fail(owner, "guided_conditions", f"a tuple of entries of {GUIDABLE}", self.guided_conditions)
        for c in self.guided_conditions:
            if c not in GUIDABLE:
                _fail(owner, "guided_conditions", f"entries of {GUIDABLE} (bad entry {c!r})", self.guided_conditions)
        m = self.aggregation_m
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not math.isfinite(m) or m < 0:
            _fail(owner, "aggregation_m", "a number >= 0", m)
        if not isinstance(self.sensors, list) or not all(isinstance(s, SensorConfig) for s in self.sensors):
            _fail(owner, "sensors", "a list of SensorConfig", self.sensors)
        for s in self.sensors:
            s.validate()
        names = [s.name for s in self.sensors]
        if len(set(names)) != len(names):
            _fail(owner, "sensors", "sensors with unique names", names)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["guided_conditions"] = list(self.guided_conditions)
        d["guidance_interval"] = list(self.guidance_interval)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SpecialistConfig":
        """The inverse of `to_dict`: missing fields take their defaults, unknown fields are an
        error naming them. A config from a saved policy is first brought to the current format
        by `policies.pretrained.migrate` (e.g. one saved before `timestep_spacing` existed gets
        the spacing it was sampled with)."""
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"specialist config: unknown fields {sorted(unknown)}; known fields: {sorted(known)}")
        d = dict(d)
        sensor_fields = {f.name for f in fields(SensorConfig)}
        sensors = []
        for s in d.pop("sensors", []):
            bad = set(s) - sensor_fields
            if bad:
                raise ValueError(f"sensor config: unknown fields {sorted(bad)}; known fields: {sorted(sensor_fields)}")
            sensors.append(SensorConfig(**s))
        return cls(**d, sensors=sensors)


def paper(sensor_names: list[str] | None = None, **overrides: Any) -> SpecialistConfig:
    """Exactly Table 5: DiT 6x8x256 (MLP 4, k_s 8), ViT 6x8x256 patch 16 at 224 px, resampler 1
    layer 8 tokens; guidance on every denoising step, as the paper samples."""
    sensors = [SensorConfig(name=n) for n in (sensor_names or ["observation.images.rgb"])]
    return _build(dict(sensors=sensors, guidance_interval=LEGACY_GUIDANCE_INTERVAL), overrides)


def cpu(sensor_names: list[str] | None = None, image_size: int = 64, **overrides: Any) -> SpecialistConfig:
    """Small enough to learn Meta-World tasks in minutes on two CPU cores."""
    sensors = [
        SensorConfig(name=n, image_size=image_size, layers=2, heads=4, width=128, patch_size=8, resampler_tokens=8)
        for n in (sensor_names or ["observation.images.rgb"])
    ]
    return _build(dict(layers=4, heads=4, width=128, sensors=sensors), overrides)


def _build(base: dict[str, Any], overrides: dict[str, Any]) -> SpecialistConfig:
    known = {f.name for f in fields(SpecialistConfig)}
    unknown = set(overrides) - known
    if unknown:
        raise ValueError(f"specialist config: unknown fields {sorted(unknown)}; known: {sorted(known)}")
    return SpecialistConfig(**{**base, **overrides})


PRESETS = {"paper": paper, "cpu": cpu}


def preset(name: str, **kwargs: Any) -> SpecialistConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    return PRESETS[name](**kwargs)
