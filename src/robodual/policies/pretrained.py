"""The one home of policy persistence (after LeRobot's `PreTrainedPolicy`).

A policy directory holds::

    config.json           {"policy_type": "specialist" | "dual" | "generalist", "robodual_version", ...}
    normalization.json    feature key -> NormStats
    <weights>             model.safetensors, or what the model writes itself (e.g. a LoRA adapter/)

This module owns those names, resolving a training run to its newest policy directory, atomic
saving (a reader sees the old directory or the new one, never half of one) and loading with
errors that say what is wrong. Models are plain `nn.Module`s plus a config; the policy classes
subclass `PreTrainedPolicy` and implement three small hooks.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, ClassVar

import torch

from .. import __version__
from ..atomic import atomic_directory
from ..data.stats import NormStats

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
STATS_NAME = "normalization.json"
#: The training-run layout this module resolves: RUN/checkpoints/last names RUN/checkpoints/<step>/.
POLICY_SUBDIR = "pretrained_model"


def resolve_policy_dir(path: str | Path) -> Path:
    """A policy directory, a training run whose latest checkpoint holds one, or the name of a
    policy shipped with robodual (`policies.shipped`, e.g. "tiny-mt50"; a path that exists wins)."""
    from .shipped import is_name, shipped_names, shipped_policy_dir

    if is_name(path):
        if str(path) in shipped_names():
            return shipped_policy_dir(str(path))
        raise FileNotFoundError(f"{str(path)!r} is neither a policy directory (with {CONFIG_NAME}) nor a training "
                                f"run with checkpoints, nor the name of a shipped policy (shipped: "
                                f"{', '.join(shipped_names()) or 'none'})")
    path = Path(path)
    if (path / CONFIG_NAME).is_file():
        return path
    last = path / "checkpoints" / "last"
    if last.is_file():
        step_dir = path / "checkpoints" / last.read_text().strip() / POLICY_SUBDIR
        if (step_dir / CONFIG_NAME).is_file():
            return step_dir
    raise FileNotFoundError(
        f"{str(path)!r} is neither a policy directory (with {CONFIG_NAME}) nor a training run with checkpoints"
    )


def read_policy_config(path: str | Path) -> dict[str, Any]:
    """The raw config.json of a policy (directory or run), checked to be a robodual policy's."""
    d = resolve_policy_dir(path)
    try:
        cfg = json.loads((d / CONFIG_NAME).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"corrupt policy config {d / CONFIG_NAME}: {e}") from None
    if not isinstance(cfg, dict) or "policy_type" not in cfg:
        raise ValueError(f"{d / CONFIG_NAME} is not a robodual policy config (no 'policy_type')")
    return cfg


def read_stats(d: Path) -> dict[str, NormStats]:
    try:
        raw = json.loads((Path(d) / STATS_NAME).read_text())
        return {k: NormStats.from_dict(v) for k, v in raw.items()}
    except FileNotFoundError:
        raise ValueError(f"checkpoint {d} has no {STATS_NAME}") from None
    except (KeyError, TypeError, AttributeError, ValueError) as e:
        raise ValueError(f"corrupt normalisation stats {Path(d) / STATS_NAME}: {type(e).__name__}: {e}") from None


class PreTrainedPolicy:
    """Mixin of every user-facing policy that owns a checkpoint.

    Subclasses set `policy_types` (the config.json kinds they load) and implement
    `config_dict()` (JSON-able config without the two common keys), `_save_weights(dir, state_dict)`
    (which may return more config entries, e.g. where a backend put its weights)
    and `_from_checkpoint(d, raw, stats, device, **kwargs)`; they hold `self.stats`.
    """

    policy_types: ClassVar[tuple[str, ...]] = ()
    stats: dict[str, NormStats]

    def policy_type(self) -> str:
        return self.policy_types[0]

    def config_dict(self) -> dict[str, Any]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _save_weights(self, directory: Path, state_dict: dict[str, torch.Tensor] | None) -> dict | None:  # pragma: no cover
        """Write the weights into `directory`; may return extra config.json entries."""
        raise NotImplementedError

    @classmethod
    def _from_checkpoint(cls, d: Path, raw: dict, stats: dict[str, NormStats], device, **kwargs):  # pragma: no cover
        raise NotImplementedError

    def save_pretrained(self, path: str | Path, state_dict: dict[str, torch.Tensor] | None = None) -> Path:
        """Write config, weights (`state_dict`, e.g. EMA weights, or the model's own) and stats into
        `path` atomically: a temporary directory beside it renamed into place."""
        path = Path(path)
        with atomic_directory(path) as tmp:
            entries = self._save_weights(tmp, state_dict) or {}
            cfg = {"policy_type": self.policy_type(), "robodual_version": __version__, **self.config_dict(), **entries}
            (tmp / CONFIG_NAME).write_text(json.dumps(cfg, indent=2))
            (tmp / STATS_NAME).write_text(json.dumps({k: v.to_dict() for k, v in self.stats.items()}, indent=2))
        return path

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str | torch.device = "cpu", **kwargs):
        d = resolve_policy_dir(path)
        raw = read_policy_config(d)
        if raw["policy_type"] not in cls.policy_types:
            raise ValueError(f"{d} holds a {raw['policy_type']!r} policy, not a {' or '.join(cls.policy_types)} one")
        stats = read_stats(d)
        try:
            return cls._from_checkpoint(d, raw, stats, device, **kwargs)
        except (KeyError, TypeError) as e:
            raise ValueError(f"incompatible or corrupt checkpoint at {d}: {type(e).__name__}: {e}") from None
