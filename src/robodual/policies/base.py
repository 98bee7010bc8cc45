"""The policy interface shared by specialist-only, generalist-only and dual policies, and the
loader that picks the right one for a checkpoint."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch

from .pretrained import read_policy_config, resolve_policy_dir


@runtime_checkable
class Policy(Protocol):
    """What the CLI, the evaluation harness, the runtime and the server rely on.

    kind: "specialist", "generalist" or "dual".
    image_keys: observation keys of the cameras it reads; image_size: the side it was trained on
        (what a simulator should render).
    action_dim / proprio_dim: sizes of the action and of the state it reads (None: no state);
        state_key: the observation key of that state (None: none).
    chunk_size: actions predicted per call (k_s for a specialist, k_g for a generalist alone).
    """

    kind: str
    image_keys: list[str]
    action_dim: int
    chunk_size: int
    proprio_dim: int | None
    state_key: str | None
    image_size: int
    device: torch.device

    def reset(self) -> None:
        """Forget the episode's history (aggregation buffers)."""

    def select_action(self, obs: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        """One control step: an observation dict (dataset feature keys) -> one action (action_dim,)."""

    def set_sampling(self, options) -> None:
        """Sample with these `specialist.sampling.SamplingOptions` from now on (deploy time; the
        saved config is unchanged). A ValueError for policies without a specialist."""


POLICY_CLASSES = {
    "specialist": "robodual.policies.specialist_policy:SpecialistPolicy",
    "generalist": "robodual.policies.generalist_policy:GeneralistPolicy",
    "dual": "robodual.policies.dual_policy:DualPolicy",
}


def from_pretrained(path: str | Path, device: str = "cpu", **kwargs):
    """Load any robodual policy from a policy directory or a training run."""
    import importlib

    kind = read_policy_config(path)["policy_type"]
    if kind not in POLICY_CLASSES:
        raise ValueError(f"unknown policy_type {kind!r} in {resolve_policy_dir(path)}; expected one of {sorted(POLICY_CLASSES)}")
    module, name = POLICY_CLASSES[kind].split(":")
    return getattr(importlib.import_module(module), name).from_pretrained(path, device=device, **kwargs)
