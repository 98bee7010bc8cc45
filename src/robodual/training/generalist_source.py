"""Where dual-system training gets the generalist's outputs for a batch of frames: the cache
(fast) or the generalist itself, run on the fly (slow; the honest baseline for the cache), for
each frame's task string or, with instruction augmentation, a phrasing of it drawn per sample."""

from __future__ import annotations

import warnings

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

    ``instruction_augmentation``: each sample's instruction is drawn uniformly from its task's
    training phrasings (``ds.phrasings()``), and the output is the generalist's for that phrasing:
    the phrasing's record of a cache made with ``--phrasings all`` (a cache made for other
    phrasings is refused), or the generalist run on it. A cache of the task strings only (made with
    ``--phrasings task``, or by an older robodual) gives every sample its task string's record, as
    without augmentation, with a warning.
    """

    def __init__(self, run: str, ds: LeRobotDataset, device: torch.device, cache: str | None = None,
                 instruction_augmentation: bool = False):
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
        table = ds.phrasings() if instruction_augmentation else {t: [t] for t in self.tasks}
        self.phrasings = [table[t] for t in self.tasks]  # per task index: the phrasings drawn from
        self.cache = None
        if cache is not None:
            self.cache = GeneralistCache(cache)
            self.cache.check(self.fingerprint, ds)  # refuses another generalist / dataset / incomplete
            if self.cache.records_per_frame == 1 and self.cache.phrasings in (None, {t: [t] for t in self.tasks}):
                if any(len(p) > 1 for p in self.phrasings):
                    warnings.warn(
                        f"generalist cache {cache} holds the task strings' outputs only; the dual specialist's "
                        "generalist condition will not vary with the phrasing (recompute the cache with "
                        "--phrasings all for instruction augmentation)", stacklevel=2,
                    )
                self.phrasings = [[t] for t in self.tasks]
                self._slots = np.zeros((len(self.tasks), 1), dtype=np.int64)
            else:  # the drawn phrasing's record; refuses a cache made for other phrasings
                slots = self.cache.slot_table(dict(zip(self.tasks, self.phrasings)))
                self._slots = np.zeros((len(self.tasks), max(len(p) for p in self.phrasings)), dtype=np.int64)
                for i, t in enumerate(self.tasks):
                    self._slots[i, : len(slots[t])] = slots[t]
        self._n_phrasings = np.array([len(p) for p in self.phrasings], dtype=np.int64)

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

    @property
    def draws_phrasings(self) -> bool:
        """Whether :meth:`outputs` draws a phrasing per sample (some task has more than one)."""
        return bool((self._n_phrasings > 1).any())

    def outputs(self, frames: np.ndarray, columns: dict[str, np.ndarray] | None = None,
                rng: np.random.Generator | None = None) -> GeneralistOutput:
        """frames: global indices; columns: the dataset columns (images, task_index), needed on the
        fly and to draw phrasings; rng: draws each sample's phrasing (after the caller's draws;
        nothing is drawn when every task has one phrasing, nor without rng: the task strings)."""
        frames = np.asarray(frames, dtype=np.int64)
        draw = rng is not None and self.draws_phrasings
        ti = pick = None
        if columns is not None:  # each sample's task, and its phrasing (the first without drawing)
            ti = np.asarray(columns["task_index"])[frames].astype(np.int64)
            pick = rng.integers(0, self._n_phrasings[ti]) if draw else np.zeros_like(ti)
        elif draw:
            raise ValueError("GeneralistSource.outputs: drawing phrasings needs the dataset columns (task_index)")
        if self.cache is not None:
            slots = None if ti is None else self._slots[ti, pick]
            out = self.cache.get(frames, slots=slots, trim=True)
            return GeneralistOutput(
                actions=out.actions.to(self.device), latents=out.latents.to(self.device).float(),
                latents_mask=out.latents_mask.to(self.device),
            )
        if columns is None:
            raise ValueError("GeneralistSource.outputs: computing on the fly needs the dataset columns")
        images = {k: torch.as_tensor(columns[k][frames]) for k in self.image_keys}
        instructions = [self.phrasings[i][j] for i, j in zip(ti, pick)]
        with torch.no_grad():
            out = self.generalist.generate(images, instructions)
        return GeneralistOutput(actions=out.actions.float(), latents=out.latents.float(), latents_mask=out.latents_mask)
