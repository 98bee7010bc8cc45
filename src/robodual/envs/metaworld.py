"""Meta-World v3 (Sawyer arm, MuJoCo) as a :class:`~robodual.envs.base.RobotEnv`.

Design notes (measured on metaworld 3.1.1 / mujoco 3.3.0, CPU-only, EGL/llvmpipe):

* **Seeding.**  ``gym.make("Meta-World/MT1", env_name=..., seed=s)`` pre-samples a fixed list
  of 50 object/goal configurations from ``s`` (51 resets, ~0.5 s) and then picks one of them at
  random on each reset, ignoring the seed passed to ``reset``.  That caps the number of distinct
  scenes at 50 and makes "episode seed -> scene" depend on the episode index.  Instead we build
  the task class from ``metaworld.ALL_V3_ENVIRONMENTS`` once, switch it to Meta-World's own
  *seeded* sampling (``seeded_rand_vec``: positions drawn from the env's ``np_random``) and call
  ``env.seed(seed)`` before every seeded reset.  Same seed -> same scene, whatever ran before,
  and re-seeding costs microseconds instead of a new env per episode.
* **Stale reset state.**  Meta-World's ``reset`` moves objects by editing ``model.body_pos``
  without a ``mj_forward``, so the observation (and any render) right after reset shows the
  objects of the *previous* episode.  We run ``mj_forward`` and recompute the observation.
* **Rendering.**  We render the requested cameras ourselves with one ``mujoco.Renderer`` at
  ``image_size`` with multisampling, shadows, reflections and skybox off (~7x faster on CPU than
  MuJoCo's defaults).  The fixed ``corner*`` cameras of Meta-World are mounted upside down
  (their image "up" axis points at the floor); such cameras are detected from the camera frame
  and rotated by 180 degrees (a rotation, not a mirror, so left/right stay physically correct).
* **Proprioception** is the robot's own state only: hand xyz + gripper opening (Meta-World's
  ``obs[0:4]``).  The full 39-d state (objects, goal) is kept privately for the scripted expert.
* **Scene variations** (evaluation only, ``variations=[...]``): see :mod:`robodual.envs.variations`.
  Meta-World supports all of them; without any, none of their code runs.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from robodual.envs.rendering import FastRenderer, ViewRenderers
from robodual.envs.base import STATE_KEY, RobotEnv, image_key
from robodual.envs.instructions import instruction_for
from robodual.envs.variations import SceneSpec, SceneVariations, check_supported, parse_variations, path_keep_out, visible_geoms

__all__ = [
    "ENV_NAME",
    "TASKS",
    "MT10",
    "MT50",
    "CAMERAS",
    "DEFAULT_CAMERAS",
    "VIEW_CAMERA",
    "MetaWorldEnv",
    "make_env",
    "resolve_tasks",
    "canonical_task",
]

ENV_NAME = "metaworld"

#: All cameras defined in Meta-World's Sawyer scene.
CAMERAS = ["corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV"]
DEFAULT_CAMERAS = ["topview"]  # best object localisation per pixel at 64-96 px
VIEW_CAMERA = "corner2"  # evaluation videos: the whole arm and table from the front corner



def _v3_envs() -> dict:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return ALL_V3_ENVIRONMENTS


def _benchmark_names(attr: str) -> list[str]:
    import metaworld.env_dict as env_dict

    return [name.removesuffix("-v3") for name in getattr(env_dict, attr)]


TASKS: list[str] = [name.removesuffix("-v3") for name in _v3_envs()]
MT10: list[str] = _benchmark_names("MT10_V3")
MT50: list[str] = _benchmark_names("MT50_V3")
_SUITES = {"mt10": MT10, "mt50": MT50}


def canonical_task(name: str) -> str:
    """``"drawer-open-v3"`` / ``"drawer-open"`` -> ``"drawer-open"``; unknown -> ``ValueError``."""
    task = name.strip().removesuffix("-v3")
    if task not in TASKS:
        raise ValueError(
            f"unknown Meta-World task {name!r}; valid tasks (with or without '-v3'): "
            f"{', '.join(TASKS)}; or the suites {', '.join(_SUITES)}"
        )
    return task


def resolve_tasks(spec: str | list[str]) -> list[str]:
    """Comma list of task names and/or suites (``mt10``, ``mt50``) -> canonical task names.

    Order is kept, duplicates are dropped.
    """
    items = spec if isinstance(spec, (list, tuple)) else str(spec).split(",")
    out: list[str] = []
    for item in items:
        item = item.strip()
        if not item:
            continue
        names = _SUITES.get(item.lower(), None)
        for task in names if names is not None else [canonical_task(item)]:
            if task not in out:
                out.append(task)
    if not out:
        raise ValueError(f"no tasks in {spec!r}; valid tasks: {', '.join(TASKS)}")
    return out


class MetaWorldEnv(RobotEnv):
    """One Meta-World v3 task with image observations and the task's scripted expert.

    Args:
        task: task name, with or without ``-v3``.
        seed: seed of the first ``reset()`` without an explicit seed.
        cameras: camera names (see :data:`CAMERAS`).
        image_size: square image side in pixels.
        max_episode_steps: truncation horizon (Meta-World's default 500).
        terminate_after_success: ``None`` -> never terminate on success (the episode runs
            to ``max_episode_steps``); ``k`` -> ``terminated=True`` ``k`` steps after the first
            successful step (``0``: at the first success).  Collection uses a few extra steps so
            the demonstrations show the task being held in its solved state.
        variations: evaluation-time scene variations (:data:`robodual.envs.variations.VARIATIONS`;
            a list or a comma string), drawn from each episode's seed; after every reset
            ``variation_params`` holds what was drawn.  None (collection): the scene as always.
    """

    robot_type = "sawyer"
    view_camera = VIEW_CAMERA
    state_names = ["hand_x", "hand_y", "hand_z", "gripper_opening"]
    action_names = ["delta_x", "delta_y", "delta_z", "gripper_effort"]

    def __init__(
        self,
        task: str,
        *,
        seed: int = 0,
        cameras: list[str] | tuple[str, ...] | None = None,
        image_size: int = 96,
        max_episode_steps: int = 500,
        terminate_after_success: int | None = None,
        variations: list[str] | str | None = None,
    ) -> None:
        import mujoco
        from metaworld.policies import ENV_POLICY_MAP

        self.variations = parse_variations(variations)
        check_supported(ENV_NAME, self.variations)
        self.task = canonical_task(task)
        self.instruction = instruction_for(self.task)
        cams = list(DEFAULT_CAMERAS if cameras is None else cameras)
        if not cams:
            raise ValueError("at least one camera is needed")
        bad = [c for c in cams if c not in CAMERAS]
        if bad:
            raise ValueError(f"unknown Meta-World camera(s) {bad}; valid cameras: {CAMERAS}")
        if len(set(cams)) != len(cams):
            raise ValueError(f"duplicate cameras in {cams}")
        if int(image_size) < 8:
            raise ValueError(f"image_size must be >= 8, got {image_size}")
        if int(max_episode_steps) < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        self.camera_names = cams
        self.image_size = int(image_size)
        self.max_episode_steps = int(max_episode_steps)
        self.terminate_after_success = (
            None if terminate_after_success is None else int(terminate_after_success)
        )
        self.action_dim = 4
        self.proprio_dim = 4

        self._mujoco = mujoco
        env = _v3_envs()[self.task + "-v3"]()
        # Same switches as Meta-World's goal-observable classes, plus seeded task sampling.
        env._partially_observable = False  # the expert needs the goal in its (private) state
        env.__dict__.pop("sawyer_observation_space", None)  # cached with the goal hidden
        env._set_task_called = True
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env.max_path_length = self.max_episode_steps
        self._env = env
        self._policy = ENV_POLICY_MAP[self.task + "-v3"]()
        self.fps = int(round(1.0 / env.dt))  # 80 Hz: 5 substeps of 2.5 ms

        self._renderer = FastRenderer(env.model, self.image_size)
        self._views = ViewRenderers(env.model, CAMERAS)
        self._flip: dict[str, bool] = {}
        self.variation_params: dict[str, dict] = {}
        self._scene_vars: SceneVariations | None = None
        if self.variations:
            self._scene_vars = SceneVariations(self.variations, env.model, self._scene_spec(), seed=int(seed),
                                               reset_env=env if "position" in self.variations else None)
            if "distractors" in self.variations:
                self._renderer.scene_hook = self._views.scene_hook = self._scene_vars.decorate

        self._pending_seed: int | None = int(seed)
        self._full_state: np.ndarray | None = None
        self._t = 0
        self._first_success: int | None = None
        self._done = True
        self._closed = False

    # ------------------------------------------------------------------ variations
    def _scene_spec(self) -> SceneSpec:
        """The surfaces, task object geoms and free table area of the Sawyer scene."""
        mj, m = self._mujoco, self._env.model
        root_of = lambda b: int(m.body_rootid[b])  # noqa: E731
        named = {m.body(b).name: b for b in range(m.nbody)}
        surfaces = {"table": "tablelink", "wall": "RetainingWall"}
        not_object = {0} | {named[n] for n in ("tablelink", "RetainingWall", "base", "mocap") if n in named}
        by_root: dict[str, list[int]] = {"table": [], "wall": [], "floor": [], "object": []}
        for g in range(m.ngeom):
            root = root_of(int(m.geom_bodyid[g]))
            if root == 0:
                by_root["floor"].append(g)
            for surface, body in surfaces.items():
                if body in named and root == named[body]:
                    by_root[surface].append(g)
            if root not in not_object:
                by_root["object"].append(g)
        objects = visible_geoms(m, by_root["object"])
        cams = [mj.mj_name2id(m, mj.mjtObj.mjOBJ_CAMERA, c) for c in self.camera_names]
        env = self._env

        def keep_out(data):
            out = [(float(data.geom_xpos[g][0]), float(data.geom_xpos[g][1]), min(float(m.geom_rbound[g]), 0.2))
                   for g in objects]
            hand = data.body("hand").xpos[:2]
            objs = np.asarray(env._get_pos_objects(), dtype=np.float64).reshape(-1, 3)[:, :2]
            goal = np.asarray(env._target_pos, dtype=np.float64)[:2]
            out.append((float(hand[0]), float(hand[1]), 0.08))
            out.append((float(goal[0]), float(goal[1]), 0.06))
            return out + path_keep_out([hand, *objs, goal], 0.06)

        return SceneSpec(background={k: visible_geoms(m, by_root[k]) for k in ("table", "floor", "wall")},
                         object_geoms=objects, cameras=cams, table=(-0.55, 0.55, 0.30, 0.95, 0.0),
                         keep_out=keep_out, geom_names={g: m.geom(g).name for g in objects})

    # ------------------------------------------------------------------ rendering
    def camera_upside_down(self, camera: str) -> bool:
        """Whether ``camera``'s image "up" axis points toward the floor (then it is rotated)."""
        if camera not in self._flip:
            xmat = np.asarray(self._env.data.cam(camera).xmat).reshape(3, 3)
            self._flip[camera] = bool(xmat[2, 1] < -0.1)  # world-z of the camera's y (up) axis
        return self._flip[camera]

    def render(self, camera: str) -> np.ndarray:
        """``uint8 (S, S, 3)`` image of ``camera`` in the current state, upright."""
        img = self._renderer.render(self._env.data, camera)
        return np.ascontiguousarray(img[::-1, ::-1]) if self.camera_upside_down(camera) else img

    def render_view(self, camera: str, size: int) -> np.ndarray:
        """``uint8 (size, size, 3)`` image of ``camera`` for people, upright, from its own renderer."""
        img = self._views.render(self._env.data, camera, size)
        return np.ascontiguousarray(img[::-1, ::-1]) if self.camera_upside_down(camera) else img

    def _observation(self) -> dict[str, np.ndarray]:
        obs = {image_key(cam): self.render(cam) for cam in self.camera_names}
        assert self._full_state is not None
        obs[STATE_KEY] = self._full_state[:4].astype(np.float32)
        return obs

    # ------------------------------------------------------------------ RobotEnv
    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        if self._closed:
            raise RuntimeError("environment is closed")
        if seed is None:
            seed, self._pending_seed = self._pending_seed, None
        env = self._env
        sv = self._scene_vars
        if sv is not None:  # defaults back, then this episode's model changes and position sampler
            sv.begin(int(seed) if seed is not None else sv.next_seed())
        if seed is not None:
            env.seed(int(seed))
        env.reset()
        # Meta-World edits model.body_pos in reset without mj_forward: refresh derived
        # quantities and rebuild the observation (prev-frame half = current frame, as in reset).
        self._mujoco.mj_forward(env.model, env.data)
        env._prev_obs = env._get_curr_obs_combined_no_goal()
        space = env.sawyer_observation_space
        self._full_state = np.clip(env._get_obs(), space.low, space.high).astype(np.float64)
        if sv is not None:
            self.variation_params = sv.finish(env.data)
        self._t = 0
        self._first_success = None
        self._done = False
        return self._observation()

    def step(self, action):
        if self._done:
            raise RuntimeError("call reset() before step() (episode not started or finished)")
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {a.shape}")
        a = np.clip(np.nan_to_num(a, nan=0.0), -1.0, 1.0)
        full, reward, _, _, info = self._env.step(a)
        self._full_state = np.asarray(full, dtype=np.float64)
        self._t += 1
        success = bool(info.get("success", 0.0))
        if success and self._first_success is None:
            self._first_success = self._t
        terminated = (
            self.terminate_after_success is not None
            and self._first_success is not None
            and self._t - self._first_success >= self.terminate_after_success
        )
        truncated = (not terminated) and self._t >= self.max_episode_steps
        self._done = terminated or truncated
        info = dict(info)
        info["success"] = success
        info["episode_success"] = self._first_success is not None
        info["first_success_step"] = self._first_success
        info["step"] = self._t
        return self._observation(), float(reward), bool(terminated), bool(truncated), info

    def hold_action(self, last_action: np.ndarray | None) -> np.ndarray:
        """Actions are hand displacements + gripper effort: hold = no motion, same grip."""
        a = np.zeros(self.action_dim, dtype=np.float32)
        if last_action is not None:
            a[-1] = float(np.asarray(last_action)[-1])
        return a

    def expert_action(self, obs: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """Meta-World's scripted policy for the task, on the privileged full state of the
        current step (``obs`` is accepted for interface compatibility and not used)."""
        if self._full_state is None:
            raise RuntimeError("call reset() first")
        with warnings.catch_warnings():
            # the scripted policies warn whenever their P-controller saturates (most steps)
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
            action = self._policy.get_action(self._full_state)
        return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._views.close()
        self._renderer.close()
        try:
            self._env.close()
        except Exception:  # pragma: no cover
            pass

    def __del__(self):  # pragma: no cover - GC order dependent
        try:
            self.close()
        except Exception:
            pass

    # ------------------------------------------------------------------ extras
    def privileged_state(self) -> np.ndarray:
        """Copy of Meta-World's full 39-d state (hand, objects, previous frame, goal).

        For experts, tests and analysis only: never feed it to a policy.
        """
        if self._full_state is None:
            raise RuntimeError("call reset() first")
        return self._full_state.copy()

    @property
    def goal_position(self) -> np.ndarray:
        """The task's goal position (privileged; for tests and analysis)."""
        return np.asarray(self._env._target_pos, dtype=np.float64).copy()

    @property
    def elapsed_steps(self) -> int:
        return self._t


def make_env(
    task: str,
    *,
    seed: int = 0,
    cameras: list[str] | None = None,
    image_size: int = 96,
    **kwargs: Any,
) -> MetaWorldEnv:
    """Registry entry point: see :class:`MetaWorldEnv` for the keyword arguments."""
    return MetaWorldEnv(task, seed=seed, cameras=cameras, image_size=image_size, **kwargs)
