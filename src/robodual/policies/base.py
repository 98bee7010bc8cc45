"""The policy interface shared by specialist-only, generalist-only and dual policies, and the
checkpoint loader that picks the right one."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
STATS_NAME = "normalization.json"


@runtime_checkable
class Policy(Protocol):
    image_keys: list[str]

    def reset(self) -> None:
        """Forget the episode's history (aggregation buffers)."""

    def select_action(self, obs: dict[str, np.ndarray], instruction: str) -> np.ndarray:
        """One control step: an observation dict (dataset feature keys) -> one action (action_dim,)."""


def resolve_policy_dir(path: str | Path) -> Path:
    """A policy directory, or a training run whose latest checkpoint holds one."""
    path = Path(path)
    if (path / CONFIG_NAME).is_file():
        return path
    last = path / "checkpoints" / "last"
    if last.is_file():
        step_dir = path / "checkpoints" / last.read_text().strip() / "pretrained_model"
        if (step_dir / CONFIG_NAME).is_file():
            return step_dir
    raise FileNotFoundError(
        f"{str(path)!r} is neither a policy directory (with {CONFIG_NAME}) nor a training run with checkpoints"
    )


def read_policy_config(path: str | Path) -> dict:
    d = resolve_policy_dir(path)
    try:
        cfg = json.loads((d / CONFIG_NAME).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"corrupt policy config {d / CONFIG_NAME}: {e}") from None
    if not isinstance(cfg, dict) or "policy_type" not in cfg:
        raise ValueError(f"{d / CONFIG_NAME} is not a robodual policy config (no 'policy_type')")
    return cfg


def from_pretrained(path: str | Path, device: str = "cpu"):
    """Load any robodual policy from a policy directory or a training run."""
    cfg = read_policy_config(path)
    kind = cfg["policy_type"]
    if kind == "specialist":
        from .specialist_policy import SpecialistPolicy

        return SpecialistPolicy.from_pretrained(path, device=device)
    if kind == "generalist":
        from .generalist_policy import GeneralistPolicy

        return GeneralistPolicy.from_pretrained(path, device=device)
    if kind == "dual":
        from .dual_policy import DualPolicy

        return DualPolicy.from_pretrained(path, device=device)
    raise ValueError(f"unknown policy_type {kind!r} in {resolve_policy_dir(path) / CONFIG_NAME}")
