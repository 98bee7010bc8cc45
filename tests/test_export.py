"""`robodual export`: the ONNX artefact of a specialist's control step, run by the numpy loader
`robodual_client.exported.ExportedPolicy`, acts as the eager policy does.

Each export takes ~10-40 s on a busy 2-core machine (three exports here)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from robodual.cli.main import main
from robodual.data.stats import NormStats
from robodual.policies.export import (
    config_refusal,
    default_instructions,
    export_checkpoint,
    export_policy,
    read_instructions,
)
from robodual.policies.specialist_policy import GENERALIST_ACTION_STATS, SpecialistPolicy, SpecialistPolicyConfig
from robodual.records import GeneralistOutput
from robodual.specialist.configuration import SensorConfig, preset
from robodual.specialist.diffusion import sample

pytest.importorskip("onnxruntime")
from robodual_client.exported import ExportedPolicy, _resize_weights

CAM = "observation.images.rgb"
INSTRUCTIONS = ["push the block", "open the drawer"]
TOL = 1e-4  # normalised action units


def _stats(a: int, p: int, rng: np.random.Generator) -> dict[str, NormStats]:
    """Non-trivial statistics: a min-max state with one constant dimension, a mean-std action."""
    lo = rng.uniform(-2, 0, p)
    hi = lo + rng.uniform(0.5, 3, p)
    hi[-1] = lo[-1]  # constant in the data: normalised to 0
    state = NormStats(mean=(lo + hi) / 2, std=hi - lo, min=lo, max=hi)
    action = NormStats(mean=rng.normal(size=a), std=rng.uniform(0.5, 2, a), min=-np.ones(a), max=np.ones(a),
                       mode="mean_std")
    return {"observation.state": state, "action": action}


def tiny_policy(*, dual: bool = False, aggregation: bool = True, seed: int = 0, **overrides) -> SpecialistPolicy:
    torch.manual_seed(seed)
    kw = dict(action_dim=4, proprio_dim=5, latent_dim=16 if dual else 384, image_size=16, layers=1, width=32,
              heads=2)
    spec = preset("cpu", sensor_names=[CAM], **{**kw, **overrides})
    stats = _stats(4, 5, np.random.default_rng(seed))
    if dual:
        stats[GENERALIST_ACTION_STATS] = NormStats(mean=np.zeros(4), std=np.ones(4), min=-2 * np.ones(4),
                                                   max=3 * np.ones(4))
    cfg = SpecialistPolicyConfig(spec, temporal_aggregation=aggregation, generalist_path="/nowhere/gen" if dual else None,
                                 latency_max=3 if dual else None)
    policy = SpecialistPolicy(cfg, stats).eval()
    with torch.no_grad():  # open the zero-initialised adaLN gates and output layer: a non-trivial function
        for prm in policy.model.parameters():
            prm.add_(torch.randn_like(prm) * 0.05)
    return policy


def observation(rng: np.random.Generator, state=None, policy: SpecialistPolicy | None = None) -> dict:
    """A camera image of another size than the sensor's (resized) and a state inside the trained range."""
    if state is None:
        st = policy.stats["observation.state"] if policy is not None else None
        state = rng.uniform(-1, 1, 5) if st is None else st.min + rng.uniform(0, 1, 5) * (st.max - st.min)
    state = np.asarray(state, np.float32)
    return {CAM: rng.integers(0, 256, (20, 24, 3), dtype=np.uint8), "observation.state": state}


def eager_chunk(policy: SpecialistPolicy, obs: dict, noise: np.ndarray, instruction=None, generalist=None,
                age: int = 0, inference: str = "eager") -> np.ndarray:
    """The normalised chunk of `sample` from `noise`, conditioned as select_action conditions."""
    state = torch.as_tensor(obs["observation.state"])[None]
    cond = policy.build_condition(state, {CAM: obs[CAM][None]}, [instruction] if instruction else None,
                                  generalist, age)
    x = sample(policy.model, policy.scheduler, cond, noise=torch.as_tensor(noise)[None], inference=inference)
    return x[0].numpy()


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    policy = tiny_policy()
    out = export_policy(policy, tmp_path_factory.mktemp("export") / "artefact", instructions=INSTRUCTIONS)
    return policy, out


