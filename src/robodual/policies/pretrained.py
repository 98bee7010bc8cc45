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

import copy
import json
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable, ClassVar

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


# --- migrations of saved formats ---------------------------------------------------------------
#: The saved formats and their current version. A file without "format_version" is version 1
#: (everything written before versions were recorded).
FORMAT_VERSIONS = {"policy": 2, "train_config": 2, "stats": 2}


@dataclass(frozen=True)
class Migration:
    """One change of a saved format: files of `kind` older than `version` (the version that
    introduced the change) are brought up to it by `apply(raw, owner)` (owner: the class that
    reads it, e.g. "SpecialistTrainConfig")."""

    kind: str
    version: int
    what: str
    apply: Callable[[dict, str | None], None]


def _specialist_dicts(raw: dict) -> list[dict]:
    spec = raw.get("specialist")
    return [spec] if isinstance(spec, dict) else []


def _spacing_of_old_configs(raw: dict, owner: str | None) -> None:
    from ..specialist.configuration import legacy_timestep_spacing

    for spec in _specialist_dicts(raw):
        if "timestep_spacing" not in spec:
            spec["timestep_spacing"] = legacy_timestep_spacing(spec.get("noise_scheduler_type", "DDIM"))


def _interval_of_old_configs(raw: dict, owner: str | None) -> None:
    from ..specialist.configuration import LEGACY_GUIDANCE_INTERVAL

    for spec in _specialist_dicts(raw):
        spec.setdefault("guidance_interval", list(LEGACY_GUIDANCE_INTERVAL))


def _generalist_backend_fields(raw: dict, owner: str | None) -> None:
    from ..generalist.configuration import CONFIG_CLASSES

    g = raw.get("generalist")
    if raw.get("policy_type") != "generalist" or not isinstance(g, dict):
        return
    target = CONFIG_CLASSES.get(g.get("backend") or raw.get("backend") or "tiny")
    if target is None:
        return  # an unknown backend: from_dict names it
    known = {f.name for f in fields(target)}
    others = {f.name for c in CONFIG_CLASSES.values() for f in fields(c)} - known
    for name in others & set(g):
        del g[name]


def _text_pooling_of_old_runs(raw: dict, owner: str | None) -> None:
    if owner == "SpecialistTrainConfig":
        raw.setdefault("text_pooling", "tokens")


#: Keys that train_config.json files written before the two trainers were split may hold for
#: the other trainer.
_OTHER_TRAINER_KEYS = {"SpecialistTrainConfig": ("backend", "model_path", "lora_rank", "chunk_size"),
                       "GeneralistTrainConfig": ("preset", "generalist", "cache", "latency_max")}


def _other_trainers_keys(raw: dict, owner: str | None) -> None:
    for key in _OTHER_TRAINER_KEYS.get(owner or "", ()):
        raw.pop(key, None)


def _stats_range_floor(raw: dict, owner: str | None) -> None:
    for entry in raw.values():
        if isinstance(entry, dict):
            entry.setdefault("eps", 1e-8)


MIGRATIONS: tuple[Migration, ...] = (
    Migration("policy", 2, "a specialist config saved before timestep_spacing existed was sampled with its "
              "scheduler's own default spacing (DDIM: leading)", _spacing_of_old_configs),
    Migration("policy", 2, "a specialist config saved before guidance_interval existed guided every "
              "denoising step", _interval_of_old_configs),
    Migration("policy", 2, "a generalist config saved before the backends were split holds every backend's "
              "fields; the other backends' are dropped", _generalist_backend_fields),
    Migration("train_config", 2, "a specialist run saved before text_pooling existed trained on the text "
              "encoder's token states", _text_pooling_of_old_runs),
    Migration("train_config", 2, "a run saved before the trainers were split may hold the other trainer's "
              "keys; they are dropped", _other_trainers_keys),
    Migration("stats", 2, "statistics saved before the range floor was recorded used 1e-8", _stats_range_floor),
)


def migrate(kind: str, raw: dict, owner: str | None = None) -> dict:
    """`raw` (a parsed saved file of `kind`) brought to the current format: every migration of
    `kind` newer than its recorded "format_version" applied in order; returns a new dict."""
    if kind not in FORMAT_VERSIONS:
        raise ValueError(f"migrate: unknown format {kind!r}; known: {sorted(FORMAT_VERSIONS)}")
    out = copy.deepcopy(raw)
    version = out.pop("format_version", 1)
    if not isinstance(version, int) or version < 1:
        raise ValueError(f"{kind}: format_version must be an integer >= 1, got {version!r}")
    if version > FORMAT_VERSIONS[kind]:
        raise ValueError(f"{kind}: format_version {version} is newer than this robodual reads "
                         f"({FORMAT_VERSIONS[kind]}); upgrade robodual")
    for m in MIGRATIONS:
        if m.kind == kind and m.version > version:
            m.apply(out, owner)
    return out


def read_policy_config(path: str | Path) -> dict[str, Any]:
    """The config.json of a policy (directory or run), checked to be a robodual policy's and
    migrated to the current format."""
    d = resolve_policy_dir(path)
    try:
        cfg = json.loads((d / CONFIG_NAME).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"corrupt policy config {d / CONFIG_NAME}: {e}") from None
    if not isinstance(cfg, dict) or "policy_type" not in cfg:
        raise ValueError(f"{d / CONFIG_NAME} is not a robodual policy config (no 'policy_type')")
    return migrate("policy", cfg)


def read_stats(d: Path) -> dict[str, NormStats]:
    try:
        raw = migrate("stats", json.loads((Path(d) / STATS_NAME).read_text()))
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
            cfg = {"policy_type": self.policy_type(), "robodual_version": __version__,
                   "format_version": FORMAT_VERSIONS["policy"], **self.config_dict(), **entries}
            (tmp / CONFIG_NAME).write_text(json.dumps(cfg, indent=2))
            stats = {k: v.to_dict() for k, v in self.stats.items()}
            (tmp / STATS_NAME).write_text(json.dumps({"format_version": FORMAT_VERSIONS["stats"], **stats}, indent=2))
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
