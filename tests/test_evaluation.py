import json

import numpy as np
import pytest

from robodual.evaluation.rollout import (
    DEFAULT_EVAL_SEED_START,
    EpisodeResult,
    evaluate,
    load_instructions,
    parse_seeds,
    summarize,
)
from robodual.specialist.sampling import SamplingOptions


def test_parse_seeds():
    assert parse_seeds("3-5", 3) == [3, 4, 5]
    assert parse_seeds("7,9", 2) == [7, 9]
    assert parse_seeds(None, 2) == [DEFAULT_EVAL_SEED_START, DEFAULT_EVAL_SEED_START + 1]
    for bad in ("5-3", "a-b", "1,x"):
        with pytest.raises(ValueError, match="--seeds"):
            parse_seeds(bad, 1)


def test_instructions_file(tmp_path):
    f = tmp_path / "i.json"
    f.write_text(json.dumps({"drawer-open": ["pull the drawer out", "open it"]}))
    assert load_instructions(f, ["drawer-open"]) == {"drawer-open": ["pull the drawer out", "open it"]}
    with pytest.raises(ValueError, match="not being evaluated"):
        load_instructions(f, ["handle-press"])
    f.write_text(json.dumps({"drawer-open": "not a list"}))
    with pytest.raises(ValueError, match="list of strings"):
        load_instructions(f, ["drawer-open"])


def test_summary_uses_lerobot_names():
    rs = [EpisodeResult("a", 0, True, 10, 1.0, "x"), EpisodeResult("a", 1, False, 50, 0.0, "x"),
          EpisodeResult("b", 0, True, 5, 2.0, "y")]
    info = summarize(rs, 1.0)
    assert info["per_task"]["a"]["pc_success"] == 50.0 and info["per_task"]["a"]["n_episodes"] == 2
    assert info["overall"]["n_episodes"] == 3
    np.testing.assert_allclose(info["overall"]["pc_success"], 200 / 3)


