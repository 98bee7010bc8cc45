import itertools
import json

import pytest
import torch
from diffusers import DDIMScheduler

from robodual.evaluation.bench import bench_specialist, count_flops, matmul_peak
from robodual.records import SpecialistCondition
from robodual.specialist import inference
from robodual.specialist.configuration import SensorConfig, SpecialistConfig
from robodual.specialist.diffusion import encode_for_sampling, make_scheduler, sample
from robodual.specialist.inference import DDIMSteps
from robodual.specialist.schedulers import DDIMScheduler as NextStepDDIM
from robodual.specialist.modeling import SensorEncoder, SpecialistModel


def small_cfg(**kw) -> SpecialistConfig:
    sensors = [SensorConfig(name="cam", image_size=16, patch_size=8, layers=2, heads=2, width=32)]
    base = dict(action_dim=3, proprio_dim=2, chunk_size=6, layers=2, heads=2, width=32, latent_dim=12, sensors=sensors)
    base.update(kw)
    return SpecialistConfig(**base)


def randomize(model: torch.nn.Module, scale=0.2, seed=0) -> None:
    """Open every adaLN-Zero branch so that the comparisons see real computation."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * scale)


def make_cond(B=2, L=5, seed=0, generalist=False, chunk=6, A=3) -> SpecialistCondition:
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(B, L, dtype=torch.bool)
    mask[0, -2:] = False
    cond = SpecialistCondition(
        proprio=torch.randn(B, 2, generator=g),
        images={"cam": torch.rand(B, 3, 16, 16, generator=g)},
        latents=torch.randn(B, L, 12, generator=g),
        latents_mask=mask,
    )
    if generalist:
        cond.generalist_actions = torch.rand(B, chunk, A, generator=g) * 2 - 1
        gm = torch.ones(B, chunk, dtype=torch.bool)
        gm[:, -2:] = False
        cond.generalist_actions_mask = gm
    return cond


# --- the benchmark ---------------------------------------------------------------------------
@pytest.mark.slow
def test_bench_cpu_preset_returns_sane_numbers():
    r = bench_specialist("cpu", repeats=2, warmup=1)
    for key in (
        "preset", "trainable_params", "params_breakdown", "step_ms", "step_ms_p90", "encode_ms", "denoise_ms",
        "denoise_steps", "guidance", "image_size", "cameras", "threads", "torch_version", "device",
    ):
        assert key in r, key
    json.dumps(r)  # JSON-able
    assert r["preset"] == "cpu" and r["device"] == "cpu" and r["torch_version"] == torch.__version__
    assert r["trainable_params"] == r["params_breakdown"]["trainable"] > 0
    assert r["denoise_steps"] == 5 and r["guidance"]["scale"] == 3.0 and r["guidance"]["batched_branches"] == 2
    assert r["image_size"] == 64 and r["cameras"] == 1 and r["threads"] == torch.get_num_threads() >= 1
    for k in ("step_ms", "step_ms_p90", "encode_ms", "sensor_ms", "denoise_ms"):
        assert 0 < r[k] < 60_000, (k, r[k])
    assert r["step_ms_p90"] >= r["step_ms"] and r["sensor_ms"] <= r["encode_ms"] * 1.5
    # the policy's default "auto" runs the cpu preset as one ONNX graph, the fast path timed beside it
    assert r["inference"] == "ort" and r["parts_inference"] == "fast"
    assert r["fast_step_ms"] > 0 and r["speedup_vs_fast"] == pytest.approx(r["fast_step_ms"] / r["step_ms"])


@pytest.mark.slow
def test_bench_options():
    before = torch.get_num_threads()
    r = bench_specialist("cpu", image_size=32, cameras=2, threads=1, repeats=1, warmup=0, dtype="bfloat16", baseline=True)
    assert torch.get_num_threads() == before  # restored
    assert r["threads"] == 1 and r["image_size"] == 32 and r["cameras"] == 2 and r["dtype"] == "bfloat16"
    assert r["inference"] == "fast" and "fast_step_ms" not in r  # the graph takes float32 only
    assert len([k for k in r["params_breakdown"] if k.startswith("encoder[")]) == 2
    assert 0 <= r["precision_check"]["max_abs_err"] < 0.5
    assert r["baseline_step_ms"] > 0 and r["speedup_vs_baseline"] > 0
    with pytest.raises(ValueError):
        bench_specialist("cpu", dtype="float16")


# --- DDIM step helper: bitwise equal to diffusers ------------------------------------------------
@pytest.mark.parametrize(
    "prediction_type,clip,steps,dtype,spacing",
    list(itertools.product(["sample", "epsilon", "v_prediction"], [True, False], [1, 5, 7], [torch.float32, torch.bfloat16],
                           ["trailing", "leading", "linspace"])),
)
def test_ddim_steps_equal_ddim_scheduler(prediction_type, clip, steps, dtype, spacing):
    cfg = small_cfg(prediction_type=prediction_type, clip_sample=clip, timestep_spacing=spacing)
    sched, ref_sched = make_scheduler(cfg), make_scheduler(cfg)
    ddim = DDIMSteps(sched, steps)
    ref_sched.set_timesteps(steps)
    assert ddim.exact and torch.equal(ddim.timesteps, ref_sched.timesteps)
    g = torch.Generator().manual_seed(0)
    x = (torch.randn(3, 6, 3, generator=g) * 1.5).to(dtype)
    y = x.clone()
    for i, t in enumerate(ref_sched.timesteps):
        out = (torch.randn(3, 6, 3, generator=g) * 1.5).to(dtype)
        x = ddim.step(i, out, x)
        y = ref_sched.step(out, t, y).prev_sample
        assert x.dtype == y.dtype and torch.equal(x, y), (i, (x - y).abs().max())



@pytest.mark.slow
def test_count_flops_counts_matmuls_and_the_bench_reports_flops_and_peak():
    a, b = torch.randn(3, 5), torch.randn(5, 7)
    assert count_flops(lambda: a @ b) == 2 * 3 * 5 * 7
    lin = torch.nn.Linear(4, 6)
    assert count_flops(lambda: lin(torch.randn(2, 4))) == 2 * 2 * 4 * 6
    peak = matmul_peak(n=64, repeats=1)
    assert peak["gflops_per_s"] > 0 and peak["dtype"] == "float32" and peak["matmul"] == 64
    kw = dict(image_size=32, threads=1, repeats=1, warmup=0)
    r8 = bench_specialist("cpu", inference="eager", **kw)
    r16 = bench_specialist("cpu", overrides={"chunk_size": 16}, **kw)
    assert r8["inference"] == "eager" and r16["inference"] == "ort"
    assert r8["chunk_size"] == 8 and r16["chunk_size"] == 16
    # the denoiser's matmuls grow with k_s; the encoders do not
    assert 0 < r8["step_flops"] < r16["step_flops"] < 2 * r8["step_flops"]
    for r in (r8, r16):
        assert r["peak"]["gflops_per_s"] > 0 and r["peak"]["threads"] == 1
        assert r["peak_fraction"] == pytest.approx(r["step_flops"] / (r["step_ms"] * 1e-3) / 1e9
                                                   / r["peak"]["gflops_per_s"])
    with pytest.raises(ValueError, match="inference must be one of"):
        bench_specialist("cpu", inference="compiled", **kw)

@pytest.mark.parametrize("spacing,timesteps", [("linspace", [99, 74, 50, 25, 0]), ("trailing", [99, 79, 59, 39, 19]),
                                               ("leading", [80, 60, 40, 20, 0])])
def test_every_ddim_step_lands_on_the_next_listed_timestep(spacing, timesteps):
    """Given the true clean sample as its output, step i returns exactly the noisy sample at the
    next listed timestep, and the clean sample after the last, on the eager scheduler's `step`
    and on DDIMSteps (the fast path and the graph). diffusers' own step goes to t - T // steps,
    which for "linspace" is not the next entry (diffusers issue #11347): it fails this test."""
    sched = make_scheduler(small_cfg(timestep_spacing=spacing))
    ddim = DDIMSteps(sched, 5)
    assert ddim.timesteps.tolist() == timesteps and sched.final_alpha_cumprod.item() == 1.0
    g = torch.Generator().manual_seed(0)
    x0, eps = torch.rand(2, 6, 3, generator=g) * 2 - 1, torch.randn(2, 6, 3, generator=g)
    noisy = lambda t: sched.add_noise(x0, eps, torch.tensor([t]))  # noqa: E731
    targets = [noisy(t) for t in timesteps[1:]] + [x0]
    upstream = DDIMScheduler.from_config(sched.config)
    upstream.set_timesteps(5)
    for i, t in enumerate(timesteps):
        x = noisy(t)
        torch.testing.assert_close(ddim.step(i, x0, x), targets[i], rtol=0, atol=1e-6)
        torch.testing.assert_close(sched.step(x0, t, x).prev_sample, targets[i], rtol=0, atol=1e-6)
        off = (upstream.step(x0, t, x).prev_sample - targets[i]).abs().max().item()
        assert (off > 1e-3) == (spacing == "linspace" and i < 4), (i, off)  # the upstream defect, linspace only
    assert torch.equal(ddim.step(4, x0, noisy(timesteps[-1])), x0)
    with pytest.raises(ValueError, match="not one of the scheduler's timesteps"):
        sched.step(x0, 42, x0)


def test_ddim_steps_fall_back_for_thresholding():
    sched = NextStepDDIM(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", prediction_type="sample",
                          thresholding=True, clip_sample=False)
    ref = DDIMScheduler.from_config(sched.config)
    ddim = DDIMSteps(sched, 5)
    ref.set_timesteps(5)
    assert not ddim.exact
    x, out = torch.randn(2, 6, 3), torch.randn(2, 6, 3)
    assert torch.equal(ddim.step(0, out, x), ref.step(out, ref.timesteps[0], x).prev_sample)


# --- inference fast paths compute the model's function ------------------------------------------
@pytest.mark.parametrize(
    "kw,generalist,repeats",
    [({}, False, 2), ({}, True, 2), ({}, True, 1), ({"use_generalist_actions": False}, False, 2),
     ({"use_proprio": False}, False, 2), ({"use_latents": False, "use_sensors": False}, True, 1)],
)
def test_fast_denoiser_matches_model_denoise(kw, generalist, repeats):
    cfg = small_cfg(**kw)
    model = SpecialistModel(cfg).eval()
    randomize(model)
    assert inference.supports(model, make_scheduler(cfg)) is None
    cond = make_cond(generalist=generalist)
    with torch.no_grad():
        enc = model.encode_condition(cond)
        if repeats == 2:
            enc = enc.repeat_for_guidance(model.encode_condition(cond, {"proprio": torch.ones(2, dtype=torch.bool),
                                                                        "latents": torch.ones(2, dtype=torch.bool)}))
        ts = torch.tensor([99, 60, 21, 0])
        den = inference.FastDenoiser(model, enc, ts, repeats)
        x = torch.randn(2, 6, 3)
        for i, t in enumerate(ts):
            ref = model.denoise(torch.cat([x] * repeats), t.expand(2 * repeats), enc)
            out = den(i, x)
            assert out.shape == ref.shape
            torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-4 * ref.abs().max().item())


