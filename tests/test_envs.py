"""Fast tests of the Meta-World wrapper, instructions and expert collection."""

from __future__ import annotations

import json

import numpy as np
import pytest

from robodual.envs import make_env, resolve_tasks
from robodual.envs.instructions import INSTRUCTIONS, instruction_for, paraphrases_for

IMG = "observation.images."
SIZE = 64


@pytest.fixture(scope="module")
def env():
    e = make_env("metaworld", "drawer-open", seed=0, cameras=["corner2", "topview"], image_size=SIZE)
    yield e
    e.close()


# ---------------------------------------------------------------------------------- registry
def test_resolve_tasks():
    mt10 = resolve_tasks("metaworld", "mt10")
    assert len(mt10) == 10 and len(set(mt10)) == 10
    assert "drawer-open" in mt10 and all(not t.endswith("-v3") for t in mt10)
    assert len(resolve_tasks("metaworld", "MT50")) == 50
    assert resolve_tasks("metaworld", "drawer-open-v3, reach,drawer-open") == ["drawer-open", "reach"]
    with pytest.raises(ValueError, match="drawer-close"):  # the message lists the valid names
        resolve_tasks("metaworld", "drawer-opne")
    with pytest.raises(ValueError, match="metaworld"):
        resolve_tasks("nosuchsim", "reach")
    with pytest.raises(ValueError, match="metaworld"):
        make_env("nosuchsim", "reach", seed=0, cameras=["corner"], image_size=SIZE)


def test_unknown_camera():
    with pytest.raises(ValueError, match="corner2"):
        make_env("metaworld", "reach", seed=0, cameras=["nope"], image_size=SIZE)


# ---------------------------------------------------------------------------------- observations
def test_obs_shapes_and_spec(env):
    obs = env.reset(seed=0)
    assert set(obs) == {IMG + "corner2", IMG + "topview", "observation.state"}
    for cam in env.camera_names:
        img = obs[IMG + cam]
        assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8 and img.std() > 5
    st = obs["observation.state"]
    assert st.shape == (4,) and st.dtype == np.float32
    spec = env.feature_spec()
    assert spec[IMG + "corner2"] == {"dtype": "video", "shape": [SIZE, SIZE, 3], "names": ["height", "width", "channels"]}
    assert spec["observation.state"]["shape"] == [4] and len(spec["observation.state"]["names"]) == 4
    assert spec["action"]["shape"] == [4] and spec["action"]["dtype"] == "float32"
    assert env.action_dim == 4 and env.proprio_dim == 4
    assert env.fps == 80 and env.max_episode_steps == 500
    assert env.instruction == instruction_for("drawer-open")
    obs, reward, terminated, truncated, info = env.step(np.zeros(4, np.float32))
    assert isinstance(info["success"], bool) and not terminated and not truncated
    assert obs[IMG + "topview"].shape == (SIZE, SIZE, 3)


def test_proprio_is_hand_and_gripper_only(env):
    obs = env.reset(seed=1)
    for _ in range(5):
        obs, *_ = env.step(np.array([0.5, -0.3, 0.2, 1.0]))
    data = env._env.data
    hand = data.body("hand").xpos
    grip = np.clip(np.linalg.norm(data.body("rightclaw").xpos - data.body("leftclaw").xpos) / 0.1, 0, 1)
    np.testing.assert_allclose(obs["observation.state"], np.r_[hand, grip], atol=1e-5)
    # objects differ between seeds, the robot's initial state does not: nothing of the scene leaks
    a = env.reset(seed=2)["observation.state"]
    drawer2 = env.privileged_state()[4:7]
    b = env.reset(seed=3)["observation.state"]
    drawer3 = env.privileged_state()[4:7]
    assert np.abs(drawer2 - drawer3).max() > 1e-3
    np.testing.assert_array_equal(a, b)


