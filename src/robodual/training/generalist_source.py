"""Where dual-system training gets the generalist's outputs for a batch of frames: the cache
(fast) or the generalist itself, run on the fly (slow; the honest baseline for the cache)."""

from __future__ import annotations

import numpy as np
import torch

from ..data import LeRobotDataset
from ..data.generalist_cache import GeneralistCache
from ..generalist.base import Generalist
from ..generalist.fingerprint import generalist_fingerprint
from ..policies.generalist_policy import GeneralistPolicy
from ..policies.pretrained import resolve_policy_dir
from ..records import GeneralistOutput


class GeneralistSource:
    """Generalist outputs for global dataset frames, all as a GeneralistOutput on `device`.

    The generalist is always loaded (its stats and latent width define the specialist's
    conditioning); with a cache it never runs.
    """

    def __init__(self, run: str, ds: LeRobotDataset, device: torch.device, cache: str | None = None):
        self.path = resolve_policy_dir(run)
        self.fingerprint = generalist_fingerprint(self.path)
        self.policy = GeneralistPolicy.from_pretrained(self.path, device=str(device))
        self.generalist: Generalist = self.policy.generalist
        self.generalist.eval().requires_grad_(False)
        self.device = device
        self.tasks = list(ds.tasks)
        gcfg = self.generalist.config
        ds_dim = int(ds.features["action"]["shape"][0])
        if gcfg.action_dim != ds_dim:
            raise ValueError(
                f"generalist {self.path} decodes {gcfg.action_dim}-D actions; dataset {ds.root} has {ds_dim}-D actions"
            )
        missing = [k for k in gcfg.image_keys if k not in ds.features]
        if missing:
            raise ValueError(f"generalist {self.path} needs cameras {missing}, which dataset {ds.root} lacks")
        self.cache = None
        if cache is not None:
            self.cache = GeneralistCache(cache)
            self.cache.check(self.fingerprint, ds)  # refuses another generalist / dataset / incomplete

    @property
    def image_keys(self) -> list[str]:
        return list(self.generalist.config.image_keys)

    @property
    def k_g(self) -> int:
        return int(self.generalist.config.chunk_size)

    @property
    def latent_dim(self) -> int:
        return int(self.generalist.latent_dim)

    @property
    def action_stats(self):
        return self.policy.action_stats

    def outputs(self, frames: np.ndarray, columns: dict[str, np.ndarray] | None = None) -> GeneralistOutput:
        """frames: global indices; columns: the dataset columns (images, task_index), needed on the fly."""
        if self.cache is not None:
            out = self.cache.get(frames, trim=True)
            return GeneralistOutput(
                actions=out.actions.to(self.device), latents=out.latents.to(self.device).float(),
                latents_mask=out.latents_mask.to(self.device),
            )
        if columns is None:
            raise ValueError("GeneralistSource.outputs: computing on the fly needs the dataset columns")
        images = {k: torch.as_tensor(columns[k][frames]) for k in self.image_keys}
        instructions = [self.tasks[int(i)] for i in np.asarray(columns["task_index"])[frames]]
        with torch.no_grad():
            out = self.generalist.generate(images, instructions)
        return GeneralistOutput(actions=out.actions.float(), latents=out.latents.float(), latents_mask=out.latents_mask)