@pytest.mark.slow
@pytest.mark.parametrize("spacing", ["linspace", "trailing", "leading"])
def test_fast_sampling_matches_reference_and_returns_a_normal_tensor(spacing):
    cfg = small_cfg(timestep_spacing=spacing)
    model = SpecialistModel(cfg).eval()
    randomize(model, scale=0.1)
    sched = make_scheduler(cfg)
    assert sched.config.timestep_spacing == spacing
    cond, noise = make_cond(generalist=True), torch.randn(2, 6, 3)
    a = sample(model, sched, cond, noise=noise, inference="fast")
    b = sample(model, sched, cond, noise=noise, inference="eager")
    torch.testing.assert_close(a, b, rtol=0, atol=1e-4)
    assert torch.equal(sample(model, sched, cond, noise=noise, inference="auto"), a)  # "auto" is the fast path here
    c = sample(model, sched, cond, noise=noise, inference="ort")
    torch.testing.assert_close(c, b, rtol=0, atol=1e-4)
    for x in (a, b, c):
        assert not x.is_inference()
        x += 1  # callers may modify it in place


def test_fast_path_is_skipped_for_hooked_or_training_models():
    cfg = small_cfg(dropout=0.1)
    model = SpecialistModel(cfg)
    sched = make_scheduler(cfg)
    assert "dropout" in inference.supports(model, sched)  # training mode with dropout: the reference path applies it
    model.eval()
    assert inference.supports(model, sched) is None
    h = model.blocks[0].mlp.register_forward_hook(lambda *a: None)
    assert "hooks" in inference.supports(model, sched)
    with pytest.raises(ValueError, match="hooks"):
        sample(model, sched, make_cond(), inference="fast")
    h.remove()
    assert inference.supports(model, sched) is None
    h = model.sensors["cam"].encoder.register_forward_hook(lambda *a: None)
    assert "sensor 'cam'" in inference.supports(model, sched)
    h.remove()
    assert inference.supports(model, sched) is None


