"""The "ort" sampling path (specialist/graph_runtime.py): the same chunks as the module code, one
graph per input signature, a compiled sampler that never runs weights other than its own, a policy
that compiles again whenever its weights change, and "auto" falling back cleanly."""

import dataclasses
import warnings

import pytest
import torch

pytest.importorskip("onnxruntime")

from robodual.specialist import diffusion, graph_runtime  # noqa: E402
from robodual.specialist.configuration import SensorConfig  # noqa: E402
from robodual.specialist.diffusion import make_scheduler, resolve_inference, sample  # noqa: E402
from robodual.specialist.modeling import SpecialistModel  # noqa: E402
from test_specialist import make_cond, randomize, tiny_cfg  # noqa: E402

TOL = 1e-4  # normalised units, the tolerance `robodual export` checks
# Guidance 3 extrapolates every step's output (cond + 2 (cond - uncond)), so the float32 rounding
# in which two correct implementations differ grows over the 5 steps: on this randomized model
# eager against the graph (and against the fast path) differs by up to 2.5e-4 at scale 3 with each
# of the three spacings (4 noise seeds measured), and up to 1.1e-5 at scale 1.
TOL_GUIDED = 5e-4


def model_of(**kw) -> SpecialistModel:
    torch.manual_seed(0)
    m = SpecialistModel(tiny_cfg(**kw)).eval()
    randomize(m)
    return m


def both(model, cond, scale=None, scheduler=None, seed=0, graph=None):
    """eager and the graph (`graph`'s sessions, else one compiled for this call) on the same noise."""
    sched = scheduler or make_scheduler(model.cfg)
    noise = torch.randn(cond.batch_size, model.cfg.chunk_size, model.cfg.action_dim,
                        generator=torch.Generator().manual_seed(seed))
    ref = sample(model, sched, cond, noise=noise, guidance_scale=scale, inference="eager")
    if graph is not None:
        return ref, graph.sample(cond, noise, guidance_scale=scale)
    return ref, sample(model, sched, cond, noise=noise, guidance_scale=scale, inference="ort")


@pytest.mark.slow
@pytest.mark.parametrize("scale", [1.0, 3.0])
def test_ort_matches_eager_with_and_without_guidance(scale):
    model = model_of()
    ref, got = both(model, make_cond(B=2, L=5), scale)
    assert got.shape == ref.shape and got.dtype == torch.float32
    assert (got - ref).abs().max() < (TOL if scale == 1.0 else TOL_GUIDED)
    # guidance really ran in the graph: scale 3 differs from scale 1
    _, other = both(model, make_cond(B=2, L=5), 1.0 if scale == 3.0 else 3.0)
    assert (other - got).abs().max() > 1e-3


@pytest.mark.slow
def test_guidance_interval_is_in_the_graph_and_its_key():
    """A graph guides the steps the config's interval selects, as eager does, and a changed interval
    gets a graph of its own (not the cached one of the old interval)."""
    model = model_of(guidance_interval=(0.0, 1.0))  # every step, the paper's
    graph = graph_runtime.GraphSampler(model, make_scheduler(model.cfg))
    cond = make_cond(B=2, L=5)
    ref_all, got_all = both(model, cond, 3.0, graph=graph)
    model.cfg.guidance_interval = (0.75, 1.0)  # the first of [99, 74, 50, 25, 0] only
    ref, got = both(model, cond, 3.0, graph=graph)
    assert (got - ref).abs().max() < TOL_GUIDED
    assert (got - got_all).abs().max() > 1e-3
    assert len(graph.sessions) == 2


def test_dual_condition_and_leading_spacing_match_eager():
    model = model_of(use_generalist_actions=True, timestep_spacing="leading")
    cond = make_cond(B=1, L=7)
    g = torch.Generator().manual_seed(3)
    cond.generalist_actions = torch.rand(1, 6, 3, generator=g) * 2 - 1
    cond.generalist_actions_mask = torch.tensor([[True, True, True, False, False, False]])
    ref, got = both(model, cond, 3.0)
    assert (got - ref).abs().max() < TOL_GUIDED
    cond.generalist_actions = cond.generalist_actions_mask = None  # no chunk: the model's null
    ref, got = both(model, cond, 3.0)
    assert (got - ref).abs().max() < TOL_GUIDED


@pytest.mark.slow
def test_latent_lengths_share_a_padded_graph_and_stay_exact():
    model = model_of()
    graph = graph_runtime.GraphSampler(model, make_scheduler(model.cfg))
    for L in (3, 5, 8):  # all in the first bucket (8): one export
        ref, got = both(model, make_cond(B=1, L=L, seed=L), 3.0, graph=graph)
        assert (got - ref).abs().max() < TOL_GUIDED, L
    assert len(graph.sessions) == 1
    ref, got = both(model, make_cond(B=1, L=9), 3.0, graph=graph)  # the next bucket (16)
    assert (got - ref).abs().max() < TOL_GUIDED
    assert len(graph.sessions) == 2
    assert graph_runtime.latent_bucket(1) == 8 and graph_runtime.latent_bucket(9) == 16


