"""The generalist alone as a user-facing policy: one generated chunk of k_g actions executed
open-loop (`replan_every = k_g`, the default) or re-planned every `replan_every` steps.

It owns what a backend does not: the action normalisation statistics, provenance and the policy
directory (through `PreTrainedPolicy`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..data.stats import NormStats
from ..generalist.base import Generalist, backend_module
from ..generalist.configuration import GeneralistConfig
from ..records import GeneralistOutput
from .guard import check_action, check_observation
from .pretrained import PreTrainedPolicy


class GeneralistPolicy(PreTrainedPolicy):
    """generalist: a backend module; stats: feature key -> NormStats (at least `action_key`'s);
    extra: free-form provenance (dataset, image size of the data)."""

    policy_types = ("generalist",)
    kind = "generalist"

    def __init__(self, generalist: Generalist, stats: dict[str, NormStats], action_key: str = "action",
                 extra: dict | None = None, replan_every: int | None = None):
        if action_key not in stats:
            raise ValueError(f"the generalist has no normalisation stats for {action_key!r}")
        self.generalist = generalist
        self.stats = dict(stats)
        self.action_key = action_key
        self.extra = dict(extra or {})
        self._replan_every: int | None = None
        self.replan_every = replan_every  # validated by the setter
        self._queue: list[np.ndarray] = []
        self.last_output: GeneralistOutput | None = None

    @property
    def config(self) -> GeneralistConfig:
        return self.generalist.config

    @property
    def action_stats(self) -> NormStats:
        return self.stats[self.action_key]

    # --- the Policy protocol ------------------------------------------------------------------
    @property
    def replan_every(self) -> int:
        return self._replan_every or self.config.chunk_size

    @replan_every.setter
    def replan_every(self, n: int | None) -> None:
        if n is not None and not 1 <= n <= self.config.chunk_size:
            raise ValueError(f"replan_every must be in [1, {self.config.chunk_size}] (k_g), got {n}")
        self._replan_every = n
        self._queue = []

    @property
    def image_keys(self) -> list[str]:
        return list(self.config.image_keys)

    @property
    def action_dim(self) -> int:
        return self.config.action_dim

    @property
    def proprio_dim(self) -> int | None:
        return None  # the generalist sees images and the instruction only

    @property
    def chunk_size(self) -> int:
        return int(self.config.chunk_size)

    @property
    def state_key(self) -> str | None:
        return None

    @property
    def image_size(self) -> int:
        """Camera image size the policy was trained on (what the simulator should render)."""
        return int(self.extra.get("image_size") or self.config.image_size)

    @property
    def device(self) -> torch.device:
        return self.generalist.device

    def set_sampling(self, options) -> None:
        raise ValueError("sampling options (guidance, timestep spacing, inference) apply to policies with a "
                         "specialist; this is a generalist-only policy")

    # --- control ------------------------------------------------------------------------------
    def reset(self) -> None:
        self._queue = []
        self.last_output = None

    @torch.no_grad()
    def predict_chunk(self, images: dict[str, np.ndarray], instructions: list[str]) -> np.ndarray:
        """images: key -> uint8 (B, H, W, 3) -> un-normalised chunk (B, k_g, A)."""
        out = self.generalist.generate(images, instructions)
        self.last_output = out
        return self.action_stats.unnormalize(out.actions.float()).cpu().numpy()

    def select_action(self, obs: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        if not self._queue:
            check_observation(self, obs)
            images = {k: np.asarray(obs[k])[None] for k in self.image_keys}
            chunk = self.predict_chunk(images, [instruction])[0]
            self._queue = list(chunk[: self.replan_every])
        return check_action(self._queue.pop(0))

    # --- persistence --------------------------------------------------------------------------
    def config_dict(self) -> dict:
        return {"backend": self.config.backend, "generalist": self.config.to_dict(), "action_key": self.action_key,
                "extra": self.extra}

    def _save_weights(self, directory: Path, state_dict: dict[str, torch.Tensor] | None) -> dict:
        return self.generalist.save_weights(directory, state_dict)

    @classmethod
    def _from_checkpoint(cls, d: Path, raw: dict, stats: dict[str, NormStats], device, replan_every=None,
                         trainable: bool = False, model_path: str | None = None) -> "GeneralistPolicy":
        cfg_d = dict(raw["generalist"])
        cfg_d.setdefault("backend", raw.get("backend", "tiny"))
        if model_path is not None:
            cfg_d["model_path"] = str(model_path)
        config = GeneralistConfig.from_dict(cfg_d)
        model_cls = backend_module(config.backend).MODEL_CLASS
        generalist = model_cls.load(config, d, raw, device=device, trainable=trainable)
        return cls(generalist.eval(), stats, raw.get("action_key", "action"), raw.get("extra", {}), replan_every)


def load_generalist(path: str, device: str = "cpu") -> Generalist:
    """A trained generalist backend from its run or policy directory (a runtime worker factory)."""
    return GeneralistPolicy.from_pretrained(path, device=device).generalist