@pytest.mark.slow
def test_the_artefact_holds_what_the_loader_needs(exported):
    _, out = exported
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "model.onnx", "normalization.json",
                                                    "text_latents.npz"]
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["format"] == "onnx" and cfg["policy_type"] == "specialist" and cfg["exporter"] == "dynamo"
    assert [i["name"] for i in cfg["inputs"]] == ["proprio", "image_0", "latents", "latents_mask", "noise"]
    assert cfg["inputs"][1]["shape"] == [1, 3, 16, 16] and cfg["inputs"][2]["shape"] == [1, 32, 384]
    assert cfg["guidance_scale"] == 3.0 and cfg["num_inference_steps"] == 5 and cfg["aggregation_m"] == 0.1
    assert cfg["check"]["max_abs_diff"] < TOL
    assert cfg["text_pooling"] == "tokens"
    assert ExportedPolicy(out).instructions == INSTRUCTIONS


@pytest.mark.slow
def test_a_sentence_pooled_policy_exports_its_one_latent_token(tmp_path):
    policy = tiny_policy()
    policy.config.text_pooling = "mean"
    out = export_policy(policy, tmp_path / "artefact", instructions=INSTRUCTIONS)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["text_pooling"] == "mean" and cfg["inputs"][2]["shape"] == [1, 1, 384]
    runner = ExportedPolicy(out, threads=1)
    obs, noise = observation(np.random.default_rng(3), policy=policy), np.random.default_rng(4).standard_normal(
        (8, 4)).astype(np.float32)
    got = runner.predict_chunk(obs, INSTRUCTIONS[1], noise=noise, normalized=True)
    assert np.abs(got - eager_chunk(policy, obs, noise, INSTRUCTIONS[1])).max() < TOL


def test_chunk_parity_with_the_eager_policy_on_fixed_inputs(exported):
    policy, out = exported
    runner = ExportedPolicy(out, threads=1)
    rng = np.random.default_rng(1)
    worst = worst_raw = 0.0
    for i in range(3):
        obs, noise = observation(rng, policy=policy), rng.standard_normal((8, 4)).astype(np.float32)
        instruction = INSTRUCTIONS[i % 2]
        got = runner.predict_chunk(obs, instruction, noise=noise, normalized=True)
        for inference in ("eager", "fast"):
            ref = eager_chunk(policy, obs, noise, instruction, inference=inference)
            worst = max(worst, float(np.abs(got - ref).max()))
        raw = runner.predict_chunk(obs, instruction, noise=noise)
        ref_raw = policy.stats["action"].unnormalize(torch.as_tensor(ref)).numpy()
        worst_raw = max(worst_raw, float(np.abs(raw - ref_raw).max()))
    assert worst < TOL and worst_raw < TOL * 10, (worst, worst_raw)


def test_select_action_parity_over_steps_with_aggregation_and_clipping(exported):
    policy, out = exported
    runner = ExportedPolicy(out, threads=1)
    rng = np.random.default_rng(2)
    policy.reset()
    runner.reset()
    for t in range(11):  # more than a chunk: the aggregation window fills and slides
        state = [9.0, -9.0, 0.0, 0.1, 5.0] if t == 3 else None  # t = 3: clipped into the trained range
        obs = observation(rng, state, policy)
        torch.manual_seed(100 + t)
        noise = torch.randn(1, 8, 4)[0].numpy()  # what sample() draws from the global generator
        torch.manual_seed(100 + t)
        a = policy.select_action(obs, "open the drawer")
        b = runner.select_action(obs, "open the drawer", noise=noise)
        assert b.shape == (4,) and np.abs(a - b).max() < TOL * 10, (t, a, b)
    assert runner.clipped_states == policy.clipped_states == 1