@pytest.mark.parametrize(
    "sensor,out_width",
    [(SensorConfig(name="cam", image_size=32, patch_size=8, layers=2, heads=4, width=64), 64),
     (SensorConfig(name="cam", image_size=32, patch_size=16, layers=1, heads=2, width=32), 48),
     (SensorConfig(name="depth", channels=1, image_size=16, patch_size=8, layers=1, heads=2, width=32, resampler_layers=2), 32)],
)
def test_encoder_inference_path_matches_module_path(sensor, out_width):
    enc = SensorEncoder(sensor, out_width).eval()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in enc.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)
    images = torch.rand(2, sensor.channels, sensor.image_size, sensor.image_size, generator=g)
    ref = enc(images)  # autograd on: module path
    with torch.no_grad():
        out = inference.resampler_forward(enc.resampler, inference.vit_forward(enc.encoder, images))
        ref_nograd = enc(images)
    torch.testing.assert_close(out, ref.detach(), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out, ref_nograd, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("generalist,guided", [(False, ("proprio", "latents")), (True, ("proprio", "latents", "generalist_actions"))])
def test_encode_for_sampling_equals_separate_branches(generalist, guided):
    cfg = small_cfg(guided_conditions=guided)
    model = SpecialistModel(cfg).eval()
    randomize(model)
    cond = make_cond(generalist=generalist)
    with torch.no_grad():
        enc, use_cfg = encode_for_sampling(model, cond)
        st = model.encode_sensors(cond.images)
        drop = {c: torch.ones(2, dtype=torch.bool) for c in guided}
        ref = model.encode_condition(cond, sensor_tokens=st).repeat_for_guidance(
            model.encode_condition(cond, drop, sensor_tokens=st))
        assert use_cfg and enc.cond_vec.shape == (4, 32)
        close = lambda a, b: torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)  # noqa: E731
        close(enc.cond_vec, ref.cond_vec)
        assert torch.equal(enc.context_mask, ref.context_mask) and torch.equal(enc.gen_mask, ref.gen_mask)
        close(enc.gen_actions, ref.gen_actions)
        for (k, v), (k2, v2) in zip(enc.context_kv, ref.context_kv):
            close(k, k2)
            close(v, v2)
        enc, use_cfg = encode_for_sampling(model, cond, guidance_scale=1.0)
        assert not use_cfg and enc.cond_vec.shape == (2, 32)


