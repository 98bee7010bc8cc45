"""The bimanual ALOHA simulation (two ViperX 300s arms, MuJoCo) as a :class:`RobotEnv`.

The scenes are the ones `gym-aloha` (0.1.5) ships (``bimanual_viperx_transfer_cube.xml``,
``bimanual_viperx_insertion.xml``), loaded with plain ``mujoco``; the task logic (joint-position
action, gripper mapping, initial pose, object sampling, contact rewards) follows gym-aloha's
``gym_aloha.tasks.sim`` exactly, without its dm_control wrapper:

* **Action** (14, ``float32``): per arm (left, then right) the 6 absolute joint-position targets
  and the normalized gripper opening (0 closed, 1 open), mapped to the finger position targets
  as gym-aloha does.  One control step is 10 physics steps of 2 ms (50 Hz).
* **Proprio** (14): the 6 joint positions and the normalized gripper opening of each arm
  (gym-aloha's ``agent_pos``).  Object poses are never part of the observation.
* **Seeding**: object poses are drawn with ``np.random.RandomState(seed)`` as in gym-aloha's
  ``sample_box_pose`` / ``sample_insertion_pose``, so seed ``s`` gives the same scene here
  as ``gym_aloha`` ``reset(seed=s)``; the simulation itself is deterministic.
* **Reward / success**: gym-aloha's contact-based stages (0..4); ``info["success"]`` is
  reward == 4 (transfer_cube: the left gripper holds the cube off the table; insertion: the
  peg touches the pin inside the socket).
* **Rendering**: only the requested cameras, at ``image_size``, with one ``mujoco.Renderer``
  with shadows, reflections, skybox and multisampling off (the stock env renders three
  640x480 images per step).
* **Horizon**: 400 steps for both tasks (gym-aloha registers 300; insertion by the scripted
  expert needs about 370).
* **Scene variations** (evaluation only, ``variations=[...]``): ``distractors``, ``background``
  (the table) and ``lighting`` (:mod:`robodual.envs.variations`); the others are refused.

The scripted expert (``robodual.envs.aloha_expert``) plans gripper poses from the object poses
and turns them into joint targets with damped-least-squares inverse kinematics.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import numpy as np

from robodual.envs.rendering import FastRenderer, ViewRenderers
from robodual.envs.base import STATE_KEY, RobotEnv, image_key
from robodual.envs.variations import SceneSpec, SceneVariations, check_supported, parse_variations, path_keep_out, visible_geoms

__all__ = [
    "ENV_NAME",
    "TASKS",
    "CAMERAS",
    "DEFAULT_CAMERAS",
    "VIEW_CAMERA",
    "INSTRUCTIONS",
    "MAX_EPISODE_STEPS",
    "PARAPHRASES",
    "PHRASINGS",
    "AlohaEnv",
    "assets_dir",
    "canonical_task",
    "instruction_for",
    "make_env",
    "paraphrases_for",
    "resolve_tasks",
    "sample_scene",
    "training_phrasings_for",
]

ENV_NAME = "aloha"
TASKS = ["transfer_cube", "insertion"]
CAMERAS = ["top", "angle", "front_close", "left_pillar", "right_pillar", "left_wrist", "right_wrist"]
DEFAULT_CAMERAS = ["top"]
VIEW_CAMERA = "angle"  # evaluation videos: both arms and the table from above the front
INSTRUCTIONS = {
    "transfer_cube": "pick up the red cube with the right arm and hand it over to the left arm",
    "insertion": "pick up the red peg and the blue socket and insert the peg into the socket",
}
#: Training phrasings (the training instruction first; collection stores them in the dataset and
#: training with instruction augmentation draws one per sample) and held-out paraphrases (never
#: in training data; ``robodual eval --instructions heldout``), disjoint from each other.
PHRASINGS = {
    "transfer_cube": [
        INSTRUCTIONS["transfer_cube"],
        "grab the red cube with the right gripper and pass it to the left gripper",
        "use the right arm to pick up the cube and give it to the left arm",
        "transfer the red cube from the right hand to the left hand",
        "lift the cube with the right arm, then hand it to the left arm",
    ],
    "insertion": [
        INSTRUCTIONS["insertion"],
        "grab the peg and the socket and put the peg into the socket",
        "lift the red peg with one arm and the blue socket with the other, then push the peg in",
        "pick up both the peg and the socket and slide the peg into the socket",
        "insert the red peg into the blue socket in mid-air",
    ],
}
PARAPHRASES = {
    "transfer_cube": [
        "pass the red block from the right arm to the left arm",
        "hand the cube over from right to left",
        "pick up the red box on the right and give it to the other arm",
    ],
    "insertion": [
        "plug the red peg into the blue socket",
        "take the socket in one hand and the peg in the other and fit them together",
        "hold up the socket and stick the peg inside it",
    ],
}
MAX_EPISODE_STEPS = {"transfer_cube": 400, "insertion": 400}
MAX_REWARD = 4
FPS = 50
N_SUBSTEPS = 10  # 0.02 s control step / 0.002 s physics step

_XML = {"transfer_cube": "bimanual_viperx_transfer_cube.xml", "insertion": "bimanual_viperx_insertion.xml"}
_ALIASES = {
    "transfer_cube": "transfer_cube", "transfer-cube": "transfer_cube", "transfercube": "transfer_cube",
    "alohatransfercube-v0": "transfer_cube", "gym_aloha/alohatransfercube-v0": "transfer_cube",
    "insertion": "insertion", "alohainsertion-v0": "insertion", "gym_aloha/alohainsertion-v0": "insertion",
}

# gym_aloha.constants
START_ARM_POSE = np.array(
    [0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239, 0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239]
)
PUPPET_GRIPPER_POSITION_OPEN = 0.05800
PUPPET_GRIPPER_POSITION_CLOSE = 0.01844
ARM_JOINTS = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"]
JOINT_NAMES = [f"{side}_{j}" for side in ("left", "right") for j in ARM_JOINTS + ["gripper"]]


def normalize_gripper_position(x):
    return (x - PUPPET_GRIPPER_POSITION_CLOSE) / (PUPPET_GRIPPER_POSITION_OPEN - PUPPET_GRIPPER_POSITION_CLOSE)


def unnormalize_gripper_position(x):
    return x * (PUPPET_GRIPPER_POSITION_OPEN - PUPPET_GRIPPER_POSITION_CLOSE) + PUPPET_GRIPPER_POSITION_CLOSE


def assets_dir() -> Path:
    """The scene XMLs and meshes shipped by the ``gym-aloha`` package (not imported)."""
    spec = importlib.util.find_spec("gym_aloha")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("the ALOHA simulation needs the gym-aloha package: pip install 'robodual[aloha]'")
    return Path(list(spec.submodule_search_locations)[0]) / "assets"


def canonical_task(name: str) -> str:
    key = str(name).strip().lower()
    if key not in _ALIASES:
        raise ValueError(f"unknown ALOHA task {name!r}; valid tasks: {', '.join(TASKS)} (or hyphenated)")
    return _ALIASES[key]


def resolve_tasks(spec: str | list[str]) -> list[str]:
    """Comma list of task names (``transfer_cube``, ``insertion``; ``all``) -> canonical names."""
    items = spec if isinstance(spec, (list, tuple)) else str(spec).split(",")
    out: list[str] = []
    for item in items:
        item = str(item).strip()
        if not item:
            continue
        for task in TASKS if item.lower() == "all" else [canonical_task(item)]:
            if task not in out:
                out.append(task)
    if not out:
        raise ValueError(f"no tasks in {spec!r}; valid tasks: {', '.join(TASKS)}")
    return out


def instruction_for(task: str) -> str:
    return INSTRUCTIONS[canonical_task(task)]


def training_phrasings_for(task: str) -> list[str]:
    """The task's training phrasings, its training instruction first."""
    return list(PHRASINGS[canonical_task(task)])


