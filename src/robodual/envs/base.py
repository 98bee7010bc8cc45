"""The small interface every simulated robot environment implements.

An environment is one task of one simulator.  Observations are dicts in LeRobot naming:

* ``observation.images.<camera>``: ``uint8`` array ``(S, S, 3)`` for each requested camera,
* ``observation.state``: ``float32`` array ``(proprio_dim,)`` with the robot's own state only
  (never object or goal positions: a policy must get those from the pixels).

Actions are ``float32`` arrays ``(action_dim,)``.  ``expert_action`` returns the scripted
expert's action for the environment's *current* state (the expert may use privileged
simulator state that is not part of the observation).
"""

from __future__ import annotations

import abc
from typing import Any

import numpy as np

__all__ = ["RobotEnv", "IMAGE_KEY_PREFIX", "STATE_KEY", "ACTION_KEY", "image_key"]

IMAGE_KEY_PREFIX = "observation.images."
STATE_KEY = "observation.state"
ACTION_KEY = "action"


def image_key(camera: str) -> str:
    """The observation / feature key of ``camera``'s images."""
    return IMAGE_KEY_PREFIX + camera


class RobotEnv(abc.ABC):
    """One task of a simulated robot, with rendering and a scripted expert.

    Subclasses set the attributes below in ``__init__`` and implement the abstract methods.
    ``feature_spec`` is derived from the attributes plus ``state_names`` / ``action_names``.
    """

    task: str  #: canonical task name, e.g. ``"drawer-open"``
    instruction: str  #: the training instruction of the task
    camera_names: list[str]
    image_size: int
    action_dim: int
    proprio_dim: int
    max_episode_steps: int
    fps: int
    robot_type: str | None = None
    view_camera: str  #: the camera evaluation videos show by default (an overall view of the scene)
    state_names: list[str]  #: one name per ``observation.state`` entry
    action_names: list[str]  #: one name per ``action`` entry

    # ------------------------------------------------------------------ interface
    @abc.abstractmethod
    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        """Start an episode; the same ``seed`` gives the same initial scene.

        ``seed=None`` continues the environment's own random sequence.
        """

    @abc.abstractmethod
    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply ``action``; returns ``(obs, reward, terminated, truncated, info)``.

        ``info["success"]`` is a bool: whether the task is solved in the new state.
        """

    @abc.abstractmethod
    def expert_action(self, obs: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """The scripted expert's action for the current state (``float32``, ``(action_dim,)``)."""

    @abc.abstractmethod
    def render_view(self, camera: str, size: int) -> np.ndarray:
        """``uint8 (size, size, 3)`` image of any of the simulator's cameras in the current state,
        for people (evaluation videos), from a renderer of its own: the observation's cameras and
        what they render are untouched."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release simulator and renderer resources (idempotent)."""

    def hold_action(self, last_action: np.ndarray | None) -> np.ndarray:
        """The action that keeps the robot where it is, given the last one sent (None: none yet).

        Default for absolute position targets: repeat the last target. Simulators with relative
        (delta) actions override this."""
        if last_action is None:
            raise ValueError(f"{type(self).__name__}: no action to hold yet")
        return np.asarray(last_action, dtype=np.float32)

    # ------------------------------------------------------------------ derived
    def feature_spec(self) -> dict[str, dict]:
        """LeRobot-style ``features`` dict for datasets recorded from this environment."""
        s = int(self.image_size)
        features: dict[str, dict] = {}
        for cam in self.camera_names:
            features[image_key(cam)] = {
                "dtype": "video",
                "shape": [s, s, 3],
                "names": ["height", "width", "channels"],
            }
        features[STATE_KEY] = {
            "dtype": "float32",
            "shape": [int(self.proprio_dim)],
            "names": list(self.state_names),
        }
        features[ACTION_KEY] = {
            "dtype": "float32",
            "shape": [int(self.action_dim)],
            "names": list(self.action_names),
        }
        return features

    def __enter__(self) -> "RobotEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(task={self.task!r}, cameras={self.camera_names}, "
            f"image_size={self.image_size})"
        )