# ---------------------------------------------------------------------------------- robustness
def test_wilson_interval_known_values():
    from robodual.evaluation.rollout import wilson_interval

    for (k, n), (lo, hi) in {(8, 10): (49.0, 94.3), (0, 10): (0.0, 27.8), (10, 10): (72.2, 100.0),
                             (5, 10): (23.7, 76.3), (1, 1): (20.7, 100.0), (50, 100): (40.4, 59.6)}.items():
        got = wilson_interval(k, n)
        assert got == pytest.approx((lo, hi), abs=0.05), (k, n, got)
    assert wilson_interval(0, 0) == (0.0, 100.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_summary_reports_each_instruction_with_its_interval():
    rs = [EpisodeResult("a", s, ok, 10, 0.0, text, held_ticks=h)
          for s, (ok, text, h) in enumerate([(True, "x", 0), (False, "y", 2), (True, "x", 0), (True, "y", 0)])]
    info = summarize(rs, 1.0)
    a = info["per_task"]["a"]
    assert a["successes"] == 3 and a["ci95"] == pytest.approx([30.06, 95.44], abs=0.01)
    assert list(a["per_instruction"]) == ["x", "y"]
    assert a["per_instruction"]["x"] == {"n": 2, "successes": 2, "pc_success": 100.0,
                                         "ci95": pytest.approx([34.24, 100.0], abs=0.01)}
    assert a["per_instruction"]["y"]["n"] == 2 and a["per_instruction"]["y"]["pc_success"] == 50.0
    assert info["overall"]["successes"] == 3 and len(info["overall"]["ci95"]) == 2
    ep = info["per_episode"][1]
    assert (ep["seed"], ep["instruction"], ep["steps"], ep["success"], ep["held_ticks"]) == (1, "y", 10, False, 2)
    json.dumps(info)


def test_instruction_sets():
    from robodual.envs.instructions import paraphrases_for, training_phrasings

    tasks = ["drawer-open", "reach"]
    assert load_instructions(None, tasks, "metaworld") == {} == load_instructions("train", tasks, "metaworld")
    assert load_instructions("heldout", tasks, "metaworld") == {t: paraphrases_for(t) for t in tasks}
    assert load_instructions("phrasings", tasks, "metaworld") == {t: training_phrasings("metaworld", t) for t in tasks}
    assert load_instructions("heldout", ["insertion"], "aloha")["insertion"][0] == "plug the red peg into the blue socket"
    with pytest.raises(ValueError, match="--instructions"):
        load_instructions("heldout.json", tasks, "metaworld")  # neither a set nor a readable file


class _FakeEnv:
    """A scene that succeeds at step 2 for odd seeds; records what it was given."""

    fps, action_dim, proprio_dim, max_episode_steps = 10, 4, None, 5

    def __init__(self, task):
        self.task, self.instruction = task, f"train {task}"

    def reset(self, seed):
        self.seed, self.t = seed, 0
        return {}

    def step(self, action):
        self.t += 1
        return {}, 0.0, False, self.t >= self.max_episode_steps, {"success": self.seed % 2 == 1 and self.t == 2}

    def hold_action(self, a):
        return np.zeros(4, np.float32)

    view_camera = "view"

    def render_view(self, camera, size):
        return np.full((size, size, 3), self.t, np.uint8)

    def close(self):
        pass


class _FakePolicy:
    image_keys, action_dim, proprio_dim, image_size = [], 4, None, 16

    def __init__(self):
        self.seen = []

    def reset(self):
        pass

    def select_action(self, obs, instruction):
        self.seen.append(instruction)
        return np.zeros(4, np.float32)


def test_heldout_eval_spreads_the_paraphrases_round_robin_over_the_seeds(tmp_path, monkeypatch):
    from robodual.envs.instructions import paraphrases_for
    from robodual.evaluation import rollout

    monkeypatch.setattr(rollout, "make_env", lambda env, task, **kw: _FakeEnv(task))
    texts = load_instructions("heldout", ["drawer-open", "door-close"], "metaworld")
    info = rollout.evaluate(_FakePolicy(), env_name="metaworld", tasks=["drawer-open", "door-close"], episodes=6,
                            out=tmp_path, instructions=texts, progress=False, extra={"instructions": "heldout"})
    para = paraphrases_for("drawer-open")
    eps = [e for e in info["per_episode"] if e["task"] == "drawer-open"]
    assert [e["instruction"] for e in eps] == [para[i % 3] for i in range(6)]
    assert [e["seed"] for e in eps] == [DEFAULT_EVAL_SEED_START + i for i in range(6)]
    per = info["per_task"]["drawer-open"]["per_instruction"]
    assert list(per) == para and all(v["n"] == 2 for v in per.values())
    # seeds 100000.. : odd seeds succeed; paraphrase i gets seeds i and i + 3
    assert [per[p]["successes"] for p in para] == [1, 1, 1]
    written = json.loads((tmp_path / "eval_info.json").read_text())
    assert written["instructions"] == "heldout" and written["per_task"]["door-close"]["per_instruction"]
    # the default: the env's training instruction only
    info = rollout.evaluate(_FakePolicy(), env_name="metaworld", tasks=["reach"], episodes=2, out=tmp_path,
                            instructions=load_instructions("train", ["reach"], "metaworld"), progress=False)
    assert list(info["per_task"]["reach"]["per_instruction"]) == ["train reach"]


def test_eval_config_instruction_flags():
    from robodual.cli.main import build_parser
    from robodual.evaluation.config import EvalConfig

    a = build_parser().parse_args(["eval", "--policy", "p", "--tasks", "drawer-open", "--out", "o",
                                   "--instructions", "heldout", "--opposite"])
    assert (a.instructions, a.opposite) == ("heldout", True)
    b = build_parser().parse_args(["eval", "--policy", "p", "--tasks", "drawer-open", "--out", "o"])
    assert (b.instructions, b.opposite) == ("train", False)
    assert EvalConfig(policy="p", tasks="t", out="o", instructions=None).instructions == "train"


def test_opposite_pairs():
    from robodual.evaluation.robustness import opposite_task

    assert opposite_task("metaworld", "drawer-open-v3") == "drawer-close"
    assert opposite_task("metaworld", "window-close") == "window-open"
    assert opposite_task("metaworld", "door-close") == "door-open"
    assert opposite_task("metaworld", "reach") is None and opposite_task("aloha", "insertion") is None


def _tiny_text_policy():
    """A randomly initialised specialist that reads the instruction (text latents), on Meta-World
    topview images of 16 px; its zero-initialised output layers are randomised so it moves."""
    import torch

    from robodual.common.text import shared_text_embedder
    from robodual.data.stats import NormStats
    from robodual.policies.specialist_policy import SpecialistPolicy, SpecialistPolicyConfig
    from robodual.specialist.configuration import preset

    torch.manual_seed(0)
    dim = shared_text_embedder(SpecialistPolicyConfig.text_encoder_path, SpecialistPolicyConfig.text_max_tokens).dim
    spec = preset("cpu", sensor_names=["observation.images.topview"], action_dim=4, proprio_dim=4, latent_dim=dim,
                  image_size=16, layers=1, width=32, heads=2, guidance_scale=1.0)
    stats = {"action": NormStats.identity(4), "observation.state": NormStats.identity(4)}
    policy = SpecialistPolicy(SpecialistPolicyConfig(spec), stats).eval()
    with torch.no_grad():
        for p in policy.model.parameters():
            if p.abs().sum() == 0:
                p.normal_(0, 0.2)
    return policy


@pytest.mark.slow
def test_opposite_task_rate_and_motion_gap_run_on_a_tiny_policy():
    from robodual.evaluation.robustness import instruction_motion_gap, opposite_task_rate

    policy = _tiny_text_policy()
    r = opposite_task_rate(policy, tasks=["drawer-close", "reach"], episodes=2, max_steps=3)
    assert list(r["per_scene"]) == ["drawer-close"]  # reach has no opposite
    scene = r["per_scene"]["drawer-close"]
    assert scene["instructed_task"] == "drawer-open" and scene["n"] == 2 and 0 <= scene["pc_opposite"] <= 100
    from robodual.envs.instructions import paraphrases_for

    assert [e["instruction"] for e in r["per_episode"]] == paraphrases_for("drawer-open")[:2]
    assert r["overall"]["n"] == 2 and len(r["overall"]["ci95"]) == 2
    json.dumps(r)
    with pytest.raises(ValueError, match="num_envs"):
        opposite_task_rate(policy, tasks=["drawer-close"], episodes=2, max_steps=3, num_envs=0)

    g = instruction_motion_gap(policy, task="drawer-open", seeds=[100_000], steps=2)
    assert g["instructions"] == ["open the drawer", "close the drawer"] and g["n_observations"] == 2
    assert g["gap"] > 0 and len(g["per_dim"]) == 4  # the instruction changes the action
    same = instruction_motion_gap(policy, task="drawer-open", instructions=("open the drawer",) * 2,
                                  seeds=[100_000], steps=1)
    assert same["gap"] == 0.0  # same observation, same noise, same words: same action


# ------------------------------------------------------------- per-episode records, CLI summary
def test_cli_summary_prints_each_task_with_its_interval(monkeypatch, capsys):
    from robodual.cli import main as cli
    from robodual.evaluation import config

    rs = [EpisodeResult("reach", s, s < 8, 10, 0.0, "x") for s in range(10)]
    monkeypatch.setattr(config, "run_eval", lambda cfg: summarize(rs, 1.0))
    assert cli.main(["eval", "--policy", "p", "--tasks", "reach", "--out", "o"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["per_task"]["reach"]["pc_success"] == 80.0
    assert printed["per_task"]["reach"]["ci95"] == pytest.approx([49.0, 94.3], abs=0.05)
    assert printed["overall"]["ci95"] == printed["per_task"]["reach"]["ci95"]


def test_eval_config_validates_the_video_and_parallel_fields():
    from robodual.evaluation.config import EvalConfig

    ok = EvalConfig(policy="p", tasks="t", out="o", num_envs=4, video_size=128, video_camera="corner")
    assert (ok.num_envs, ok.video_size, ok.video_camera) == (4, 128, "corner")
    assert (EvalConfig(policy="p", tasks="t", out="o").num_envs, EvalConfig(policy="p", tasks="t", out="o").video_size) == (1, 256)
    for field, bad, msg in (("num_envs", 0, ">= 1"), ("video_size", 8, "16 to 2048"), ("video_camera", " ", "camera")):
        with pytest.raises(ValueError, match=f"{field} must be .*{msg}"):
            EvalConfig(policy="p", tasks="t", out="o", **{field: bad})


# ------------------------------------------------------------------------------------- videos
def test_video_frame_is_the_view_beside_the_upscaled_policy_view():
    from robodual.evaluation.video import video_frame

    view = np.full((32, 32, 3), 7, np.uint8)
    small = np.arange(8 * 8 * 3, dtype=np.uint8).reshape(8, 8, 3)
    f = video_frame(view, small, 32)
    assert f.shape == (32, 64, 3) and np.array_equal(f[:, :32], view)
    assert np.array_equal(f[:, 32:], np.repeat(np.repeat(small, 4, 0), 4, 1))  # each pixel a 4x4 block
    assert video_frame(view, None, 32).shape == (32, 32, 3)


class _Recording:
    """Wraps a specialist's batched step to keep every observation image and action it gets."""

    def __init__(self, policy):
        self.images, self.actions, inner = [], [], policy.select_actions

        def select_actions(obs, instructions, states, *rest):
            self.images += [o["observation.images.topview"].copy() for o in obs]
            acts = inner(obs, instructions, states, *rest)
            self.actions += [np.asarray(a).copy() for a in acts]
            return acts

        policy.select_actions = select_actions


@pytest.mark.slow
def test_videos_show_the_viewing_camera_and_leave_the_policy_view_bit_identical(tmp_path):
    import imageio.v3 as iio

    policy = _tiny_text_policy()
    rec = _Recording(policy)
    kw = dict(env_name="metaworld", tasks=["reach"], episodes=1, max_steps=3, progress=False)
    info = evaluate(policy, out=tmp_path / "v", videos=1, video_size=48, **kw)
    with_video, actions = list(rec.images), list(rec.actions)
    rec.images.clear(), rec.actions.clear()
    evaluate(policy, out=tmp_path / "n", videos=0, **kw)
    assert len(with_video) == 3 and all(a.shape == (16, 16, 3) for a in with_video)
    assert all(np.array_equal(a, b) for a, b in zip(with_video, rec.images, strict=True))
    np.testing.assert_array_equal(np.stack(actions), np.stack(rec.actions))  # same noise, same actions
    video = info["per_task"]["reach"]["video_paths"][0]
    assert video == "videos/reach_ep000_seed100000.mp4" and info["per_episode"][0]["video"] == video
    frames = iio.imread(tmp_path / "v" / video, plugin="pyav")
    assert frames.shape == (4, 48, 96, 3)  # 3 steps + the final state; view | policy view
    assert info["video"] == {"camera": "corner2", "size": 48, "layout": "viewing camera | policy view (upscaled)"}
    with pytest.raises(ValueError, match="--video-camera: metaworld has no camera 'nope'"):
        evaluate(policy, out=tmp_path / "bad", videos=1, video_camera="nope", **kw)


def test_view_renders_leave_observations_unchanged_on_aloha():
    from robodual.envs import make_env

    env = make_env("aloha", "transfer_cube", seed=0, cameras=["top"], image_size=16)
    try:
        a = env.reset(seed=3)["observation.images.top"]
        view = env.render_view(env.view_camera, 40)
        b = env.reset(seed=3)["observation.images.top"]
        assert view.shape == (40, 40, 3) and view.std() > 0 and np.array_equal(a, b)
        with pytest.raises(ValueError, match="unknown camera 'nope'"):
            env.render_view("nope", 40)
    finally:
        env.close()


# -------------------------------------------------------------------------- parallel evaluation
class _PointEnv:
    """A point moved by the actions from a seed-dependent start; success once x or y leaves
    [-1, 1], so episode lengths differ; the image shows x."""

    fps, action_dim, proprio_dim, max_episode_steps, view_camera = 10, 4, 4, 12, "view"

    def __init__(self, task="point", key="observation.images.topview"):
        self.task, self.key, self.instruction = task, key, "go right"

    def reset(self, seed):
        self.pos, self.t = np.random.default_rng(seed).uniform(-1, 1, 4).astype(np.float32), 0
        return self._obs()

    def _obs(self):
        return {self.key: np.full((16, 16, 3), int((np.tanh(self.pos[0]) + 1) * 120), np.uint8),
                "observation.state": self.pos.copy()}

    def step(self, action):
        self.pos = (self.pos + 0.5 * np.clip(action, -1, 1)).astype(np.float32)
        self.t += 1
        return self._obs(), float(self.pos[0]), False, self.t >= self.max_episode_steps, {"success": np.abs(self.pos[:2]).max() > 1}

    def hold_action(self, a):
        return np.zeros(4, np.float32)

    def render_view(self, camera, size):
        return np.zeros((size, size, 3), np.uint8)

    def close(self):
        pass


def _run(policy, n, seeds, key="observation.images.topview", max_steps=12):
    from robodual.evaluation.vector import Controllers, Episode, run_episodes

    ctl = Controllers(policy, n)
    try:
        eps = [Episode(i, s, "go right") for i, s in enumerate(seeds)]
        return run_episodes([_PointEnv(key=key) for _ in range(n)], ctl, eps, max_steps, keep_actions=True)
    finally:
        ctl.close()


def _same_episodes(a, b, atol=1e-5):
    assert [(o.episode.seed, o.steps, o.success, o.held_ticks) for o in a] == \
           [(o.episode.seed, o.steps, o.success, o.held_ticks) for o in b]
    for x, y in zip(a, b):
        np.testing.assert_allclose(np.stack(x.actions), np.stack(y.actions), atol=atol, rtol=0)


def test_parallel_episodes_equal_serial_ones_for_any_policy():
    class Greedy(_FakePolicy):
        image_keys = ["observation.images.topview"]

        def select_action(self, obs, instruction):
            return np.tanh(3 * (1.5 - obs["observation.state"])).astype(np.float32) * [1, 0.5, 0.5, 1]

    seeds = list(range(7))
    serial = _run(Greedy(), 1, seeds)
    assert len({o.steps for o in serial}) > 1 and any(o.success for o in serial)  # lengths differ
    _same_episodes(serial, _run(Greedy(), 3, seeds), atol=0)
    assert [o.episode.index for o in _run(Greedy(), 3, seeds)] == list(range(7))  # in episode order


@pytest.mark.slow
@pytest.mark.parametrize("aggregation", [True, False])
def test_batched_specialist_equals_serial_per_episode(aggregation):
    policy = _tiny_text_policy()
    policy.config.temporal_aggregation = aggregation
    seeds = [5, 6, 7, 8, 9]
    serial = _run(policy, 1, seeds)
    assert len({o.steps for o in serial}) > 1  # some episodes end early: envs take new ones mid-batch
    _same_episodes(serial, _run(policy, 3, seeds))
    # an episode's actions depend on its seed alone, not on what ran before it
    _same_episodes(serial[-1:], _run(policy, 1, seeds[-1:]))


@pytest.mark.slow
def test_parallel_evaluate_writes_the_serial_results(tmp_path):
    policy = _tiny_text_policy()
    kw = dict(env_name="metaworld", tasks=["reach"], episodes=3, max_steps=4, videos=1,
              video_size=32, progress=False)
    a = evaluate(policy, out=tmp_path / "a", **kw)
    b = evaluate(policy, out=tmp_path / "b", num_envs=2, **kw)
    keys = ("task", "seed", "instruction", "steps", "success", "held_ticks", "video")
    assert [{k: e[k] for k in keys} for e in a["per_episode"]] == [{k: e[k] for k in keys} for e in b["per_episode"]]
    np.testing.assert_allclose([e["sum_reward"] for e in a["per_episode"]],
                               [e["sum_reward"] for e in b["per_episode"]], rtol=1e-4)
    assert (a["num_envs"], b["num_envs"]) == (1, 2) and (tmp_path / "b" / b["per_episode"][0]["video"]).is_file()


@pytest.mark.slow
def test_dual_runtimes_stay_independent_across_parallel_envs(dual):
    from helpers import CAM

    from robodual.policies import from_pretrained
    from robodual.runtime import RuntimePolicy, make_runtime

    base = from_pretrained(dual["dual"])

    def runtime_policy():
        # a fixed 200 ms generalist latency at 20 Hz: outputs 4 ticks old, past the limit of 3: holds
        factory = lambda: make_runtime(base, "simulated", generalist_latency_s=0.2, staleness_limit=3)  # noqa: E731
        return RuntimePolicy(base, factory(), "simulated", factory=factory)

    seeds = [1, 2, 3, 4]
    serial = _run(runtime_policy(), 1, seeds, key=CAM, max_steps=10)
    assert sum(o.held_ticks for o in serial) > 0
    p = runtime_policy()
    parallel = _run(p, 3, seeds, key=CAM, max_steps=10)
    _same_episodes(serial, parallel)
    assert p.runtime.specialist is base.specialist  # the runtime is given back as it was


def _fixed_action(policy):
    """A function giving the policy's action on one fixed observation, from a fresh episode and seed."""
    import torch

    rng = np.random.default_rng(0)
    obs = {"observation.images.topview": rng.integers(0, 256, (16, 16, 3), dtype=np.uint8),
           "observation.state": np.zeros(4, np.float32)}

    def act():
        policy.reset()
        torch.manual_seed(0)
        return policy.select_action(obs, "open the drawer")

    return act


def test_timestep_spacing_is_an_evaluation_time_override():
    """--timestep-spacing leading re-builds the sampler's schedule ([80..0] instead of [99, 74, .., 0]),
    changes the action, and is refused when it names no spacing."""
    from robodual.evaluation.config import EvalConfig

    policy = _tiny_text_policy()
    policy.scheduler.set_timesteps(policy.config.specialist.num_inference_steps)
    assert policy.scheduler.timesteps.tolist() == [99, 74, 50, 25, 0]
    act = _fixed_action(policy)

    before = act()
    policy.set_sampling(SamplingOptions(timestep_spacing="leading"))
    policy.scheduler.set_timesteps(policy.config.specialist.num_inference_steps)
    assert policy.scheduler.timesteps.tolist() == [80, 60, 40, 20, 0]
    assert not np.allclose(before, act())
    assert policy.config.specialist.timestep_spacing == "linspace"  # the saved config is never changed
    with pytest.raises(ValueError, match="timestep_spacing must be one of"):
        policy.set_sampling(SamplingOptions(timestep_spacing="first"))
    with pytest.raises(ValueError, match="timestep_spacing must be 'leading' or 'trailing' or 'linspace'"):
        EvalConfig(policy="p", tasks="t", out="o", timestep_spacing="first")


@pytest.mark.slow
def test_guidance_interval_is_an_evaluation_time_override():
    """--guidance-interval changes a guided policy's action, a refused value leaves the policy as it
    was, and the flag parses "low,high"."""
    from robodual.cli.main import build_parser
    from robodual.evaluation.config import EvalConfig

    policy = _tiny_text_policy()
    saved = policy.config.specialist.to_dict()
    policy.set_sampling(SamplingOptions(guidance_scale=3.0))
    act = _fixed_action(policy)

    first = act()  # the default interval: the first step only
    policy.set_sampling(SamplingOptions(guidance_scale=3.0, guidance_interval=(0.0, 1.0)))
    assert not np.allclose(first, act())  # every step
    every = act()
    policy.set_sampling(SamplingOptions(guidance_scale=3.0, guidance_interval=(0.9, 1.0)))
    assert policy.model.cfg.guidance_interval == (0.9, 1.0) and policy.guidance_scale == 3.0
    assert not np.allclose(every, act())
    with pytest.raises(ValueError, match="guidance_interval must be two numbers"):
        policy.set_sampling(SamplingOptions(guidance_interval=(0.9, 0.1)))
    assert policy.model.cfg.guidance_interval == (0.9, 1.0)  # a refused value leaves the policy as it was
    assert policy.config.specialist.to_dict() == saved  # deploy-time options are never written back
    resolved = policy.sampling.resolved(policy.config.specialist)
    assert resolved.timestep_spacing == "linspace" and resolved.num_inference_steps == 5
    with pytest.raises(ValueError, match="eval config: guidance_interval must be two numbers low,high"):
        EvalConfig(policy="p", tasks="t", out="o", guidance_interval=(1.0, 0.5))
    a = build_parser().parse_args(["eval", "--policy", "p", "--tasks", "t", "--out", "o", "--guidance-interval", "0.9,1"])
    assert a.guidance_interval == (0.9, 1.0)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["eval", "--policy", "p", "--tasks", "t", "--out", "o", "--guidance-interval", "a,b"])


@pytest.mark.slow
def test_opposite_task_rate_batched_equals_serial():
    """The opposite-task runs batch the policy across environments like `evaluate`, with the same
    episodes as one environment at a time (3 episodes on 2 envs: one env takes a second episode)."""
    from robodual.evaluation.robustness import opposite_task_rate

    policy = _tiny_text_policy()
    kw = dict(tasks=["drawer-close", "door-open"], episodes=3, max_steps=4)
    serial = opposite_task_rate(policy, **kw)
    batched = opposite_task_rate(policy, num_envs=2, **kw)
    assert (serial["num_envs"], batched["num_envs"]) == (1, 2)
    assert list(batched["per_scene"]) == ["drawer-close", "door-open"]
    key = lambda r: [(e["task"], e["seed"], e["instruction"], e["success"], e["steps"]) for e in r["per_episode"]]
    assert key(batched) == key(serial)
    for a, b in zip(serial["per_episode"], batched["per_episode"]):
        assert b["sum_reward"] == pytest.approx(a["sum_reward"], abs=1e-6)


def test_task_envs_checks_the_policy_and_closes_every_env_on_any_exit(monkeypatch):
    """The one per-task skeleton of `evaluate` and `opposite_task_rate`: n envs for the policy's
    cameras, checked against its dimensions, all closed whether the body ends, raises, or the
    check itself refuses the policy."""
    from robodual.evaluation import rollout

    made = []

    class Env:
        action_dim, proprio_dim, task = 4, 4, "drawer-open"

        def __init__(self, *a, **kw):
            self.closed, self.kw = False, kw
            made.append(self)

        def close(self):
            self.closed = True

    monkeypatch.setattr(rollout, "make_env", Env)

    class Policy:
        image_keys, image_size, action_dim, proprio_dim = ["observation.images.topview"], 16, 4, 4

    with rollout.task_envs(Policy(), "metaworld", "drawer-open", 3, seed=7) as envs:
        assert len(envs) == 3 and not any(e.closed for e in envs)
        assert envs[0].kw == {"seed": 7, "cameras": ["topview"], "image_size": 16}
    assert len(made) == 3 and all(e.closed for e in made)

    made.clear()
    with pytest.raises(RuntimeError, match="inside"):
        with rollout.task_envs(Policy(), "metaworld", "drawer-open", 2, seed=0, image_size=32):
            raise RuntimeError("inside")
    assert len(made) == 2 and all(e.closed for e in made) and made[0].kw["image_size"] == 32

    made.clear()
    wrong = Policy()
    wrong.action_dim = 14
    with pytest.raises(ValueError, match="action_dim is 14"):
        with rollout.task_envs(wrong, "metaworld", "drawer-open", 2, seed=0):
            pytest.fail("the body must not run for an incompatible policy")
    assert len(made) == 2 and all(e.closed for e in made)


def test_evaluation_seeds_that_collected_training_demonstrations_are_refused(tmp_path):
    import json as _json

    from helpers import write_synthetic_dataset
    from robodual.evaluation.config import EvalConfig, run_eval
    from robodual.training.config import SpecialistTrainConfig
    from robodual.training.train_specialist import train_specialist

    ds = write_synthetic_dataset(tmp_path / "ds", episodes=2)
    # as collect() records it: the seeds of the committed episodes and the failed attempts
    (ds / "meta" / "robodual_collection.json").write_text(_json.dumps(
        {"per_task": {"drawer-open": {"seeds": [0, 1, 3], "failed_seeds": [2], "next_seed": 4}}}))
    run = train_specialist(SpecialistTrainConfig(dataset=str(ds), out=str(tmp_path / "spec"), steps=1, batch_size=2,
                                                 save_every=1, logger="none", random_shift=0,
                                                 overrides={"layers": 1, "width": 32, "heads": 2}), progress=False)
    with pytest.raises(ValueError, match=r"seeds 2-5 overlap the seeds 0-3 that collected the 'drawer-open' "
                                         r"demonstrations of .* in 2-3"):
        run_eval(EvalConfig(policy=str(run), tasks="drawer-open", out=str(tmp_path / "ev"), episodes=4, seeds="2-5"))
    assert not (tmp_path / "ev").exists()  # refused before anything ran
