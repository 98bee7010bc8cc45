"""Simulated robot environments behind one small interface (:class:`RobotEnv`).

Adding a simulator = one new module plus one entry in :data:`ENV_REGISTRY`.  The module must
define

* ``make_env(task, *, seed, cameras, image_size, **kwargs) -> RobotEnv``
* ``resolve_tasks(spec) -> list[str]`` (canonical task names; ``ValueError`` for unknown ones)
* ``DEFAULT_CAMERAS`` (what ``collect`` records when no cameras are given)
* optionally ``instruction_for(task) -> str`` (the training instruction, used by ``collect``)

Modules are imported lazily, so a simulator's dependencies are only needed when it is used.
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import Any

from robodual.envs.base import ACTION_KEY, IMAGE_KEY_PREFIX, STATE_KEY, RobotEnv, image_key

__all__ = [
    "ENV_REGISTRY",
    "RobotEnv",
    "available_envs",
    "make_env",
    "resolve_tasks",
    "env_module",
    "image_key",
    "IMAGE_KEY_PREFIX",
    "STATE_KEY",
    "ACTION_KEY",
]

#: env name -> module implementing it (see the module docstring for the contract).
ENV_REGISTRY: dict[str, str] = {
    "metaworld": "robodual.envs.metaworld",
    "aloha": "robodual.envs.aloha",
}


def available_envs() -> list[str]:
    return sorted(ENV_REGISTRY)


def env_module(env: str) -> ModuleType:
    """The module implementing simulator ``env`` (``ValueError`` naming the valid ones)."""
    key = str(env).strip().lower()
    if key not in ENV_REGISTRY:
        raise ValueError(f"unknown env {env!r}; valid envs: {', '.join(available_envs())}")
    return importlib.import_module(ENV_REGISTRY[key])


def resolve_tasks(env: str, spec: str | list[str]) -> list[str]:
    """Task spec (comma list of names, or a suite such as ``mt10`` / ``mt50`` for Meta-World)
    -> list of canonical task names of ``env``."""
    return list(env_module(env).resolve_tasks(spec))


def make_env(
    env: str,
    task: str,
    *,
    seed: int,
    cameras: list[str],
    image_size: int,
    **kwargs: Any,
) -> RobotEnv:
    """Build task ``task`` of simulator ``env``; extra keyword arguments go to the simulator
    (Meta-World and ALOHA: ``max_episode_steps``, ``terminate_after_success``)."""
    return env_module(env).make_env(
        task, seed=seed, cameras=list(cameras), image_size=int(image_size), **kwargs
    )
