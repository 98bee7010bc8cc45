"""The dual system as a user-facing policy: a specialist trained with a generalist, and that
generalist (loaded from the path the specialist's checkpoint names, checked by fingerprint).

`select_action` runs the two through the runtime's blocking loop (`runtime.SyncChannel`), the
paper's scheme: the generalist on every `generalist_every`-th tick (default k_s), the specialist on
every tick with the shifted window set by the ticks since; a new instruction drops the old one's
outputs and aggregation, as every runtime does. For real asynchrony (a generalist worker beside
the control loop) build a runtime from it: `robodual.runtime.make_runtime(policy, mode="process" |
"simulated" | "sync")`.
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

    #: what a dual policy is of its specialist (its action space, state, chunk, image size,
    #: device, sampling options)
    FROM_SPECIALIST = ("action_dim", "proprio_dim", "state_key", "chunk_size", "image_size", "device", "sampling",
                       "set_sampling")

    def __getattr__(self, name: str):
        if name in DualPolicy.FROM_SPECIALIST:
            return getattr(self.specialist, name)
        raise AttributeError(f"{type(self).__name__} has no attribute {name!r}")

    def reset(self) -> None:
        self.specialist.reset()
        self._runtime = None  # built at the first step: the blocking loop of robodual.runtime

    @property
    def last_output(self) -> GeneralistOutput | None:
        """The generalist output the last `select_action` was conditioned on (its `tick` gives
        its age), or None before the first."""
        latest = None if self._runtime is None else self._runtime.latest
        return None if latest is None else latest.output

    def _sync_runtime(self):
        from ..runtime import SyncChannel
        from ..runtime.dual_runtime import DualRuntime

        # a limit that covers the loop's own ages (0 .. every - 1): it never holds
        limit = max(int(self.specialist.config.latency_max or 0), self.generalist_every - 1)
        return DualRuntime(self.specialist, SyncChannel(self.generalist, self.generalist_every), k_g=self.k_g,
                           image_keys=list(self.generalist.config.image_keys), staleness_limit=limit)

    @torch.no_grad()
    def generate(self, obs: dict[str, np.ndarray], instruction: str, tick: int) -> GeneralistOutput:
        images = {k: torch.as_tensor(np.asarray(obs[k]))[None] for k in self.generalist.config.image_keys}
        out = self.generalist.generate(images, [instruction])
        out.tick = tick
        return out

    def select_action(self, obs: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        check_observation(self, obs, state_margin=math.inf)  # before the generalist sees it
        if self._runtime is None:
            import warnings

            with warnings.catch_warnings():  # the limit past latency_max is this loop's own cycle
                warnings.simplefilter("ignore")
                self._runtime = self._sync_runtime()
        return self._runtime.step(obs, instruction)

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
