"""The specialist as a user-facing policy: normalisation, text conditioning, sampling,
temporal aggregation, and Hugging Face-style save/load."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from .. import __version__
from ..atomic import atomic_directory
from ..data.stats import NormStats
from ..records import GeneralistOutput, SpecialistCondition
from ..specialist.aggregation import TemporalAggregator
from ..specialist.configuration import SpecialistConfig
from ..specialist.diffusion import make_scheduler, sample, training_loss
from ..specialist.modeling import SpecialistModel
from .base import (
    CONFIG_NAME,
    STATS_NAME,
    WEIGHTS_NAME,
    read_policy_config,
    resolve_policy_dir,
)
from .conditioning import shifted_window
from .text_condition import TextEmbedder


@dataclass
class SpecialistPolicyConfig:
    specialist: SpecialistConfig
    state_key: str = "observation.state"
    action_key: str = "action"
    text_encoder_path: str | None = None  # None: the bundled all-MiniLM-L6-v2
    text_max_tokens: int = 32
    temporal_aggregation: bool = True
    # Dual system: the generalist the specialist was trained with (a policy directory, never
    # copied: a real VLA is many GB) and the fingerprint of its files, checked on load.
    generalist_path: str | None = None
    generalist_fingerprint: str | None = None
    latency_max: int | None = None  # the largest offset tau seen in training (None: no generalist)
    extra: dict = field(default_factory=dict)  # free-form provenance (dataset, preset)

    @property
    def is_dual(self) -> bool:
        return self.generalist_path is not None

    @property
    def image_keys(self) -> list[str]:
        return [s.name for s in self.specialist.sensors]

    def to_dict(self) -> dict:
        return {
            "policy_type": "dual" if self.is_dual else "specialist",
            "robodual_version": __version__,
            "specialist": self.specialist.to_dict(),
            "state_key": self.state_key,
            "action_key": self.action_key,
            "text_encoder_path": self.text_encoder_path,
            "text_max_tokens": self.text_max_tokens,
            "temporal_aggregation": self.temporal_aggregation,
            "generalist_path": self.generalist_path,
            "generalist_fingerprint": self.generalist_fingerprint,
            "latency_max": self.latency_max,
            "extra": self.extra,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "SpecialistPolicyConfig":
        d = {k: v for k, v in d.items() if k not in ("policy_type", "robodual_version")}
        d["specialist"] = SpecialistConfig.from_dict(d["specialist"])
        return cls(**d)


def images_to_tensor(images: np.ndarray | torch.Tensor, size: int, device: torch.device) -> torch.Tensor:
    """uint8 (B, H, W, C) or (H, W, C) -> float (B, C, size, size) in [0, 1]."""
    x = torch.as_tensor(images, device=device)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4:
        raise ValueError(f"images must be (B, H, W, C) or (H, W, C), got shape {tuple(x.shape)}")
    x = x.permute(0, 3, 1, 2).float().div_(255.0)
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x


#: normalisation-stats key of the generalist's action space (its bins live in [-1, 1] of these).
GENERALIST_ACTION_STATS = "generalist.action"


class SpecialistPolicy(nn.Module):
    def __init__(self, config: SpecialistPolicyConfig, stats: dict[str, NormStats]):
        super().__init__()
        for key in (config.action_key, config.state_key):
            if key not in stats:
                raise ValueError(f"normalisation stats are missing {key!r}")
        self.config = config
        self.stats = stats
        self.model = SpecialistModel(config.specialist)
        self.scheduler = make_scheduler(config.specialist)
        self._text: TextEmbedder | None = None
        self.aggregator = TemporalAggregator(config.specialist.chunk_size, config.specialist.aggregation_m)
        self._queue: list[np.ndarray] = []

    @property
    def image_keys(self) -> list[str]:
        return self.config.image_keys

    @property
    def action_dim(self) -> int:
        return self.config.specialist.action_dim

    @property
    def proprio_dim(self) -> int | None:
        return self.config.specialist.proprio_dim

    @property
    def image_size(self) -> int:
        """Camera image size the policy was trained on (what the simulator should render)."""
        return int(self.config.extra.get("image_size") or self.config.specialist.sensors[0].image_size)

    @property
    def device(self) -> torch.device:
        return self.model.register.device

    # --- conditioning -------------------------------------------------------------------------
    def generalist_actions_to_specialist(self, actions: torch.Tensor) -> torch.Tensor:
        """Generalist bin centres (normalised by the generalist's stats) -> the specialist's action
        normalisation, so the two may be trained on data with different ranges."""
        g = self.stats.get(GENERALIST_ACTION_STATS)
        if g is None:
            return actions
        return self.stats[self.config.action_key].normalize(g.unnormalize(actions.float()))

    @property
    def text(self) -> TextEmbedder:
        if self._text is None:
            self._text = TextEmbedder(self.config.text_encoder_path, self.config.text_max_tokens)
        return self._text

    def text_latents(self, instructions: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        lat, mask = self.text.encode(instructions)
        return lat.to(self.device), mask.to(self.device)

    def build_condition(
        self,
        state: torch.Tensor,
        images: dict[str, torch.Tensor],
        instructions: list[str] | None = None,
        generalist: GeneralistOutput | None = None,
        age: int = 0,
    ) -> SpecialistCondition:
        """state: raw (B, P); images: key -> uint8 (B, H, W, C). Generalist latents replace the text."""
        cfg = self.config.specialist
        if state.shape[-1] != cfg.proprio_dim:
            raise ValueError(f"{self.config.state_key} has dim {state.shape[-1]}, the policy expects {cfg.proprio_dim}")
        imgs = {}
        for s in cfg.sensors if cfg.use_sensors else []:
            if s.name not in images:
                raise KeyError(f"observation is missing {s.name!r}; the policy needs {self.image_keys}")
            imgs[s.name] = images_to_tensor(images[s.name], s.image_size, self.device)
        cond = SpecialistCondition(
            proprio=self.stats[self.config.state_key].normalize(state.to(self.device).float()), images=imgs
        )
        if generalist is not None:
            cond.latents, cond.latents_mask = generalist.latents.to(self.device), generalist.latents_mask.to(self.device)
            acts = self.generalist_actions_to_specialist(generalist.actions.to(self.device))
            acts, mask = shifted_window(acts, age, cfg.chunk_size)
            cond.generalist_actions, cond.generalist_actions_mask = acts, mask
        elif cfg.use_latents and instructions is not None:
            cond.latents, cond.latents_mask = self.text_latents(instructions)
        return cond

    # --- training -----------------------------------------------------------------------------
    def compute_loss(
        self, batch: dict, generator: torch.Generator | None = None, model: nn.Module | None = None
    ) -> torch.Tensor:
        """batch: state (B, P) raw, actions (B, k_s, A) raw, action_mask (B, k_s), images key -> (B, C, S, S)
        float, latents/latents_mask (B, L, D)/(B, L) (already encoded), optionally
        generalist_actions/_mask (B, k_s, A)/(B, k_s): the shifted window, in the generalist's
        normalisation (remapped here, as in `build_condition`)."""
        gen = batch.get("generalist_actions")
        if gen is not None:
            gen = self.generalist_actions_to_specialist(gen) * batch["generalist_actions_mask"][..., None]
        cond = SpecialistCondition(
            proprio=self.stats[self.config.state_key].normalize(batch["state"]),
            images=batch["images"],
            latents=batch.get("latents"),
            latents_mask=batch.get("latents_mask"),
            generalist_actions=gen,
            generalist_actions_mask=batch.get("generalist_actions_mask"),
        )
        actions = self.stats[self.config.action_key].normalize(batch["actions"])
        return training_loss(
            model or self.model, self.config.specialist, self.scheduler, actions, cond, batch.get("action_mask"), generator
        )

    # --- inference ----------------------------------------------------------------------------
    def reset(self) -> None:
        self.aggregator.reset()
        self._queue = []

    @torch.no_grad()
    def predict_chunk(self, cond: SpecialistCondition, generator: torch.Generator | None = None) -> torch.Tensor:
        """Un-normalised action chunk (B, k_s, A)."""
        x = sample(self.model, self.scheduler, cond, generator=generator)
        return self.stats[self.config.action_key].unnormalize(x.float())

    @torch.no_grad()
    def select_action(
        self, obs: dict[str, np.ndarray], instruction: str,
        generalist: GeneralistOutput | None = None, age: int = 0,
    ) -> np.ndarray:
        if not self.config.temporal_aggregation and self._queue:
            return self._queue.pop(0)
        state = torch.as_tensor(np.asarray(obs[self.config.state_key], dtype=np.float32))[None]
        images = {k: np.asarray(obs[k])[None] for k in self.image_keys}
        cond = self.build_condition(state, images, [instruction], generalist, age)
        chunk = self.predict_chunk(cond)[0].cpu().numpy()
        if self.config.temporal_aggregation:
            self.aggregator.add(chunk)
            return self.aggregator.pop()
        self._queue = list(chunk[1:])
        return chunk[0]

    # --- persistence --------------------------------------------------------------------------
    def save_pretrained(self, path: str | Path, state_dict: dict[str, torch.Tensor] | None = None) -> Path:
        """Write config, weights and stats atomically (a temp dir renamed into place)."""
        path = Path(path)
        with atomic_directory(path) as tmp:
            (tmp / CONFIG_NAME).write_text(json.dumps(self.config.to_dict(), indent=2))
            sd = state_dict if state_dict is not None else self.model.state_dict()
            save_file({k: v.detach().contiguous().cpu() for k, v in sd.items()}, str(tmp / WEIGHTS_NAME))
            (tmp / STATS_NAME).write_text(json.dumps({k: v.to_dict() for k, v in self.stats.items()}, indent=2))
        return path

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str = "cpu") -> "SpecialistPolicy":
        d = resolve_policy_dir(path)
        raw = read_policy_config(d)
        if raw["policy_type"] not in ("specialist", "dual"):
            raise ValueError(f"{d} holds a {raw['policy_type']!r} policy, not a specialist")
        try:
            config = SpecialistPolicyConfig.from_dict(raw)
            stats = {k: NormStats.from_dict(v) for k, v in json.loads((d / STATS_NAME).read_text()).items()}
        except (KeyError, TypeError, json.JSONDecodeError, FileNotFoundError) as e:
            raise ValueError(f"incompatible or corrupt checkpoint at {d}: {type(e).__name__}: {e}") from None
        policy = cls(config, stats)
        try:
            sd = load_file(str(d / WEIGHTS_NAME))
        except Exception as e:  # safetensors raises several types for truncated files
            raise ValueError(f"corrupt weights file {d / WEIGHTS_NAME}: {e}") from None
        try:
            missing, unexpected = policy.model.load_state_dict(sd, strict=False)
        except RuntimeError as e:  # shape mismatches
            raise ValueError(f"checkpoint {d} does not match its config: {str(e).splitlines()[-1].strip()}") from None
        if missing or unexpected:
            raise ValueError(
                f"checkpoint {d} does not match its config: missing {missing[:5]}, unexpected {unexpected[:5]}"
            )
        return policy.to(device).eval()