def test_action_is_clipped(env):
    env.reset(seed=4)
    big, *_ = env.step(np.array([10.0, -10.0, 10.0, 5.0]))
    env.reset(seed=4)
    unit, *_ = env.step(np.array([1.0, -1.0, 1.0, 1.0]))
    np.testing.assert_array_equal(big["observation.state"], unit["observation.state"])


# ---------------------------------------------------------------------------------- orientation
def _red(img):
    i = img.astype(int)
    r, g, b = i[..., 0], i[..., 1], i[..., 2]
    return (r > 80) & (r > 2 * g) & (r > 2 * b)  # the Sawyer arm is red


def _motion(before, after):
    """(row, col) shift of the red arm: centroid of newly red pixels minus that of vanished ones."""
    m0, m1 = _red(before), _red(after)
    new, gone = np.argwhere(m1 & ~m0), np.argwhere(m0 & ~m1)
    assert len(new) > 5 and len(gone) > 5
    return new.mean(0) - gone.mean(0)


def test_images_are_upright():
    """Move the hand in known world directions and check where the arm moves in each image.

    Catches a missing flip (corner cams are mounted upside down), a mirror instead of a rotation
    (left/right swapped) and a flip applied to a camera that was already upright (topview).
    """
    cams = ["corner", "corner2", "corner3", "topview"]
    e = make_env("metaworld", "drawer-open", seed=0, cameras=cams, image_size=SIZE)
    try:
        def shift(action, steps=10):
            o0 = e.reset(seed=0)
            for _ in range(steps):
                o1, *_ = e.step(np.asarray(action, np.float32))
            return {c: _motion(o0[IMG + c], o1[IMG + c]) for c in cams}

        up = shift([0, 0, 1, -1])  # hand 10 cm up
        for cam in ("corner", "corner2", "corner3"):
            assert up[cam][0] < -1.5, (cam, up[cam])  # moves toward the top of the image
        right = shift([1, 0, 0, -1])  # hand +x: robot's right, seen from behind/above
        assert right["corner2"][1] > 2, right["corner2"]
        assert right["topview"][1] > 2, right["topview"]
        away = shift([0, 1, 0, -1])  # hand +y: away from the robot base -> up in the top view
        assert away["topview"][0] < -1.5, away["topview"]
        assert {c for c in cams if e.camera_upside_down(c)} == {"corner", "corner2", "corner3"}
    finally:
        e.close()


# ---------------------------------------------------------------------------------- seeding
def test_seed_determinism(env):
    first = env.reset(seed=7)
    goal7 = env.goal_position
    for _ in range(20):  # disturb the state, then another scene
        env.step(np.array([1.0, 1.0, -1.0, 1.0]))
    env.reset(seed=8)
    goal8 = env.goal_position
    again = env.reset(seed=7)
    for k in first:
        np.testing.assert_array_equal(first[k], again[k])
    assert np.abs(goal7 - goal8).max() > 1e-3
    fresh = make_env("metaworld", "drawer-open", seed=7, cameras=["corner2", "topview"], image_size=SIZE)
    try:
        other = fresh.reset()  # no seed: the constructor's seed
        for k in first:
            np.testing.assert_array_equal(first[k], other[k])
    finally:
        fresh.close()
    # different seeds show different scenes in the pixels
    assert not np.array_equal(env.reset(seed=8)[IMG + "topview"], first[IMG + "topview"])


def test_reset_observation_is_not_stale(env):
    """Meta-World moves objects in reset without mj_forward; the wrapper must refresh."""
    env.reset(seed=11)
    s = env.privileged_state()
    drawer_x_obs = s[4]
    body_x = env._env.data.body("drawer_link").xpos[0]
    assert abs(drawer_x_obs - body_x) < 1e-6
    assert abs(drawer_x_obs - env.goal_position[0]) < 1e-6  # the drawer opens straight toward -y