def test_a_compiled_sampler_never_runs_weights_other_than_its_own():
    """Changed weights are refused, never run stale: in place through autograd's view (an optimiser
    step, load_state_dict) on the next call; through `.data` (diffusers' EMAModel.copy_to, `p.data =`)
    when a new signature would export from them."""
    model = model_of()
    graph = graph_runtime.GraphSampler(model, make_scheduler(model.cfg))
    cond = make_cond(B=1, L=5)
    ref, before = both(model, cond, 1.0, graph=graph)
    assert (before - ref).abs().max() < TOL
    with torch.no_grad():
        for p in model.parameters():
            p.mul_(1.1)
    assert graph.stale()
    with pytest.raises(ValueError, match="changed since this graph sampler was compiled"):
        both(model, cond, 1.0, graph=graph)
    graph = graph_runtime.GraphSampler(model, make_scheduler(model.cfg))
    _, got = both(model, cond, 1.0, graph=graph)
    for p in model.parameters():  # as EMAModel.copy_to writes: no version counter sees it
        p.data.copy_(p.data * 0.9)
    assert not graph.stale()
    with pytest.raises(ValueError, match="through .data"):
        both(model, make_cond(B=2, L=5), 1.0, graph=graph)  # a new signature: not exported from other weights
    # a graph compiled for one call is compiled from the weights as they are: never stale
    ref, now = both(model, cond, 1.0)
    assert (now - ref).abs().max() < TOL and (now - got).abs().max() > 1e-3


def test_a_policy_compiles_again_whenever_its_weights_change():
    """SpecialistPolicy's compiled graph follows load_state_dict, optimiser-style in-place changes,
    set_sampling and recompile() (after a `.data` write); a deep copy of a policy that has sampled
    through the graph works and compiles its own, and neither the model nor the slot pickles sessions."""
    import copy
    import pickle

    import numpy as np
    from test_export import observation, tiny_policy

    def act(policy, seed=0):
        policy.reset()
        policy.seed_noise(0)
        return policy.select_action(observation(np.random.default_rng(seed), policy=policy), "open the drawer")

    def eager(policy):
        twin = copy.deepcopy(policy)
        twin.inference = "eager"
        return act(twin)

    policy = tiny_policy()
    assert policy.inference == "auto"
    a = act(policy)
    assert policy._compiled.graph is not None  # "auto" took the graph
    np.testing.assert_allclose(a, eager(policy), atol=1e-4)
    other = tiny_policy(seed=1)
    policy.load_state_dict(other.state_dict())
    b = act(policy)
    assert np.abs(b - a).max() > 1e-3
    np.testing.assert_allclose(b, eager(policy), atol=1e-4)
    with torch.no_grad():
        for p in policy.model.parameters():
            p.mul_(0.9)
    c = act(policy)
    np.testing.assert_allclose(c, eager(policy), atol=1e-4)
    for p in policy.model.parameters():
        p.data.copy_(p.data * 1.1)
    policy.recompile()
    np.testing.assert_allclose(act(policy), eager(policy), atol=1e-4)
    twin = copy.deepcopy(policy)
    assert twin._compiled.graph is None
    np.testing.assert_allclose(act(twin), act(policy), atol=1e-6)
    assert twin._compiled.graph is not None and twin._compiled.graph is not policy._compiled.graph
    assert pickle.loads(pickle.dumps(policy._compiled)).graph is None
    assert pickle.loads(pickle.dumps(policy.model)) is not None  # no sessions on the model itself


def test_auto_takes_the_graph_on_cpu_float32_at_batch_1_and_fast_otherwise():
    """For a policy's control step (`resolve_inference`); `sample` itself never picks the graph."""
    model = model_of()
    sched = make_scheduler(model.cfg)
    cond = make_cond(B=1, L=5)
    assert resolve_inference(model, sched, "auto", cond) == "ort"
    assert resolve_inference(model, sched, "fast", cond) == "fast"
    assert resolve_inference(model, sched, "eager", cond) == "eager"
    noise = torch.randn(1, 6, 3)
    assert torch.equal(sample(model, sched, cond, noise=noise), sample(model, sched, cond, noise=noise, inference="fast"))
    # a batch takes the fast path under auto (the graph is slower there), the graph when asked
    batch = make_cond(B=4, L=5)
    assert resolve_inference(model, sched, "auto", batch) == "fast"
    assert resolve_inference(model, sched, "ort", batch) == "ort"
    bf16 = dataclasses.replace(cond, proprio=cond.proprio.bfloat16())
    assert resolve_inference(model, sched, "auto", bf16) == "fast"
    with pytest.raises(ValueError, match="float32"):
        resolve_inference(model, sched, "ort", bf16)
    with pytest.raises(ValueError, match="inference='ort' cannot run: .*float32"):  # sample() refuses the same
        sample(model, sched, bf16, inference="ort")


