"""The generalist alone as a user-facing policy: one generated chunk of k_g actions executed
open-loop (`replan_every = k_g`, the default) or re-planned every `replan_every` steps."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..generalist.base import Generalist, backend_module
from ..generalist.configuration import GeneralistConfig
from ..records import GeneralistOutput
from .base import read_policy_config, resolve_policy_dir


@dataclass
class GeneralistPolicyConfig:
    generalist: GeneralistConfig
    action_key: str = "action"
    replan_every: int | None = None  # None: the chunk size k_g (open loop over each chunk)
    extra: dict = field(default_factory=dict)

    @property
    def image_keys(self) -> list[str]:
        return list(self.generalist.image_keys)


class GeneralistPolicy:
    def __init__(self, generalist: Generalist, replan_every: int | None = None):
        if generalist.action_key not in generalist.stats:
            raise ValueError(f"the generalist has no normalisation stats for {generalist.action_key!r}")
        self.generalist = generalist
        self.stats = generalist.stats
        self.config = GeneralistPolicyConfig(
            generalist.config, generalist.action_key, replan_every, extra=generalist.extra
        )
        self.replan_every = replan_every  # validated by the setter
        self._queue: list[np.ndarray] = []
        self.last_output: GeneralistOutput | None = None

    # --- what the evaluation harness reads ----------------------------------------------------
    @property
    def replan_every(self) -> int:
        return self.config.replan_every or self.config.generalist.chunk_size

    @replan_every.setter
    def replan_every(self, n: int | None) -> None:
        if n is not None and not 1 <= n <= self.config.generalist.chunk_size:
            raise ValueError(f"replan_every must be in [1, {self.config.generalist.chunk_size}] (k_g), got {n}")
        self.config.replan_every = n
        self._queue = []

    @property
    def image_keys(self) -> list[str]:
        return self.config.image_keys

    @property
    def action_dim(self) -> int:
        return self.config.generalist.action_dim

    @property
    def proprio_dim(self) -> int | None:
        return None  # the generalist sees images and the instruction only

    @property
    def image_size(self) -> int:
        """Camera image size the policy was trained on (what the simulator should render)."""
        return int(self.config.extra.get("image_size") or self.config.generalist.image_size)

    @property
    def device(self) -> torch.device:
        return self.generalist.device

    # --- control ------------------------------------------------------------------------------
    def reset(self) -> None:
        self._queue = []
        self.last_output = None

    @torch.no_grad()
    def predict_chunk(self, images: dict[str, np.ndarray], instructions: list[str]) -> np.ndarray:
        """images: key -> uint8 (B, H, W, 3) -> un-normalised chunk (B, k_g, A)."""
        out = self.generalist.generate(images, instructions)
        self.last_output = out
        return self.stats[self.config.action_key].unnormalize(out.actions.float()).cpu().numpy()

    def select_action(self, obs: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        if not self._queue:
            images = {k: np.asarray(obs[k])[None] for k in self.image_keys}
            chunk = self.predict_chunk(images, [instruction])[0]
            self._queue = list(chunk[: self.replan_every])
        return self._queue.pop(0)

    # --- persistence --------------------------------------------------------------------------
    def save_pretrained(self, path: str | Path) -> Path:
        return self.generalist.save_pretrained(path)

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str = "cpu", replan_every: int | None = None
                        ) -> "GeneralistPolicy":
        d = resolve_policy_dir(path)
        raw = read_policy_config(d)
        if raw["policy_type"] != "generalist":
            raise ValueError(f"{d} holds a {raw['policy_type']!r} policy, not a generalist")
        model_cls = backend_module(raw.get("backend", "tiny")).MODEL_CLASS
        return cls(model_cls.from_pretrained(d, device=device), replan_every=replan_every)