# ---------------------------------------------------------------------------------- expert
def test_expert_solves_episode():
    e = make_env("metaworld", "handle-press", seed=3, cameras=["topview"], image_size=32,
                 terminate_after_success=3)
    try:
        obs = e.reset()
        for t in range(200):
            obs, _, terminated, truncated, info = e.step(e.expert_action(obs))
            if terminated or truncated:
                break
        assert terminated and not truncated and info["episode_success"]
        assert info["step"] == info["first_success_step"] + 3
        with pytest.raises(RuntimeError):
            e.step(np.zeros(4))
    finally:
        e.close()


# ---------------------------------------------------------------------------------- instructions
def test_instructions_cover_all_tasks():
    tasks = resolve_tasks("metaworld", "mt50")
    assert set(INSTRUCTIONS) == set(tasks)
    for task in tasks:
        train = instruction_for(task)
        assert train == instruction_for(task + "-v3") and train.strip()
        para = paraphrases_for(task)
        norm = {p.strip().lower() for p in para}
        assert len(para) >= 3 and len(norm) == len(para), task
        assert train.strip().lower() not in norm, task
    trains = [instruction_for(t) for t in tasks]
    assert len(set(trains)) == len(trains)  # the instruction identifies the task


# ---------------------------------------------------------------------------------- collect
@pytest.mark.slow
def test_collect_resume_and_interrupt(tmp_path, monkeypatch):
    from robodual.data import LeRobotDataset, LeRobotDatasetWriter
    from robodual.envs.collect import COLLECTION_META, collect

    out = tmp_path / "ds"
    kw = dict(image_size=16, cameras=["topview"], out=out, use_videos=False, progress=False)
    s = collect("metaworld", ["handle-press-v3"], 2, **kw)
    assert s["per_task"]["handle-press"]["episodes"] == 2
    ds = LeRobotDataset(out)
    assert ds.num_episodes == 2
    frames = ds.episode_frames(0)
    assert frames[IMG + "topview"].shape[1:] == (16, 16, 3)
    assert ds.task_of_frame(0) == instruction_for("handle-press")
    meta = json.loads((out / "meta" / f"{COLLECTION_META}.json").read_text())
    assert meta["per_task"]["handle-press"]["seeds"] == [0, 1] and meta["cameras"] == ["topview"]

    # interrupted right after a commit, before the bookkeeping was updated
    original = LeRobotDatasetWriter.add_episode

    def add_then_interrupt(self, frames, task):
        original(self, frames, task)
        raise KeyboardInterrupt

    monkeypatch.setattr(LeRobotDatasetWriter, "add_episode", add_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        collect("metaworld", ["handle-press"], 4, resume=True, **kw)
    monkeypatch.setattr(LeRobotDatasetWriter, "add_episode", original)
    assert LeRobotDataset(out).num_episodes == 3  # still loadable

    s = collect("metaworld", ["handle-press"], 4, resume=True, **kw)
    meta = json.loads((out / "meta" / f"{COLLECTION_META}.json").read_text())
    entry = meta["per_task"]["handle-press"]
    assert entry["seeds"] == [0, 1, 2, 3] and entry["episode_indices"] == [0, 1, 2, 3]
    assert meta["pending"] is None and LeRobotDataset(out).num_episodes == 4
    assert s["per_task"]["handle-press"]["new_episodes"] == 1

    with pytest.raises(FileExistsError):
        collect("metaworld", ["handle-press"], 1, **kw)


def test_collect_skips_failures(tmp_path):
    from robodual.envs.collect import collect

    # 5 steps are far too few for the expert: every attempt fails and nothing is written
    s = collect("metaworld", ["drawer-open"], 1, image_size=16, cameras=["topview"], out=tmp_path / "f",
                use_videos=False, progress=False, max_episode_steps=5, max_attempts=3)
    r = s["per_task"]["drawer-open"]
    assert r["episodes"] == 0 and r["attempts"] == 3 and r["failed"] == 3 and not r["complete"]
    assert r["next_seed"] == 3 and s["total_episodes"] == 0
