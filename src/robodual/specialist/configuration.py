"""Configuration of the DiT specialist (paper section 3.2, appendix A, Table 5).

Every hyper-parameter the paper names is a field whose default is the paper's value; `paper()`
is exactly Table 5 and `cpu()` is a small variant that trains within minutes on two CPU cores.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

ENCODERS = ("vit", "hf")
GUIDABLE = ("proprio", "latents", "generalist_actions")


@dataclass
class SensorConfig:
    """One image-like sensor: its own encoder followed by a perceiver resampler.

    name is the dataset feature key (e.g. "observation.images.corner2"). encoder "vit" trains a
    ViT from scratch; "hf" loads a frozen pretrained vision model (e.g. DINO) from a local path.
    """

    name: str
    channels: int = 3
    image_size: int = 224
    encoder: str = "vit"
    pretrained_path: str | None = None
    # ViT (Table 5: sensory encoders)
    layers: int = 6
    heads: int = 8
    width: int = 256
    mlp_ratio: float = 4.0
    patch_size: int = 16
    # Perceiver resampler (Table 5)
    resampler_tokens: int = 8
    resampler_layers: int = 1
    resampler_mlp_ratio: float = 4.0

    def validate(self) -> None:
        if self.encoder not in ENCODERS:
            raise ValueError(f"sensor {self.name!r}: encoder must be one of {ENCODERS}, got {self.encoder!r}")
        if self.encoder == "hf" and not self.pretrained_path:
            raise ValueError(f"sensor {self.name!r}: encoder 'hf' needs pretrained_path (a local model directory)")
        if self.encoder == "vit" and self.image_size % self.patch_size:
            raise ValueError(
                f"sensor {self.name!r}: image_size {self.image_size} must be a multiple of patch_size {self.patch_size}"
            )
        if self.width % self.heads:
            raise ValueError(f"sensor {self.name!r}: width {self.width} must be divisible by heads {self.heads}")


@dataclass
class SpecialistConfig:
    """The DiT specialist. Shapes of the data (action_dim, proprio_dim, sensors) come from the dataset."""

    action_dim: int = 7
    proprio_dim: int = 7
    chunk_size: int = 8  # k_s, "Action Steps" in Table 5
    # Diffusion transformer (Table 5)
    layers: int = 6
    heads: int = 8
    width: int = 256
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    sensors: list[SensorConfig] = field(default_factory=list)
    # Conditioning sources; each can be switched off for ablations.
    use_proprio: bool = True
    use_sensors: bool = True
    use_latents: bool = True
    use_generalist_actions: bool = True
    latent_dim: int = 384  # width of the condition tokens (generalist hidden size, or the text embedding)
    # Diffusion (appendix A): DDIM, 100 train / 5 inference steps, predict the clean sample.
    num_train_timesteps: int = 100
    num_inference_steps: int = 5
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "sample"
    clip_sample: bool = True
    # Classifier-free guidance (appendix A/B): drop 0.1 on generalist latents and proprio, scale 3.
    proprio_drop_prob: float = 0.1
    latents_drop_prob: float = 0.1
    # Not in the paper: dropping the discretized generalist actions trains the branch the runtime
    # falls back to when its generalist output is older than the shifted window.
    generalist_actions_drop_prob: float = 0.1
    guidance_scale: float = 3.0
    guided_conditions: tuple[str, ...] = ("proprio", "latents")
    # Temporal aggregation weights w_i = exp(-m i), w_0 for the oldest prediction (appendix A).
    aggregation_m: float = 0.1

    def validate(self) -> None:
        for name in ("action_dim", "proprio_dim", "chunk_size", "layers", "heads", "width", "latent_dim"):
            if getattr(self, name) <= 0:
                raise ValueError(f"specialist config: {name} must be > 0, got {getattr(self, name)}")
        if self.width % self.heads or (self.width // self.heads) % 2:
            raise ValueError(
                f"specialist config: width {self.width} / heads {self.heads} must give an even head size (RoPE)"
            )
        if self.prediction_type not in ("sample", "epsilon", "v_prediction"):
            raise ValueError(f"specialist config: prediction_type {self.prediction_type!r} is not supported")
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError("specialist config: need 1 <= num_inference_steps <= num_train_timesteps")
        for name in ("proprio_drop_prob", "latents_drop_prob", "generalist_actions_drop_prob"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"specialist config: {name} must be in [0, 1), got {getattr(self, name)}")
        for c in self.guided_conditions:
            if c not in GUIDABLE:
                raise ValueError(f"specialist config: guided_conditions entry {c!r} is not one of {GUIDABLE}")
        for s in self.sensors:
            s.validate()
        if len({s.name for s in self.sensors}) != len(self.sensors):
            raise ValueError("specialist config: sensor names must be unique")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["guided_conditions"] = list(self.guided_conditions)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SpecialistConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"specialist config: unknown fields {sorted(unknown)}")
        d = dict(d)
        sensor_fields = {f.name for f in fields(SensorConfig)}
        sensors = []
        for s in d.pop("sensors", []):
            bad = set(s) - sensor_fields
            if bad:
                raise ValueError(f"sensor config: unknown fields {sorted(bad)}")
            sensors.append(SensorConfig(**s))
        if "guided_conditions" in d:
            d["guided_conditions"] = tuple(d["guided_conditions"])
        cfg = cls(**d, sensors=sensors)
        cfg.validate()
        return cfg


def paper(sensor_names: list[str] | None = None, **overrides: Any) -> SpecialistConfig:
    """Exactly Table 5: DiT 6x8x256 (MLP 4, k_s 8), ViT 6x8x256 patch 16 at 224 px, resampler 1 layer 8 tokens."""
    sensors = [SensorConfig(name=n) for n in (sensor_names or ["observation.images.rgb"])]
    return _build(dict(sensors=sensors), overrides)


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
    cfg = SpecialistConfig(**{**base, **overrides})
    cfg.validate()
    return cfg


PRESETS = {"paper": paper, "cpu": cpu}


def preset(name: str, **kwargs: Any) -> SpecialistConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    return PRESETS[name](**kwargs)
