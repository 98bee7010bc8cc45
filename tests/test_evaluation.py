import json

import numpy as np
import pytest

from robodual.evaluation.rollout import DEFAULT_EVAL_SEED_START, EpisodeResult, load_instructions, parse_seeds, summarize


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

    g = instruction_motion_gap(policy, task="drawer-open", seeds=[100_000], steps=2)
    assert g["instructions"] == ["open the drawer", "close the drawer"] and g["n_observations"] == 2
    assert g["gap"] > 0 and len(g["per_dim"]) == 4  # the instruction changes the action
    same = instruction_motion_gap(policy, task="drawer-open", instructions=("open the drawer",) * 2,
                                  seeds=[100_000], steps=1)
    assert same["gap"] == 0.0  # same observation, same noise, same words: same action