# --- the inference argument -------------------------------------------------------------------
def test_inference_argument_is_validated_and_fast_names_what_it_does_not_cover():
    cfg = small_cfg()
    model = SpecialistModel(cfg).eval()
    sched, cond = make_scheduler(cfg), make_cond()
    with pytest.raises(ValueError, match="inference must be one of"):
        sample(model, sched, cond, inference="turbo")
    thresh = NextStepDDIM(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", prediction_type="sample",
                           thresholding=True, clip_sample=False)
    assert "thresholding" in inference.supports(model, thresh)
    with pytest.raises(ValueError, match="thresholding"):
        sample(model, thresh, cond, inference="fast")
    assert inference.supports(model, None) is None  # the model alone (encoding)


def test_fast_encoders_equal_eager_encoders():
    cfg = small_cfg()
    model = SpecialistModel(cfg).eval()
    randomize(model, scale=0.05)
    cond = make_cond(generalist=True)
    with torch.no_grad():
        a, use_a = encode_for_sampling(model, cond, inference="fast")
        b, use_b = encode_for_sampling(model, cond, inference="eager")
        torch.testing.assert_close(inference.encode_sensors(model, cond.images), model.encode_sensors(cond.images),
                                   rtol=1e-4, atol=1e-5)
    assert use_a and use_b
    torch.testing.assert_close(a.cond_vec, b.cond_vec)
    for (k, v), (k2, v2) in zip(a.context_kv, b.context_kv):
        torch.testing.assert_close(k, k2, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(v, v2, rtol=1e-4, atol=1e-5)
    bad = dict(cond.images)
    bad["cam"] = bad["cam"][:, :1]
    with pytest.raises(ValueError, match="expected 3 channels"):  # the model's own error, either way
        inference.encode_sensors(model, bad)
