"""The dual system as a user-facing policy: a specialist trained with a generalist, and that
generalist (loaded from the path the specialist's checkpoint names, checked by fingerprint).

`select_action` runs the two in one blocking loop, the paper's scheme: the generalist on every
`generalist_every`-th tick (default k_s), the specialist on every tick with the shifted window
set by the ticks since. For real asynchrony (a generalist worker beside the control loop) build
a runtime from it: `robodual.runtime.make_runtime(policy, mode="process" | "simulated" | "sync")`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from ..generalist.base import Generalist
from ..generalist.fingerprint import generalist_fingerprint
from ..records import GeneralistOutput
from .generalist_policy import GeneralistPolicy
from .guard import check_observation
from .pretrained import resolve_policy_dir
from .specialist_policy import SpecialistPolicy


class DualPolicy:
    """A dual specialist and its generalist. Saved as the specialist's checkpoint
    (`policy_type: "dual"`), which names the generalist's directory and fingerprint."""

    kind = "dual"

    def __init__(self, specialist: SpecialistPolicy, generalist: Generalist, generalist_path: str | Path,
                 generalist_every: int | None = None):
        if not specialist.config.is_dual:
            raise ValueError("DualPolicy needs a specialist trained with a generalist (train specialist --generalist)")
        scfg, gcfg = specialist.config.specialist, generalist.config
        if gcfg.action_dim != scfg.action_dim:
            raise ValueError(f"generalist decodes {gcfg.action_dim}-D actions, the specialist {scfg.action_dim}-D")
        if generalist.latent_dim != scfg.latent_dim:
            raise ValueError(f"generalist latents are {generalist.latent_dim} wide, the specialist expects {scfg.latent_dim}")
        self.specialist, self.generalist = specialist, generalist
        self.generalist_path = str(generalist_path)
        self.generalist_every = int(generalist_every or scfg.chunk_size)
        if self.generalist_every < 1:
            raise ValueError(f"generalist_every must be >= 1 tick, got {self.generalist_every}")
        self.reset()

    @property
    def k_g(self) -> int:
        return int(self.generalist.config.chunk_size)

    @property
    def image_keys(self) -> list[str]:
        keys = list(self.specialist.image_keys)
        return keys + [k for k in self.generalist.config.image_keys if k not in keys]

    @property
    def action_dim(self) -> int:
        return self.specialist.action_dim

    @property
    def proprio_dim(self) -> int | None:
        return self.specialist.proprio_dim

    @property
    def state_key(self) -> str:
        return self.specialist.state_key

    @property
    def chunk_size(self) -> int:
        return self.specialist.chunk_size

    def set_sampling(self, options) -> None:
        """The specialist's sampling options (`SpecialistPolicy.set_sampling`)."""
        self.specialist.set_sampling(options)

    @property
    def sampling(self):
        return self.specialist.sampling

    @property
    def image_size(self) -> int:
        return self.specialist.image_size

    @property
    def device(self) -> torch.device:
        return self.specialist.device

    def reset(self) -> None:
        self.specialist.reset()
        self._tick, self._out = 0, None

    @torch.no_grad()
    def generate(self, obs: dict[str, np.ndarray], instruction: str, tick: int) -> GeneralistOutput:
        images = {k: torch.as_tensor(np.asarray(obs[k]))[None] for k in self.generalist.config.image_keys}
        out = self.generalist.generate(images, [instruction])
        out.tick = tick
        return out

    def select_action(self, obs: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        check_observation(self, obs, state_margin=math.inf)  # before the generalist sees it
        if self._out is None or self._tick - self._out.tick >= self.generalist_every:
            self._out = self.generate(obs, instruction, self._tick)
        action = self.specialist.select_action(obs, instruction, generalist=self._out, age=self._tick - self._out.tick)
        self._tick += 1
        return action

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str = "cpu", generalist: str | Path | None = None,
                        generalist_every: int | None = None, check_fingerprint: bool = True) -> "DualPolicy":
        """path: a dual specialist run or policy directory; generalist: override the generalist
        directory its checkpoint names (e.g. after moving it); the fingerprint must still match."""
        specialist = SpecialistPolicy.from_pretrained(path, device=device)
        cfg = specialist.config
        if not cfg.is_dual:
            raise ValueError(f"{resolve_policy_dir(path)} holds a specialist-only policy, not a dual one")
        gpath = resolve_policy_dir(generalist or cfg.generalist_path)
        if check_fingerprint and cfg.generalist_fingerprint:
            fp = generalist_fingerprint(gpath)
            if fp != cfg.generalist_fingerprint:
                raise ValueError(
                    f"generalist {gpath} is not the one this specialist was trained with (fingerprint {fp}, "
                    f"expected {cfg.generalist_fingerprint}); pass the original generalist"
                )
        gen = GeneralistPolicy.from_pretrained(gpath, device=device).generalist
        return cls(specialist, gen.eval(), gpath, generalist_every=generalist_every)
