"""Scene variations for evaluation (`robodual.envs.variations`, `robodual eval --variations`):
each is visible in the policy's image, drawn from the episode seed alone, leaves the task's
success condition (and, for the visual ones, the physics) untouched, and an environment without
variations renders and simulates exactly what it did before."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest

from robodual.envs import make_env
from robodual.envs.collect import rollout_expert
from robodual.envs.variations import VARIATIONS, parse_variations, supported

CAM = "topview"
KEY = "observation.images." + CAM
SIZE = 32
SEED = 100_000
VISUAL = [v for v in VARIATIONS if v != "position"]


def _mw(variations=None, seed=0, **kw):
    if variations is not None:
        kw["variations"] = variations
    return make_env("metaworld", "drawer-open", seed=seed, cameras=[CAM], image_size=SIZE, **kw)


@pytest.fixture(scope="module")
def clean():
    e = _mw()
    yield e
    e.close()


# ---------------------------------------------------------------------------------- names
def test_names_are_parsed_and_an_unknown_one_lists_the_valid_ones():
    assert parse_variations(None) == [] == parse_variations("") == parse_variations([])
    assert parse_variations(" Lighting, camera,lighting ") == ["lighting", "camera"]
    assert parse_variations(["object_appearance", "position"]) == ["object-appearance", "position"]
    with pytest.raises(ValueError) as err:
        parse_variations("lighting,fog")
    assert "'fog'" in str(err.value) and all(v in str(err.value) for v in VARIATIONS)
    with pytest.raises(ValueError, match="valid variations"):
        _mw(["fog"])
    assert supported("metaworld") == set(VARIATIONS)
    assert {"distractors", "background", "lighting"} <= supported("aloha") < set(VARIATIONS)


# ---------------------------------------------------------------------------------- Meta-World
@pytest.mark.parametrize("name", list(VARIATIONS))
def test_each_variation_shows_in_the_image_and_repeats_with_its_seed(clean, name):
    base = clean.reset(seed=SEED)[KEY]
    e, fresh = _mw([name]), _mw([name], seed=7)
    try:
        a = e.reset(seed=SEED)[KEY]
        params = json.loads(json.dumps(e.variation_params))  # JSON-able
        assert list(params) == [name] and params[name]
        assert a.shape == base.shape and not np.array_equal(a, base), name
        e.reset(seed=SEED + 1)  # another episode in between: nothing of it leaks into the next
        assert not np.array_equal(e._observation()[KEY], a)
        b = e.reset(seed=SEED)[KEY]
        np.testing.assert_array_equal(a, b)
        assert e.variation_params == params
        np.testing.assert_array_equal(fresh.reset(seed=SEED)[KEY], a)  # the seed alone decides
        assert fresh.variation_params == params
    finally:
        e.close()
        fresh.close()


def test_distractors_are_in_the_videos_too_and_never_in_the_physics(clean):
    clean.reset(seed=SEED)
    view = clean.render_view("corner2", 64)
    e = _mw(["distractors"])
    try:
        e.reset(seed=SEED)
        assert e.variation_params["distractors"]["n"] == 3
        assert not np.array_equal(e.render_view("corner2", 64), view)
        assert e._env.model.ngeom == clean._env.model.ngeom  # added to the renderer's scene only
        for o in e.variation_params["distractors"]["objects"]:  # on the free table area
            x, y, _ = o["pos"]
            assert -0.55 <= x <= 0.55 and 0.30 <= y <= 0.95
    finally:
        e.close()


def test_restore_gives_back_the_default_model(clean):
    e = _mw(VISUAL)
    try:
        e.reset(seed=SEED)
        m, m0 = e._env.model, clean._env.model
        assert not np.array_equal(m.geom_rgba, m0.geom_rgba)
        e._scene_vars.restore()
        for field in ("geom_rgba", "geom_matid", "light_pos", "light_dir", "light_diffuse", "cam_pos", "cam_quat"):
            np.testing.assert_array_equal(getattr(m, field), getattr(m0, field), err_msg=field)
        np.testing.assert_array_equal(m.vis.headlight.diffuse, m0.vis.headlight.diffuse)
    finally:
        e.close()


def test_no_variation_renders_and_simulates_what_it_did_before(clean):
    """variations=None and [] are the env built without the argument: no code of theirs runs."""
    for arg in (None, [], ""):
        e = make_env("metaworld", "drawer-open", seed=0, cameras=[CAM], image_size=SIZE, variations=arg)
        try:
            assert e._scene_vars is None and e._renderer.scene_hook is None
            assert "_get_state_rand_vec" not in vars(e._env)  # Meta-World's own sampler
            for seed in (SEED, 3):
                a, b = clean.reset(seed=seed), e.reset(seed=seed)
                for _ in range(3):
                    act = clean.expert_action()
                    a, *_ = clean.step(act)
                    b, *_ = e.step(act)
                for k in a:
                    np.testing.assert_array_equal(a[k], b[k])
                np.testing.assert_array_equal(clean.privileged_state(), e.privileged_state())
                np.testing.assert_array_equal(clean.render_view("corner2", 48), e.render_view("corner2", 48))
                assert e.variation_params == {}
        finally:
            e.close()


def test_the_expert_still_solves_the_task_under_the_visual_variations(clean):
    """The visual variations change pixels only: the same seed gives the expert the very same
    episode (its actions are bit-identical to the clean scene's), and it succeeds."""
    e = _mw(VISUAL, terminate_after_success=0, max_episode_steps=200)
    clean_short = _mw(terminate_after_success=0, max_episode_steps=200)
    try:
        ok, frames = rollout_expert(e, SEED)
        ok0, frames0 = rollout_expert(clean_short, SEED)
        assert ok and ok0
        np.testing.assert_array_equal(frames["action"], frames0["action"])
        assert not np.array_equal(frames[KEY][0], frames0[KEY][0])
        assert list(e.variation_params) == VISUAL
    finally:
        e.close()
        clean_short.close()


def test_position_leaves_the_collection_range_and_the_expert_still_succeeds():
    e = _mw(["position"], terminate_after_success=0, max_episode_steps=200)
    try:
        for seed in range(SEED, SEED + 20):  # a seed whose drawer is beyond the collection x range
            e.reset(seed=seed)
            x, y, _ = e._env.model.body("drawer").pos
            if abs(x) > 0.1 + 1e-6:
                break
        else:
            pytest.fail("no seed put the drawer outside the collection range")
        p = e.variation_params["position"]
        assert p["outside_collection_range"] and p["widen_cm_each_side_xy"] == 5.0
        assert p["collection_low_cm"][:2] == [-10.0, 90.0] and p["range_low_cm"][:2] == [-15.0, 85.0]
        assert p["range_high_cm"][:2] == [15.0, 95.0]
        assert -0.15 <= x <= 0.15 and 0.85 <= y <= 0.95
        np.testing.assert_allclose(p["drawn_cm"][:2], [x * 100, y * 100], atol=0.01)
        ok, _ = rollout_expert(e, seed)
        assert ok, seed
        np.testing.assert_allclose(e._env.model.body("drawer").pos[:2], [x, y])  # the same layout again
    finally:
        e.close()


# ---------------------------------------------------------------------------------- ALOHA
def test_aloha_varies_distractors_background_and_lighting_and_refuses_the_rest():
    pytest.importorskip("gym_aloha")
    kw = dict(seed=0, cameras=["top"], image_size=SIZE)
    clean = make_env("aloha", "transfer_cube", **kw)
    try:
        base = clean.reset(seed=SEED)["observation.images.top"]
        for name in ("distractors", "background", "lighting"):
            e = make_env("aloha", "transfer_cube", variations=[name], **kw)
            try:
                a = e.reset(seed=SEED)["observation.images.top"]
                params = e.variation_params
                assert not np.array_equal(a, base), name
                np.testing.assert_array_equal(e.joint_state(), clean.joint_state())
                e.reset(seed=SEED + 1)
                np.testing.assert_array_equal(e.reset(seed=SEED)["observation.images.top"], a)
                assert e.variation_params == params and json.dumps(params)
            finally:
                e.close()
        plain = make_env("aloha", "transfer_cube", variations=None, **kw)
        try:
            np.testing.assert_array_equal(plain.reset(seed=SEED)["observation.images.top"], base)
        finally:
            plain.close()
    finally:
        clean.close()
    for name in ("position", "object-appearance", "camera"):
        with pytest.raises(ValueError, match=f"'{name}' is not supported by the aloha env.*aloha supports: "
                                             "distractors, background, lighting"):
            make_env("aloha", "transfer_cube", variations=["lighting", name], **kw)


# ---------------------------------------------------------------------------------- evaluation
class _Still:
    """A policy that never moves: enough to see what evaluation records."""

    image_keys, action_dim, proprio_dim, image_size = [KEY], 4, None, SIZE

    def reset(self):
        pass

    def select_action(self, obs, instruction):
        assert obs[KEY].shape == (SIZE, SIZE, 3)
        return np.zeros(4, np.float32)


def test_eval_info_records_the_variations_and_each_episodes_draw(tmp_path):
    from robodual.evaluation.rollout import evaluate

    kw = dict(env_name="metaworld", tasks=["drawer-open"], episodes=2, max_steps=2, videos=0, progress=False)
    info = evaluate(_Still(), out=tmp_path / "v", variations="lighting, distractors", **kw)
    saved = json.loads((tmp_path / "v" / "eval_info.json").read_text())
    assert saved["variations"] == ["lighting", "distractors"] == info["variations"]
    assert set(saved["variation_ranges"]) == {"lighting", "distractors"}
    eps = saved["per_episode"]
    assert [e["seed"] for e in eps] == [SEED, SEED + 1]
    assert all(list(e["variation_params"]) == ["lighting", "distractors"] for e in eps)
    assert eps[0]["variation_params"] != eps[1]["variation_params"]
    env = _mw(["lighting", "distractors"])
    try:  # what the episode's seed draws in any env
        env.reset(seed=SEED + 1)
        assert json.loads(json.dumps(env.variation_params)) == eps[1]["variation_params"]
    finally:
        env.close()
    both = evaluate(_Still(), out=tmp_path / "b", variations="lighting,distractors", num_envs=2, **kw)
    assert [e["variation_params"] for e in both["per_episode"]] == [e["variation_params"] for e in eps]
    plain = evaluate(_Still(), out=tmp_path / "p", **{**kw, "episodes": 1})
    assert plain["variations"] == [] and "variation_params" not in plain["per_episode"][0]
    with pytest.raises(ValueError, match="not supported by the aloha env"):
        evaluate(_Still(), out=tmp_path / "a", **{**kw, "env_name": "aloha", "tasks": ["insertion"]},
                 variations="camera")


def test_eval_config_validates_and_the_cli_takes_the_flag():
    from robodual.cli.config_args import config_from_args
    from robodual.cli.main import build_parser
    from robodual.evaluation.config import EvalConfig

    base = dict(policy="p", tasks="drawer-open", out="o")
    assert EvalConfig(**base).variations is None
    assert EvalConfig(**base, variations=" Lighting,camera,lighting").variations == "lighting,camera"
    assert EvalConfig(**base, variations=["position"]).variations == "position"
    with pytest.raises(ValueError, match="eval config: variations: unknown variation 'fog'; valid variations: position"):
        EvalConfig(**base, variations="fog")
    with pytest.raises(ValueError, match="not supported by the aloha env"):
        EvalConfig(**{**base, "tasks": "insertion"}, env="aloha", variations="position")
    with pytest.raises(ValueError, match="--opposite"):
        EvalConfig(**base, variations="lighting", opposite=True)
    parser = build_parser()
    for flag in ("--variations", "--variation"):  # --variation: argparse's unambiguous prefix
        args = parser.parse_args(["eval", "--policy", "p", "--tasks", "drawer-open", "--out", "o", flag,
                                  "background,distractors"])
        assert config_from_args(EvalConfig, args).variations == "background,distractors"


def test_experiment_scenes_add_paired_evaluations_and_leave_the_rest_alone():
    """eval.scenes: the clean scene is evaluated as before (same hashes); each further scene adds
    one evaluation per evaluated policy at the largest size, with the first instruction set."""
    from experiment_fixtures import TINY_TOML

    from robodual.experiment import Plan, parse_config

    clean = tomllib.loads(TINY_TOML)
    clean["eval"]["scenes"] = ["clean"]
    plain = Plan(parse_config(clean)).steps
    raw = tomllib.loads(TINY_TOML)
    raw["eval"]["scenes"] = ["clean", "Distractors, lighting"]
    varied = Plan(parse_config(raw)).steps
    assert {s.hash for s in plain} <= {s.hash for s in varied}  # nothing of the clean plan changed
    extra = [s for s in varied if s.hash not in {p.hash for p in plain}]
    assert extra and all(s.kind == "eval" and s.params["variations"] == "distractors,lighting" for s in extra)
    assert all(s.labels[0]["scene"] == "distractors,lighting" and s.labels[0]["instructions"] == "train"
               and s.labels[0]["size"] == 2 for s in extra)
    evaluated = {p["name"] for p in raw["policy"] if p.get("evaluate", True)}
    assert {s.labels[0]["policy"] for s in extra} == evaluated
    raw["eval"]["scenes"] = ["clean", "distractors,lighting"]  # one spelling per scene
    assert sorted(s.hash for s in Plan(parse_config(raw)).steps) == sorted(s.hash for s in varied)
    raw["eval"]["scenes"] = ["clean", "fog"]
    with pytest.raises(ValueError, match="eval.scenes: unknown variation 'fog'"):
        parse_config(raw)