def test_hf_sensor_is_refused_with_the_reason():
    sensors = [SensorConfig(name="observation.images.cam", image_size=16, patch_size=8, layers=1, heads=2, width=32,
                            encoder="hf", pretrained_path="/somewhere/siglip")]
    cfg = tiny_cfg(sensors=sensors)
    reason = graph_runtime.config_refusal(cfg)
    assert reason is not None and "encoder='hf'" in reason


def test_a_failed_export_falls_back_to_fast_once(monkeypatch):
    """A policy whose graph cannot be built samples the fast path, warning once and exporting once
    for its weights; explicit "ort" raises; new weights try the graph again."""
    import numpy as np
    from test_export import observation, tiny_policy

    calls = []

    def broken(*a, **k):
        calls.append(1)
        raise ValueError("torch.onnx (torchscript) failed: unsupported operator")

    monkeypatch.setattr(graph_runtime, "export_onnx", broken)
    monkeypatch.setenv("ROBODUAL_GRAPH_CACHE", "off")
    policy = tiny_policy()

    def act(p):
        p.reset()
        p.seed_noise(0)
        return p.select_action(observation(np.random.default_rng(0), policy=p), "open the drawer")

    fast = tiny_policy()
    fast.inference = "fast"
    with pytest.warns(UserWarning, match="could not be built"):
        got = act(policy)
    np.testing.assert_array_equal(got, act(fast))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(act(policy), got)  # no second export, no warning
    assert len(calls) == 1
    policy.inference = "ort"
    with pytest.raises(ValueError, match="unsupported operator"):
        act(policy)
    policy.inference = "auto"
    with torch.no_grad():  # new weights: the graph is tried again
        next(policy.model.parameters()).add_(0.01)
    with pytest.warns(UserWarning, match="could not be built"):
        act(policy)
    assert len(calls) == 3


def test_missing_onnxruntime_means_fast(monkeypatch):
    model = model_of()
    monkeypatch.setattr(graph_runtime, "onnxruntime_available", lambda: False)
    cond = make_cond(B=1, L=5)
    assert resolve_inference(model, make_scheduler(model.cfg), "auto", cond) == "fast"
    with pytest.raises(ValueError, match="onnxruntime is not installed"):
        diffusion.resolve_inference(model, make_scheduler(model.cfg), "ort", cond)


def test_the_graph_leaves_the_model_mode_alone_and_runs_under_inference_mode():
    model = model_of()
    model.train()  # no dropout in the tiny config: the fast path and the graph cover it
    cond = make_cond(B=1, L=5)
    with torch.inference_mode():
        ref, got = both(model, cond, 3.0)
    assert model.training
    assert (got - ref).abs().max() < TOL_GUIDED


def test_an_exported_graph_is_reused_from_disk_for_the_same_weights(monkeypatch, tmp_path):
    """A second model object with the same weights (a checkpoint loaded again) takes the graph
    from the disk cache instead of exporting; other weights export anew; the cache can be off."""
    monkeypatch.setenv("ROBODUAL_GRAPH_CACHE", str(tmp_path / "graphs"))
    exports = []
    real = graph_runtime.export_onnx
    monkeypatch.setattr(graph_runtime, "export_onnx", lambda *a, **k: (exports.append(1), real(*a, **k))[1])
    cond = make_cond(B=1, L=5)
    ref, got = both(model_of(), cond, 1.0)
    assert len(exports) == 1 and len(list((tmp_path / "graphs").glob("*.onnx"))) == 1
    ref2, got2 = both(model_of(), cond, 1.0)  # a new object, the same weights
    assert len(exports) == 1 and torch.equal(got2, got) and (got2 - ref2).abs().max() < TOL
    other = model_of()
    with torch.no_grad():
        next(other.parameters()).add_(0.5)
    both(other, cond, 1.0)
    assert len(exports) == 2 and len(list((tmp_path / "graphs").glob("*.onnx"))) == 2
    monkeypatch.setenv("ROBODUAL_GRAPH_CACHE", "off")
    both(model_of(), cond, 1.0)
    assert len(exports) == 3 and len(list((tmp_path / "graphs").glob("*.onnx"))) == 2
