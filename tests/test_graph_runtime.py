"""The "ort" sampling path (specialist/graph_runtime.py): the same chunks as the module code, one
graph per input signature, re-exported when the weights change, and "auto" falling back cleanly."""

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


def sessions(model) -> int:
    g = model.__dict__.get(graph_runtime._GRAPHS_ATTR)
    return 0 if g is None else len(g.sessions)


def both(model, cond, scale=None, scheduler=None, seed=0):
    sched = scheduler or make_scheduler(model.cfg)
    noise = torch.randn(cond.batch_size, model.cfg.chunk_size, model.cfg.action_dim,
                        generator=torch.Generator().manual_seed(seed))
    ref = sample(model, sched, cond, noise=noise, guidance_scale=scale, inference="eager")
    got = sample(model, sched, cond, noise=noise, guidance_scale=scale, inference="ort")
    return ref, got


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
    cond = make_cond(B=2, L=5)
    ref_all, got_all = both(model, cond, 3.0)
    model.cfg.guidance_interval = (0.75, 1.0)  # the first of [99, 74, 50, 25, 0] only
    ref, got = both(model, cond, 3.0)
    assert (got - ref).abs().max() < TOL_GUIDED
    assert (got - got_all).abs().max() > 1e-3
    assert sessions(model) == 2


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
    for L in (3, 5, 8):  # all in the first bucket (8): one export
        ref, got = both(model, make_cond(B=1, L=L, seed=L), 3.0)
        assert (got - ref).abs().max() < TOL_GUIDED, L
    assert sessions(model) == 1
    ref, got = both(model, make_cond(B=1, L=9), 3.0)  # the next bucket (16)
    assert (got - ref).abs().max() < TOL_GUIDED
    assert sessions(model) == 2
    assert graph_runtime.latent_bucket(1) == 8 and graph_runtime.latent_bucket(9) == 16


@pytest.mark.slow
def test_changed_weights_are_exported_again():
    model = model_of()
    cond = make_cond(B=1, L=5)
    _, before = both(model, cond, 3.0)
    with torch.no_grad():  # an optimiser step or load_state_dict modifies parameters in place
        for p in model.parameters():
            p.mul_(1.1)
    ref, after = both(model, cond, 3.0)
    assert (after - before).abs().max() > 1e-2
    assert (after - ref).abs().max() < TOL_GUIDED
    model.load_state_dict(model_of().state_dict())
    ref, got = both(model, cond, 3.0)
    assert (got - ref).abs().max() < TOL_GUIDED


@pytest.mark.slow
def test_a_model_that_has_sampled_through_ort_can_be_copied_and_pickled():
    """The sessions stay with their model: `copy.deepcopy` (as export does) and pickling work
    after an ort call, and the copy starts without sessions."""
    import copy
    import pickle

    model = model_of()
    cond = make_cond(B=1, L=5)
    _, got = both(model, cond, 1.0)
    assert sessions(model) == 1
    twin = copy.deepcopy(model)
    assert sessions(twin) == 0 and sessions(model) == 1
    _, again = both(twin, cond, 1.0)
    assert torch.equal(again, got)
    assert sessions(pickle.loads(pickle.dumps(model))) == 0


def test_auto_takes_the_graph_on_cpu_float32_and_fast_otherwise():
    model = model_of()
    sched = make_scheduler(model.cfg)
    cond = make_cond(B=1, L=5)
    assert resolve_inference(model, sched, "auto", cond) == "ort"
    assert resolve_inference(model, sched, "fast", cond) == "fast"
    assert resolve_inference(model, sched, "eager", cond) == "eager"
    noise = torch.randn(1, 6, 3)
    auto = sample(model, sched, cond, noise=noise)
    ort = sample(model, sched, cond, noise=noise, inference="ort")
    assert torch.equal(auto, ort)
    bf16 = dataclasses.replace(cond, proprio=cond.proprio.bfloat16())
    assert resolve_inference(model, sched, "auto", bf16) == "fast"
    with pytest.raises(ValueError, match="float32"):
        resolve_inference(model, sched, "ort", bf16)


def test_hf_sensor_is_refused_with_the_reason():
    sensors = [SensorConfig(name="observation.images.cam", image_size=16, patch_size=8, layers=1, heads=2, width=32,
                            encoder="hf", pretrained_path="/somewhere/siglip")]
    cfg = tiny_cfg(sensors=sensors)
    reason = graph_runtime.config_refusal(cfg)
    assert reason is not None and "encoder='hf'" in reason


def test_a_failed_export_falls_back_to_fast_once(monkeypatch):
    model = model_of()
    sched = make_scheduler(model.cfg)
    cond = make_cond(B=1, L=5)
    calls = []

    def broken(*a, **k):
        calls.append(1)
        raise ValueError("torch.onnx (torchscript) failed: unsupported operator")

    monkeypatch.setattr(graph_runtime, "export_onnx", broken)
    noise = torch.randn(1, 6, 3)
    fast = sample(model, sched, cond, noise=noise, inference="fast")
    with pytest.warns(UserWarning, match="could not be built"):
        got = sample(model, sched, cond, noise=noise)
    assert torch.equal(got, fast)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert torch.equal(sample(model, sched, cond, noise=noise), fast)  # no second export, no warning
    assert len(calls) == 1
    assert resolve_inference(model, sched, "auto", cond) == "fast"
    with pytest.raises(ValueError, match="unsupported operator"):
        sample(model, sched, cond, noise=noise, inference="ort")
    with torch.no_grad():  # new weights: the graph is tried again
        next(model.parameters()).add_(0.01)
    assert resolve_inference(model, sched, "auto", cond) == "ort"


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
