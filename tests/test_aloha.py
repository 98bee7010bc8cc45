"""Tests of the ALOHA wrapper, its inverse kinematics and scripted experts, and the pipeline."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("gym_aloha")

from robodual.envs import make_env, resolve_tasks  # noqa: E402
from robodual.envs.aloha import START_ARM_POSE, sample_scene  # noqa: E402
from robodual.envs.aloha_expert import ArmKinematics, gripper_rotation, solve_ik  # noqa: E402

IMG = "observation.images."
SIZE = 32


def _state_env(task, seed=0):
    return make_env("aloha", task, seed=seed, cameras=[], image_size=SIZE)


def _run_expert(env, seed, steps):
    env.reset(seed=seed)
    stages = []
    for _ in range(steps):
        _, reward, terminated, truncated, info = env.step(env.expert_action())
        stages.append(int(reward))
        if terminated or truncated:
            break
    return stages


# ---------------------------------------------------------------------------------- registry
def test_resolve_tasks():
    assert resolve_tasks("aloha", "transfer_cube, insertion") == ["transfer_cube", "insertion"]
    assert resolve_tasks("aloha", "transfer-cube,transfer_cube") == ["transfer_cube"]
    assert resolve_tasks("aloha", "all") == ["transfer_cube", "insertion"]
    with pytest.raises(ValueError, match="transfer_cube"):  # the message lists the valid names
        resolve_tasks("aloha", "stack_cubes")
    with pytest.raises(ValueError, match="aloha"):
        resolve_tasks("nosuchsim", "insertion")
    with pytest.raises(ValueError, match="top"):
        make_env("aloha", "insertion", seed=0, cameras=["topview"], image_size=SIZE)


# ---------------------------------------------------------------------------------- observations
def test_obs_shapes_and_spec():
    env = make_env("aloha", "transfer_cube", seed=0, cameras=["top", "angle"], image_size=SIZE)
    try:
        obs = env.reset(seed=0)
        assert set(obs) == {IMG + "top", IMG + "angle", "observation.state"}
        for cam in ("top", "angle"):
            img = obs[IMG + cam]
            assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8 and img.std() > 5
        st = obs["observation.state"]
        assert st.shape == (14,) and st.dtype == np.float32
        np.testing.assert_allclose(st[:6], START_ARM_POSE[:6], atol=1e-6)
        spec = env.feature_spec()
        assert spec[IMG + "top"] == {"dtype": "video", "shape": [SIZE, SIZE, 3], "names": ["height", "width", "channels"]}
        assert spec["observation.state"]["shape"] == [14] and spec["action"]["shape"] == [14]
        names = spec["action"]["names"]
        assert names[0] == "left_waist" and names[6] == "left_gripper" and names[13] == "right_gripper"
        assert spec["observation.state"]["names"] == names
        assert env.action_dim == env.proprio_dim == 14 and env.fps == 50
        assert env.max_episode_steps == 400
        assert "hand" in env.instruction and env.robot_type == "aloha"
        # a joint-position action: hold the arms, open both grippers
        action = np.r_[START_ARM_POSE[:6], 1.0, START_ARM_POSE[8:14], 1.0].astype(np.float32)
        for _ in range(10):
            obs, reward, terminated, truncated, info = env.step(action)
        assert isinstance(info["success"], bool) and not info["success"] and not (terminated or truncated)
        assert obs["observation.state"][6] > st[6] + 0.3 and obs["observation.state"][13] > st[13] + 0.3
        np.testing.assert_allclose(obs["observation.state"][[0, 7]], 0.0, atol=0.02)
    finally:
        env.close()


def test_seed_determinism():
    env = make_env("aloha", "insertion", seed=5, cameras=["top"], image_size=SIZE)
    try:
        first = env.reset(seed=5)
        poses5 = env.object_poses()
        for _ in range(5):
            env.step(np.r_[START_ARM_POSE[:6] + 0.3, 0.0, START_ARM_POSE[8:14], 1.0])
        env.reset(seed=6)
        poses6 = env.object_poses()
        again = env.reset(seed=5)
        for k in first:
            np.testing.assert_array_equal(first[k], again[k])
        assert np.abs(poses5["peg"][:3] - poses6["peg"][:3]).max() > 1e-3
        np.testing.assert_array_equal(env.data.qpos[16:], sample_scene("insertion", 5))
        # the same scene gym-aloha draws for this seed
        from gym_aloha.utils import sample_insertion_pose

        np.testing.assert_array_equal(np.concatenate(sample_insertion_pose(5)), sample_scene("insertion", 5))
    finally:
        env.close()
    fresh = make_env("aloha", "insertion", seed=5, cameras=["top"], image_size=SIZE)
    try:
        other = fresh.reset()  # no seed: the constructor's
        for k in first:
            np.testing.assert_array_equal(first[k], other[k])
    finally:
        fresh.close()


# ---------------------------------------------------------------------------------- IK
@pytest.fixture(scope="module")
def right_arm():
    env = _state_env("transfer_cube")
    yield ArmKinematics(env.model, "right"), env.data.qpos[8:14].copy()
    env.close()


def test_ik_reaches_a_reachable_pose(right_arm):
    arm, q_start = right_arm
    rot = gripper_rotation([0, 0, -1], [0, -1, 0])  # pointing down, fingers closing along y
    target = np.array([0.1, 0.45, 0.08])
    q = solve_ik(arm, target, rot, q_start, name="above the table")
    pos, R = arm.fk(q)
    assert np.linalg.norm(pos - target) < 1e-3
    assert np.degrees(np.arccos(np.clip((np.trace(R.T @ rot) - 1) / 2, -1, 1))) < 1.0
    assert np.all(q >= arm.lo) and np.all(q <= arm.hi)
    # a pose generated by forward kinematics is recovered too
    q_true = q_start + np.array([0.3, 0.2, -0.3, 0.2, 0.4, -0.3])
    pos_true, R_true = arm.fk(q_true)
    q2 = solve_ik(arm, pos_true, R_true, q_start)
    np.testing.assert_allclose(arm.fk(q2)[0], pos_true, atol=1e-3)


def test_ik_refuses_an_unreachable_pose(right_arm):
    arm, q_start = right_arm
    rot = gripper_rotation([-1, 0, 0], [0, -1, 0])
    with pytest.raises(ValueError, match=r"far corner.*unreachable.*residual"):
        solve_ik(arm, [-1.5, 0.5, 0.3], rot, q_start, name="far corner")


# ---------------------------------------------------------------------------------- experts
def test_transfer_cube_expert_lifts_then_hands_over():
    env = _state_env("transfer_cube")
    try:
        stages = _run_expert(env, seed=3, steps=190)
        assert 2 in stages  # the right gripper holds the cube off the table
        assert env.object_poses()["box"][2] > 0.1
        stages += [int(env.step(env.expert_action())[1]) for _ in range(110)]
        assert 4 in stages  # the left gripper holds it off the table: success
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
def test_expert_wrist_does_not_flip(task):
    """Pointing down passes the wrist singularity (wrist_angle 0); the rolls must not spin by pi."""
    env = _state_env(task)
    try:
        for seed in (0, 2):  # in plain damped least squares these flipped in opposite directions
            env.reset(seed=seed)
            actions = []
            for _ in range(140):  # through the grasp
                actions.append(env.expert_action())
                env.step(actions[-1])
            a = np.array(actions)
            rolls = a[:, [3, 5, 10, 12]]  # forearm_roll, wrist_rotate of each arm
            assert np.abs(rolls).max() < 0.5, (seed, np.abs(rolls).max(0))
            joints = a[:, [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]]
            assert np.abs(np.diff(joints, axis=0)).max() < 0.1
    finally:
        env.close()


def test_insertion_expert_grasps_lifts_and_inserts():
    env = _state_env("insertion")
    try:
        stages = _run_expert(env, seed=3, steps=200)
        poses = env.object_poses()
        assert 2 in stages  # both grasped, both off the table
        assert poses["peg"][2] > 0.1 and poses["socket"][2] > 0.1
        stages += [int(env.step(env.expert_action())[1]) for _ in range(200)]
        assert 4 in stages  # the peg touches the pin
    finally:
        env.close()


def test_reward_matches_gym_aloha():
    """Our contact stages equal gym-aloha's get_reward on the same physics state."""
    pytest.importorskip("dm_control")
    from dm_control import mujoco as dm_mujoco
    from gym_aloha.tasks.sim import InsertionTask

    from robodual.envs.aloha import assets_dir

    env = _state_env("insertion")
    try:
        physics = dm_mujoco.Physics.from_xml_path(str(assets_dir() / "bimanual_viperx_insertion.xml"))
        task = InsertionTask()
        env.reset(seed=1)
        seen = set()
        for t in range(330):
            _, reward, *_ = env.step(env.expert_action())
            if t % 10 == 0 or reward == 4:
                physics.data.qpos[:] = env.data.qpos
                physics.forward()
                assert task.get_reward(physics) == reward, t
                seen.add(int(reward))
        assert {0, 2, 4} <= seen
    finally:
        env.close()