def test_unknown_instructions_and_bad_observations_are_refused(exported):
    policy, out = exported
    runner = ExportedPolicy(out)
    obs = observation(np.random.default_rng(3), policy=policy)
    with pytest.raises(ValueError, match="'close the door' was not exported"):
        runner.select_action(obs, "close the door")
    with pytest.raises(ValueError, match="observation.state"):
        runner.select_action({**obs, "observation.state": np.full(5, np.nan)}, INSTRUCTIONS[0])
    with pytest.raises(ValueError, match="rgb"):
        runner.select_action({**obs, CAM: obs[CAM].astype(np.float32)}, INSTRUCTIONS[0])


def test_the_loader_runs_without_torch(exported):
    _, out = exported
    code = f"""
import sys, numpy as np
from robodual_client.exported import ExportedPolicy
p = ExportedPolicy({str(out)!r}, threads=1, seed=0)
obs = {{{CAM!r}: np.zeros((16, 16, 3), np.uint8), "observation.state": np.zeros(5, np.float32)}}
acts = [p.select_action(obs, {INSTRUCTIONS[0]!r}) for _ in range(3)]
assert all(a.shape == (4,) and np.isfinite(a).all() for a in acts)
heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "robodual", "transformers", "diffusers"))
assert not heavy, heavy
print("ok")
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stdout + r.stderr


def test_the_numpy_resize_matches_torch_antialiased_bilinear():
    rng = np.random.default_rng(4)
    for h, w, s in [(20, 24, 16), (16, 16, 64), (480, 640, 224), (33, 47, 32), (7, 300, 64)]:
        x = torch.as_tensor(rng.random((1, 1, h, w), dtype=np.float32))
        ref = F.interpolate(x, size=(s, s), mode="bilinear", antialias=True, align_corners=False)[0, 0].numpy()
        got = _resize_weights(h, s) @ x[0, 0].numpy() @ _resize_weights(w, s).T
        assert np.abs(got - ref).max() < 1e-6, (h, w, s)


@pytest.mark.slow
def test_a_dual_artefact_takes_the_generalists_output_and_matches_eager(tmp_path):
    policy = tiny_policy(dual=True, aggregation=False, seed=5)
    out = export_policy(policy, tmp_path / "dual", latent_tokens=10, exporter="torchscript")
    runner = ExportedPolicy(out, threads=1)
    cfg = runner.config
    assert cfg["policy_type"] == "dual" and cfg["latents"] == {"source": "generalist", "tokens": 10, "dim": 16}
    assert [i["name"] for i in cfg["inputs"]][-3:] == ["generalist_actions", "generalist_actions_mask", "noise"]
    rng = np.random.default_rng(6)
    lat = rng.standard_normal((7, 16)).astype(np.float32)  # shorter than 10: padded with masked tokens
    mask = np.array([True] * 5 + [False] * 2)
    acts = (rng.integers(0, 256, (3, 4)) / 127.5 - 1).astype(np.float32)  # bin centres in [-1, 1], k_g = 3
    gen = GeneralistOutput(actions=torch.as_tensor(acts)[None], latents=torch.as_tensor(lat)[None],
                           latents_mask=torch.as_tensor(mask)[None])
    for age in (0, 2, 5):  # 5 >= k_g: an empty window
        obs, noise = observation(rng, policy=policy), rng.standard_normal((8, 4)).astype(np.float32)
        got = runner.predict_chunk(obs, generalist_actions=acts, generalist_latents=lat, generalist_latents_mask=mask,
                                   age=age, noise=noise, normalized=True)
        ref = eager_chunk(policy, obs, noise, generalist=gen, age=age)
        assert np.abs(got - ref).max() < TOL, age
    # open-loop chunks (temporal_aggregation off): one chunk, then its queued actions
    policy.reset()
    rng_obs = observation(rng, policy=policy)
    torch.manual_seed(7)
    noise = torch.randn(1, 8, 4)[0].numpy()
    torch.manual_seed(7)
    eager = [policy.select_action(rng_obs, "x", generalist=gen, age=0) for _ in range(3)]
    ours = [runner.select_action(rng_obs, generalist_actions=acts, generalist_latents=lat,
                                 generalist_latents_mask=mask, noise=noise) for _ in range(3)]
    assert all(np.abs(a - b).max() < TOL * 10 for a, b in zip(eager, ours))
    runner.reset()  # (queued actions are returned without a model call, as the eager policy does)
    with pytest.raises(ValueError, match="generalist"):
        runner.select_action(rng_obs)
    with pytest.raises(ValueError, match="at most 10"):
        runner.select_action(rng_obs, generalist_actions=acts, generalist_latents=np.zeros((11, 16), np.float32))


def test_what_cannot_be_exported_is_refused_clearly(tmp_path):
    hf = preset("cpu", sensor_names=[CAM], image_size=16)
    hf.sensors = [SensorConfig(name=CAM, encoder="hf", pretrained_path="/models/dinov2")]
    assert "encoder='hf'" in config_refusal(hf)
    with pytest.raises(ValueError, match="noise_scheduler_type is 'DDPM'"):
        export_policy(tiny_policy(noise_scheduler_type="DDPM"), tmp_path / "ddpm", instructions=INSTRUCTIONS)
    with pytest.raises(ValueError, match="format 'tensorrt' is not supported"):
        export_policy(tiny_policy(), tmp_path / "x", format="tensorrt")
    assert not (tmp_path / "ddpm").exists() and not (tmp_path / "x").exists()
    # a saved hf-encoder checkpoint is refused from its config, before its vision model would load
    d = tiny_policy(use_latents=False).save_pretrained(tmp_path / "hf_policy")
    raw = json.loads((d / "config.json").read_text())
    raw["specialist"]["sensors"][0].update(encoder="hf", pretrained_path=str(tmp_path / "no-model"))
    (d / "config.json").write_text(json.dumps(raw))
    with pytest.raises(ValueError, match="encoder='hf'"):
        export_checkpoint(d, tmp_path / "hf_out")


@pytest.mark.slow
def test_cli_round_trip_and_its_one_line_errors(tmp_path, capsys):
    policy = tiny_policy(seed=8)
    policy.config.extra["dataset"] = str(tmp_path / "moved-away")  # not here: --instructions is needed
    d = policy.save_pretrained(tmp_path / "policy")
    assert default_instructions(policy.config) is None
    assert main(["export", "--policy", str(d), "--out", str(tmp_path / "art")]) == 2
    assert "robodual: error: a specialist-only export needs the instructions" in capsys.readouterr().err
    (tmp_path / "instr.json").write_text(json.dumps(INSTRUCTIONS))
    assert read_instructions(tmp_path / "instr.json") == INSTRUCTIONS
    assert main(["export", "--policy", str(d), "--out", str(tmp_path / "art"),
                 "--instructions", str(tmp_path / "instr.json")]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["instructions"] == 2 and summary["check"]["max_abs_diff"] < TOL
    loaded = SpecialistPolicy.from_pretrained(d, inference="eager")
    runner = ExportedPolicy(tmp_path / "art")
    rng = np.random.default_rng(9)
    obs, noise = observation(rng, policy=policy), rng.standard_normal((8, 4)).astype(np.float32)
    got = runner.predict_chunk(obs, INSTRUCTIONS[1], noise=noise, normalized=True)
    assert np.abs(got - eager_chunk(loaded, obs, noise, INSTRUCTIONS[1])).max() < TOL
    # refusals are one `robodual: error:` line
    raw = json.loads((d / "config.json").read_text())
    raw["specialist"]["noise_scheduler_type"] = "DDPM"
    (d / "config.json").write_text(json.dumps(raw))
    assert main(["export", "--policy", str(d), "--out", str(tmp_path / "art2")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("robodual: error: cannot export this specialist: noise_scheduler_type")


def test_a_trained_dual_system_exported_from_its_run_acts_as_the_dual_policy(dual, tmp_path):
    """End to end: the latent length is measured from the (tiny) generalist; the generalist's
    outputs and ages come from DualPolicy, the artefact replaces its specialist."""
    from helpers import CAM as DS_CAM

    from robodual.policies.dual_policy import DualPolicy

    spec = SpecialistPolicy.from_pretrained(dual["dual"])  # 2 training steps: open the near-zero gates
    torch.manual_seed(11)
    with torch.no_grad():
        for prm in spec.model.parameters():
            prm.add_(torch.randn_like(prm) * 0.05)
    run = spec.save_pretrained(tmp_path / "dual")  # still names the generalist (and its fingerprint)
    out = export_checkpoint(run, tmp_path / "art", exporter="torchscript")
    runner = ExportedPolicy(out, threads=1)
    assert runner.is_dual and runner.config["latents"]["source"] == "generalist"
    policy = DualPolicy.from_pretrained(run)
    policy.specialist.inference = "eager"
    rng = np.random.default_rng(10)
    worst, actions = 0.0, []
    for t in range(2 * policy.generalist_every + 1):  # the generalist runs again after generalist_every ticks
        obs = {DS_CAM: rng.integers(0, 256, (16, 16, 3), dtype=np.uint8),
               "observation.state": rng.normal(size=4).astype(np.float32)}
        torch.manual_seed(200 + t)
        noise = torch.randn(1, runner.chunk_size, runner.action_dim)[0].numpy()
        torch.manual_seed(200 + t)
        a = policy.select_action(obs, "push the block")
        g = policy.last_output  # the generalist output this tick used, and its age
        b = runner.select_action(obs, generalist_actions=g.actions[0].numpy(), generalist_latents=g.latents[0].numpy(),
                                 generalist_latents_mask=g.latents_mask[0].numpy(), age=t - g.tick, noise=noise)
        worst = max(worst, float(np.abs(a - b).max()))
        actions.append(a)
    assert worst < TOL * 10, worst
    assert np.ptp(np.stack(actions), axis=0).max() > 1e-3  # a function of its inputs, not a constant


@pytest.mark.parametrize("mode", ["min_max", "mean_std"])
def test_the_clients_numpy_copies_match_the_functions_they_mirror(mode):
    """The robot client must not import torch, so it carries numpy copies of the normalisation,
    the image resize and temporal aggregation; each is held to the function it mirrors."""
    from robodual.common.images import images_to_tensor
    from robodual.data.stats import NormStats
    from robodual.specialist.aggregation import TemporalAggregator
    from robodual_client.exported import _Aggregator, _Norm, _Resizer

    rng = np.random.default_rng(0)
    lo = rng.normal(size=5)
    ns = NormStats(mean=rng.normal(size=5), std=rng.uniform(0.1, 2, 5), min=lo, max=lo + np.array([1, 2, 0, 3, 1e-9]),
                   mode=mode)
    norm = _Norm(ns.to_dict())
    x = rng.normal(size=(7, 5)).astype(np.float32)
    np.testing.assert_allclose(norm.normalize(x), ns.normalize(x), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(norm.unnormalize(x), ns.unnormalize(x), rtol=1e-5, atol=1e-5)
    img = rng.integers(0, 256, (37, 23, 3), dtype=np.uint8)
    for size in (16, 23, 64):
        np.testing.assert_allclose(_Resizer()(img, size), images_to_tensor(img, size, "cpu")[0].numpy(), atol=2e-6)
    ref, mine = TemporalAggregator(4, 0.1), _Aggregator(4, 0.1)
    for t in range(9):
        chunk = rng.normal(size=(4, 3)).astype(np.float32)
        if t % 3 != 2:  # some ticks add no chunk (the open-loop steps between replans)
            ref.add(chunk)
            mine.add(chunk)
        np.testing.assert_allclose(mine.pop(), ref.pop(), rtol=1e-6, atol=1e-6)