def paraphrases_for(task: str) -> list[str]:
    """The task's held-out paraphrases (never used for training)."""
    return list(PARAPHRASES[canonical_task(task)])


def sample_scene(task: str, seed: int) -> np.ndarray:
    """Object poses (pos + quat per object) for ``seed``, drawn exactly as gym-aloha draws them."""
    rng = np.random.RandomState(int(seed))
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    if canonical_task(task) == "transfer_cube":
        pos = rng.uniform([0.0, 0.4, 0.05], [0.2, 0.6, 0.05])
        return np.concatenate([pos, quat])
    peg = rng.uniform([0.1, 0.4, 0.05], [0.2, 0.6, 0.05])
    socket = rng.uniform([-0.2, 0.4, 0.05], [-0.1, 0.6, 0.05])
    return np.concatenate([peg, quat, socket, quat])


class AlohaEnv(RobotEnv):
    """One ALOHA task (``transfer_cube`` or ``insertion``) with fast rendering and an IK expert.

    Args:
        task: ``transfer_cube`` or ``insertion`` (hyphens accepted).
        seed: seed of the first ``reset()`` without an explicit seed.
        cameras: camera names (see :data:`CAMERAS`); ``[]`` renders nothing (state only, for
            measuring the expert).
        image_size: square image side in pixels.
        max_episode_steps: truncation horizon (default 400).
        terminate_after_success: as for Meta-World: ``None`` never terminates on success,
            ``k`` terminates ``k`` steps after the first successful step.
        variations: evaluation-time scene variations (``distractors``, ``background``,
            ``lighting``), drawn from each episode's seed; after every reset
            ``variation_params`` holds what was drawn.  None: the scene as always.
    """

    robot_type = "aloha"
    view_camera = VIEW_CAMERA
    state_names = list(JOINT_NAMES)
    action_names = list(JOINT_NAMES)

    def __init__(
        self,
        task: str,
        *,
        seed: int = 0,
        cameras: list[str] | tuple[str, ...] | None = None,
        image_size: int = 96,
        max_episode_steps: int | None = None,
        terminate_after_success: int | None = None,
        variations: list[str] | str | None = None,
    ) -> None:
        import mujoco

        self.variations = parse_variations(variations)
        check_supported(ENV_NAME, self.variations)
        self.task = canonical_task(task)
        self.instruction = INSTRUCTIONS[self.task]
        cams = list(DEFAULT_CAMERAS if cameras is None else cameras)
        bad = [c for c in cams if c not in CAMERAS]
        if bad:
            raise ValueError(f"unknown ALOHA camera(s) {bad}; valid cameras: {CAMERAS}")
        if len(set(cams)) != len(cams):
            raise ValueError(f"duplicate cameras in {cams}")
        if int(image_size) < 8:
            raise ValueError(f"image_size must be >= 8, got {image_size}")
        horizon = MAX_EPISODE_STEPS[self.task] if max_episode_steps is None else int(max_episode_steps)
        if horizon < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        self.camera_names = cams
        self.image_size = int(image_size)
        self.max_episode_steps = horizon
        self.terminate_after_success = None if terminate_after_success is None else int(terminate_after_success)
        self.action_dim = 14
        self.proprio_dim = 14
        self.fps = FPS

        self._mujoco = mujoco
        self.model = mujoco.MjModel.from_xml_path(str(assets_dir() / _XML[self.task]))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._renderer = FastRenderer(m, self.image_size)
        self._views = ViewRenderers(m, CAMERAS)
        self._geom_names = [m.geom(i).name for i in range(m.ngeom)]
        self._reward_ids = self._contact_ids()
        self.variation_params: dict[str, dict] = {}
        self._scene_vars: SceneVariations | None = None
        if self.variations:
            self._scene_vars = SceneVariations(self.variations, m, self._scene_spec(), seed=int(seed))
            if "distractors" in self.variations:
                self._renderer.scene_hook = self._views.scene_hook = self._scene_vars.decorate

        self._rng = np.random.RandomState(int(seed))
        self._pending_seed: int | None = int(seed)
        self._expert: Any = None
        self.seed: int | None = None
        self._t = 0
        self._first_success: int | None = None
        self._done = True
        self._closed = False

    # ------------------------------------------------------------------ task logic (gym-aloha)
    def _contact_ids(self) -> dict[str, Any]:
        gid = lambda n: self._mujoco.mj_name2id(self.model, self._mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
        ids: dict[str, Any] = {
            "table": gid("table"),
            "left_finger": gid("vx300s_left/10_left_gripper_finger"),
            "right_finger": gid("vx300s_right/10_right_gripper_finger"),
        }
        if self.task == "transfer_cube":
            ids["box"] = gid("red_box")
        else:
            ids["peg"] = gid("red_peg")
            ids["pin"] = gid("pin")
            ids["socket"] = {gid(f"socket-{i}") for i in range(1, 5)}
        return ids

    def contact_pairs(self) -> set[tuple[int, int]]:
        """``(geom1, geom2)`` of the current contacts (ordered as MuJoCo reports them)."""
        c = self.data.contact
        n = self.data.ncon
        return set(zip(c.geom1[:n].tolist(), c.geom2[:n].tolist()))

    def compute_reward(self) -> int:
        """gym-aloha's staged reward (0..4) from the contacts of the current state."""
        pairs = self.contact_pairs()
        ids = self._reward_ids
        if self.task == "transfer_cube":
            box = ids["box"]
            touch_left = (box, ids["left_finger"]) in pairs
            touch_right = (box, ids["right_finger"]) in pairs
            touch_table = (box, ids["table"]) in pairs
            reward = 0
            if touch_right:
                reward = 1
            if touch_right and not touch_table:
                reward = 2
            if touch_left:
                reward = 3
            if touch_left and not touch_table:
                reward = 4
            return reward
        peg, sockets, table = ids["peg"], ids["socket"], ids["table"]
        touch_right = (peg, ids["right_finger"]) in pairs
        touch_left = any((s, ids["left_finger"]) in pairs for s in sockets)
        peg_table = (peg, table) in pairs
        socket_table = any((s, table) in pairs for s in sockets)
        peg_socket = any((peg, s) in pairs for s in sockets)
        pin = (peg, ids["pin"]) in pairs
        reward = 0
        if touch_left and touch_right:
            reward = 1
        if touch_left and touch_right and not peg_table and not socket_table:
            reward = 2
        if peg_socket and not peg_table and not socket_table:
            reward = 3
        if pin:
            reward = 4
        return reward

    def joint_state(self) -> np.ndarray:
        """The 14-d proprio: arm joints + normalized gripper opening, left then right."""
        q = self.data.qpos
        return np.concatenate(
            [q[0:6], [normalize_gripper_position(q[6])], q[8:14], [normalize_gripper_position(q[14])]]
        ).astype(np.float32)

    def _apply_action(self, a: np.ndarray) -> None:
        gl, gr = unnormalize_gripper_position(a[6]), unnormalize_gripper_position(a[13])
        self.data.ctrl[:] = np.concatenate([a[0:6], [gl, -gl], a[7:13], [gr, -gr]])

    # ------------------------------------------------------------------ variations
    def _scene_spec(self) -> SceneSpec:
        """The table, the task objects and the free table area between the two arms."""
        m = self.model
        not_object = {0} | {b for b in range(m.nbody) if m.body(b).name in ("table", "midair", "vx300s_left",
                                                                            "vx300s_right")}
        table = [g for g in range(m.ngeom) if m.body(int(m.body_rootid[m.geom_bodyid[g]])).name == "table"]
        objects = visible_geoms(m, [g for g in range(m.ngeom) if int(m.body_rootid[m.geom_bodyid[g]]) not in not_object])

        def keep_out(data):
            out = [(float(data.geom_xpos[g][0]), float(data.geom_xpos[g][1]), float(m.geom_rbound[g]) + 0.02)
                   for g in objects]
            mid = data.body("midair").xpos[:2]
            out.append((float(mid[0]), float(mid[1]), 0.08))
            for side in ("vx300s_left", "vx300s_right"):  # each arm's reach to the objects and the middle
                base = data.body(side).xpos[:2]
                for g in objects:
                    out += path_keep_out([base, data.geom_xpos[g][:2], mid], 0.05)
            return out

        return SceneSpec(background={"table": visible_geoms(m, table)}, object_geoms=objects, cameras=[],
                         table=(-0.35, 0.35, 0.30, 0.90, 0.0), keep_out=keep_out,
                         geom_names={g: m.geom(g).name for g in objects})

    # ------------------------------------------------------------------ rendering
    def render(self, camera: str) -> np.ndarray:
        """``uint8 (S, S, 3)`` image of ``camera`` in the current state."""
        return self._renderer.render(self.data, camera)

    def render_view(self, camera: str, size: int) -> np.ndarray:
        """``uint8 (size, size, 3)`` image of ``camera`` for people, from its own renderer."""
        return self._views.render(self.data, camera, size)

    def _observation(self) -> dict[str, np.ndarray]:
        obs = {image_key(cam): self.render(cam) for cam in self.camera_names}
        obs[STATE_KEY] = self.joint_state()
        return obs

    # ------------------------------------------------------------------ RobotEnv
    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        if self._closed:
            raise RuntimeError("environment is closed")
        if seed is None:
            seed, self._pending_seed = self._pending_seed, None
        if seed is None:
            seed = int(self._rng.randint(0, 2**31 - 1))
        self.seed = int(seed)
        mj, m, d = self._mujoco, self.model, self.data
        if self._scene_vars is not None:  # defaults back, then this episode's model changes
            self._scene_vars.begin(self.seed)
        mj.mj_resetData(m, d)
        d.qpos[:16] = START_ARM_POSE
        d.ctrl[:] = START_ARM_POSE
        d.qpos[16:] = sample_scene(self.task, self.seed)
        mj.mj_forward(m, d)
        if self._scene_vars is not None:
            self.variation_params = self._scene_vars.finish(d)
        self._t = 0
        self._first_success = None
        self._done = False
        self._expert = None
        return self._observation()

    def step(self, action):
        if self._done:
            raise RuntimeError("call reset() before step() (episode not started or finished)")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {a.shape}")
        a = np.nan_to_num(a, nan=0.0)
        self._apply_action(a)
        mj, m, d = self._mujoco, self.model, self.data
        mj.mj_step(m, d, nstep=N_SUBSTEPS)
        mj.mj_forward(m, d)  # contacts and poses of the new state (as dm_control's step leaves them)
        self._t += 1
        reward = self.compute_reward()
        success = reward >= MAX_REWARD
        if success and self._first_success is None:
            self._first_success = self._t
        terminated = (
            self.terminate_after_success is not None
            and self._first_success is not None
            and self._t - self._first_success >= self.terminate_after_success
        )
        truncated = (not terminated) and self._t >= self.max_episode_steps
        self._done = terminated or truncated
        info = {
            "success": bool(success),
            "is_success": bool(success),
            "reward_stage": int(reward),
            "episode_success": self._first_success is not None,
            "first_success_step": self._first_success,
            "step": self._t,
        }
        return self._observation(), float(reward), bool(terminated), bool(truncated), info

    def expert_action(self, obs: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """The IK expert's joint-position action for the current state (``obs`` unused)."""
        if self._done and self._expert is None:
            raise RuntimeError("call reset() first")
        if self._expert is None:
            from robodual.envs.aloha_expert import make_expert

            self._expert = make_expert(self)
        return self._expert.action(self._t).astype(np.float32)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._views.close()
        self._renderer.close()

    def __del__(self):  # pragma: no cover - GC order dependent
        try:
            self.close()
        except Exception:
            pass

    # ------------------------------------------------------------------ extras
    def object_poses(self) -> dict[str, np.ndarray]:
        """Privileged object poses (pos + quat), for the expert, tests and analysis only."""
        names = ["box"] if self.task == "transfer_cube" else ["peg", "socket"]
        return {n: np.r_[self.data.body(n).xpos, self.data.body(n).xquat].copy() for n in names}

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
) -> AlohaEnv:
    """Registry entry point: see :class:`AlohaEnv` for the keyword arguments."""
    return AlohaEnv(task, seed=seed, cameras=cameras, image_size=image_size, **kwargs)