# ---------------------------------------------------------------------------------- pipeline
@pytest.mark.slow
def test_collect_train_eval_end_to_end(tmp_path):
    from robodual.cli.main import main
    from robodual.data import LeRobotDataset

    ds, run, ev = tmp_path / "ds", tmp_path / "run", tmp_path / "eval"
    assert main(["collect", "--env", "aloha", "--tasks", "transfer_cube", "--episodes", "1",
                 "--image-size", str(SIZE), "--cameras", "top", "--out", str(ds)]) == 0
    d = LeRobotDataset(ds)
    assert d.num_episodes == 1 and d.image_keys == ["observation.images.top"]
    assert d.info["fps"] == 50 and d.info["features"]["action"]["shape"] == [14]
    meta = d.read_extra("robodual_collection")
    assert meta["env"] == "aloha" and meta["per_task"]["transfer_cube"]["seeds"] == [0]

    assert main(["train", "specialist", "--dataset", str(ds), "--preset", "cpu", "--steps", "3",
                 "--batch-size", "4", "--out", str(run), "--logger", "none",
                 "--set", '{"layers": 1, "width": 32, "heads": 2}']) == 0
    assert main(["eval", "--policy", str(run), "--env", "aloha", "--tasks", "transfer_cube",
                 "--episodes", "1", "--max-steps", "5", "--out", str(ev)]) == 0
    info = json.loads((ev / "eval_info.json").read_text())
    assert info["env"] == "aloha" and info["overall"]["n_episodes"] == 1
    assert set(info["per_task"]) == {"transfer_cube"}
    assert info["per_episode"][0]["steps"] == 5
    video = ev / info["per_task"]["transfer_cube"]["video_paths"][0]
    assert video.is_file() and video.stat().st_size > 0
