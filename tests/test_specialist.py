import dataclasses
import warnings

import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler, DDPMScheduler, DPMSolverMultistepScheduler, EulerDiscreteScheduler


from robodual.policies.conditioning import shifted_window
from robodual.records import SpecialistCondition
from robodual.specialist.aggregation import TemporalAggregator
from robodual.specialist.configuration import SpecialistConfig, SensorConfig, cpu, paper, preset
from robodual.specialist import diffusion, inference
from robodual.specialist.diffusion import condition_drops, guidance_drop, guided, make_scheduler, sample, training_loss
from robodual.specialist.modeling import SpecialistModel
from robodual.specialist.schedulers import DDIMScheduler as NextStepDDIM


def saved(d: dict) -> SpecialistConfig:
    """A specialist config dict as a saved policy's, loaded (migrated to the current format)."""
    from robodual.policies.pretrained import migrate

    return SpecialistConfig.from_dict(migrate("policy", {"policy_type": "specialist", "specialist": d})["specialist"])


def tiny_cfg(**kw) -> SpecialistConfig:
    sensors = [SensorConfig(name="observation.images.cam", image_size=16, patch_size=8, layers=1, heads=2, width=32)]
    base = dict(action_dim=3, proprio_dim=2, chunk_size=6, layers=2, heads=2, width=32, latent_dim=12, sensors=sensors)
    base.update(kw)
    return SpecialistConfig(**base)


def make_cond(B=2, L=5, seed=0) -> SpecialistCondition:
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(B, L, dtype=torch.bool)
    mask[0, -2:] = False
    return SpecialistCondition(
        proprio=torch.randn(B, 2, generator=g),
        images={"observation.images.cam": torch.rand(B, 3, 16, 16, generator=g)},
        latents=torch.randn(B, L, 12, generator=g),
        latents_mask=mask,
    )


def randomize(model: torch.nn.Module, seed=0) -> None:
    """adaLN-Zero starts with every branch closed; open them so tests see real computation."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.2)


def test_paper_preset_matches_table5_and_parameter_count():
    cfg = paper()
    assert (cfg.layers, cfg.heads, cfg.width, cfg.mlp_ratio, cfg.chunk_size) == (6, 8, 256, 4.0, 8)
    s = cfg.sensors[0]
    assert (s.layers, s.heads, s.width, s.mlp_ratio, s.patch_size, s.image_size) == (6, 8, 256, 4.0, 16, 224)
    assert (s.resampler_layers, s.resampler_tokens, s.resampler_mlp_ratio) == (1, 8, 4.0)
    assert (cfg.num_train_timesteps, cfg.num_inference_steps, cfg.prediction_type) == (100, 5, "sample")
    assert (cfg.uncond_prob, cfg.guidance_scale, cfg.aggregation_m) == (0.1, 3.0, 0.1)  # appendix A/B
    assert cfg.guided_conditions == ("proprio", "latents")
    assert (cfg.uncond_stale_prob, cfg.proprio_drop_prob, cfg.latents_drop_prob, cfg.generalist_actions_drop_prob) \
        == (0.5, 0.0, 0.0, 0.1)
    parts = SpecialistModel(cfg).parameter_breakdown()
    # The paper states 16.2M for DiT + one ViT encoder + one resampler.
    assert 15.5e6 < parts["total"] < 16.9e6, parts
    assert 4.5e6 < parts["encoder[observation.images.rgb]"] < 6.5e6
    assert parts["dit"] > 9e6


def test_action_tokens_are_causal():
    torch.manual_seed(0)
    model = SpecialistModel(tiny_cfg()).eval()
    randomize(model)
    cond = make_cond()
    noisy = torch.randn(2, 6, 3)
    t = torch.tensor([10, 50])
    with torch.no_grad():
        out = model(noisy, t, cond)
        for j in range(1, 6):
            changed = noisy.clone()
            changed[:, j:] += torch.randn(2, 6 - j, 3)
            out2 = model(changed, t, cond)
            torch.testing.assert_close(out2[:, :j], out[:, :j], rtol=0, atol=1e-5)
            assert (out2[:, j] - out[:, j]).abs().max() > 1e-3  # token j itself does depend on its input


def test_padding_mask_hides_latent_tokens():
    model = SpecialistModel(tiny_cfg()).eval()
    randomize(model)
    cond = make_cond()
    noisy, t = torch.randn(2, 6, 3), torch.tensor([3, 3])
    with torch.no_grad():
        out = model(noisy, t, cond)
        cond.latents[0, -2:] += 100.0  # masked positions of sample 0
        out2 = model(noisy, t, cond)
        torch.testing.assert_close(out2[0], out[0], rtol=0, atol=1e-5)
        cond.latents[1, -1] += 100.0  # a real token of sample 1
        assert (model(noisy, t, cond)[1] - out[1]).abs().max() > 1e-3


def test_dropped_conditions_are_ignored():
    model = SpecialistModel(tiny_cfg()).eval()
    randomize(model)
    noisy, t = torch.randn(2, 6, 3), torch.tensor([3, 7])
    drop = {"proprio": torch.ones(2, dtype=torch.bool), "latents": torch.ones(2, dtype=torch.bool)}
    with torch.no_grad():
        a = model(noisy, t, make_cond(seed=1), drop)
        c2 = make_cond(seed=1)
        c2.proprio += 5
        c2.latents += 5
        b = model(noisy, t, c2, drop)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-5)


def test_guidance_math():
    c, u = torch.tensor([2.0, 0.0]), torch.tensor([1.0, 1.0])
    torch.testing.assert_close(guided(c, u, 3.0), torch.tensor([4.0, -2.0]))
    torch.testing.assert_close(guided(c, u, 1.0), c)
    torch.testing.assert_close(guided(c, u, 0.0), u)


@pytest.mark.slow
def test_sampling_with_guidance_scale_one_equals_conditional_only():
    cfg = tiny_cfg()
    model = SpecialistModel(cfg).eval()
    randomize(model)
    sched = make_scheduler(cfg)
    cond = make_cond()
    noise = torch.randn(2, 6, 3)
    g1 = sample(model, sched, cond, guidance_scale=1.0, noise=noise)
    # manual conditional-only DDIM loop
    enc = model.encode_condition(cond)
    sched.set_timesteps(cfg.num_inference_steps)
    x = noise.clone()
    with torch.no_grad():
        for t in sched.timesteps:
            x = sched.step(model.denoise(x, t.expand(2), enc), t, x).prev_sample
    torch.testing.assert_close(g1, x, rtol=0, atol=1e-5)
    g3 = sample(model, sched, cond, guidance_scale=3.0, noise=noise)
    assert (g3 - g1).abs().max() > 1e-4
    assert g3.abs().max() <= 1.0 + 1e-6  # clip_sample keeps normalised actions in range


def _manual_guided_loop(model, sched, cond, noise, scale, guide_at):
    """The plain DDIM loop, guided on the steps listed in guide_at, the conditional branch elsewhere."""
    B = cond.batch_size
    enc = model.encode_condition(cond)
    drop = {k: torch.ones(B, dtype=torch.bool) for k in model.cfg.guided_conditions}
    uenc = model.encode_condition(cond, drop)
    sched.set_timesteps(model.cfg.num_inference_steps)
    x = noise.clone()
    with torch.no_grad():
        for i, t in enumerate(sched.timesteps):
            c = model.denoise(x, t.expand(B), enc)
            out = guided(c, model.denoise(x, t.expand(B), uenc), scale) if i in guide_at else c
            x = sched.step(out, t, x).prev_sample
    return x


@pytest.mark.parametrize("spacing", ["linspace", "leading"])
def test_guidance_interval_guides_only_the_steps_inside_it(spacing):
    """guidance_interval picks steps by noise level t / (T - 1): (0.75, 1) is the first step of
    linspace's [99, 74, 50, 25, 0] (and of leading's [80, 60, ..]); (0, 1) is every step (the paper);
    an interval no step falls in is the conditional model; fast and eager paths agree."""
    cfg = tiny_cfg(timestep_spacing=spacing, guidance_interval=(0.0, 1.0))
    model = SpecialistModel(cfg).eval()
    randomize(model)
    sched = make_scheduler(cfg)
    cond = make_cond()
    noise = torch.randn(2, 6, 3, generator=torch.Generator().manual_seed(1))
    sched.set_timesteps(cfg.num_inference_steps)
    assert diffusion.guided_steps(cfg, sched.timesteps) == [True] * 5  # the paper's: every step
    every = sample(model, sched, cond, guidance_scale=3.0, noise=noise, inference="eager")
    torch.testing.assert_close(every, _manual_guided_loop(model, sched, cond, noise, 3.0, range(5)), rtol=0, atol=1e-4)
    model.cfg.guidance_interval = (0.75, 1.0)
    assert diffusion.guided_steps(cfg, sched.timesteps) == [True, False, False, False, False]
    first = sample(model, sched, cond, guidance_scale=3.0, noise=noise, inference="eager")
    torch.testing.assert_close(first, _manual_guided_loop(model, sched, cond, noise, 3.0, [0]), rtol=0, atol=1e-4)
    fast = sample(model, sched, cond, guidance_scale=3.0, noise=noise, inference="fast")
    torch.testing.assert_close(fast, first, rtol=0, atol=1e-4)
    unguided = sample(model, sched, cond, guidance_scale=1.0, noise=noise, inference="eager")
    assert (first - every).abs().max() > 1e-3 and (first - unguided).abs().max() > 1e-4
    model.cfg.guidance_interval = (0.3, 0.45)  # between 0.253 and 0.505 (linspace), 0.202 and 0.404 (leading)
    if spacing == "leading":
        model.cfg.guidance_interval = (0.45, 0.55)
    assert not any(diffusion.guided_steps(cfg, sched.timesteps))
    none = sample(model, sched, cond, guidance_scale=3.0, noise=noise, inference="fast")
    torch.testing.assert_close(none, unguided, rtol=0, atol=1e-4)


@pytest.mark.parametrize("spacing", ["linspace", "trailing", "leading"])
def test_default_guidance_interval_guides_the_first_step_only(spacing):
    """The default (0.8, 1) guides the first of the paper's 5 steps with every spacing (linspace
    [99, 74, ..], trailing [99, 79, ..], leading [80, 60, ..]); the paper preset every step."""
    cfg = tiny_cfg(timestep_spacing=spacing)
    assert cfg.guidance_interval == (0.8, 1.0)
    sched = make_scheduler(cfg)
    sched.set_timesteps(cfg.num_inference_steps)
    assert diffusion.guided_steps(cfg, sched.timesteps) == [True, False, False, False, False]
    sched.set_timesteps(10)  # more steps: those at the same noise levels
    guided = diffusion.guided_steps(cfg, sched.timesteps)
    assert guided[0] and not any(guided[3:])
    assert paper().guidance_interval == (0.0, 1.0)
    assert paper(guidance_interval=(0.8, 1.0)).guidance_interval == (0.8, 1.0)


def test_guidance_interval_is_validated_and_saved():
    for bad in [(0.5, 0.2), (-0.1, 1.0), (0.0, 1.5), (0.0,), (0.0, float("nan")), (True, 1.0), "0,1"]:
        with pytest.raises(ValueError, match=r"guidance_interval must be two numbers \(low, high\) with 0 <= low"):
            tiny_cfg(guidance_interval=bad)
    cfg = tiny_cfg(guidance_interval=[0.9, 1.0])  # a list, as JSON stores it
    assert cfg.guidance_interval == (0.9, 1.0)
    d = cfg.to_dict()
    assert d["guidance_interval"] == [0.9, 1.0]
    assert SpecialistConfig.from_dict(d).guidance_interval == (0.9, 1.0)
    del d["guidance_interval"]  # a config saved before the field: every step, as it was sampled
    assert saved(d).guidance_interval == (0.0, 1.0)
    assert paper().guidance_interval == (0.0, 1.0)


@pytest.mark.parametrize("spacing", ["linspace", "trailing", "leading"])
def test_scheduler_round_trip_and_exact_predictor(spacing):
    """With a perfect clean-sample predictor, 5 DDIM steps recover the sample from pure noise."""
    cfg = tiny_cfg(timestep_spacing=spacing)
    sched = make_scheduler(cfg)
    assert sched.config.num_train_timesteps == 100 and sched.config.prediction_type == "sample"
    x0 = torch.rand(4, 6, 3) * 2 - 1
    noise = torch.randn_like(x0)
    t = torch.full((4,), 99)
    xt = sched.add_noise(x0, noise, t)
    ab = sched.alphas_cumprod[99]
    torch.testing.assert_close(xt, ab.sqrt() * x0 + (1 - ab).sqrt() * noise)
    sched.set_timesteps(5)
    assert len(sched.timesteps) == 5
    x = noise
    for step_t in sched.timesteps:
        x = sched.step(x0, step_t, x).prev_sample
    torch.testing.assert_close(x, x0, rtol=0, atol=1e-4)


@pytest.mark.slow
def test_training_reduces_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    cfg = tiny_cfg()
    model = SpecialistModel(cfg)
    sched = make_scheduler(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    cond = make_cond(B=8, seed=3)
    actions = torch.rand(8, 6, 3) * 2 - 1
    def eval_loss():
        with torch.no_grad():
            return training_loss(model, cfg, sched, actions, cond, generator=torch.Generator().manual_seed(123)).item()

    before = eval_loss()
    g = torch.Generator().manual_seed(0)
    for _ in range(200):
        loss = training_loss(model, cfg, sched, actions, cond, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert eval_loss() < 0.7 * before


def test_channels_follow_the_sensor_config():
    sensors = [SensorConfig(name="observation.images.depth", channels=1, image_size=16, patch_size=8, layers=1, heads=2, width=32)]
    model = SpecialistModel(tiny_cfg(sensors=sensors))
    cond = make_cond()
    cond.images = {"observation.images.depth": torch.rand(2, 1, 16, 16)}
    assert model(torch.randn(2, 6, 3), torch.tensor([1, 2]), cond).shape == (2, 6, 3)
    cond.images = {"observation.images.depth": torch.rand(2, 3, 16, 16)}
    with pytest.raises(ValueError, match="expected 1 channels"):
        model(torch.randn(2, 6, 3), torch.tensor([1, 2]), cond)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="encoder"):
        SensorConfig(name="x", encoder="resnet").validate()
    with pytest.raises(ValueError, match="multiple of patch_size"):
        SensorConfig(name="x", image_size=100, patch_size=16).validate()
    with pytest.raises(ValueError, match="guided_conditions"):
        tiny_cfg(guided_conditions=("colour",)).validate()
    with pytest.raises(ValueError, match="unknown fields"):
        SpecialistConfig.from_dict({"layerz": 3})
    cfg = cpu(["observation.images.a", "observation.images.b"])
    assert SpecialistConfig.from_dict(cfg.to_dict()) == cfg


def test_temporal_aggregation_weights_oldest_most():
    agg = TemporalAggregator(chunk_size=3, m=0.1)
    agg.add(np.array([[0.0], [1.0], [2.0]]))
    assert agg.pop()[0] == 0.0
    agg.add(np.array([[10.0], [11.0], [12.0]]))
    w = np.exp(-0.1 * np.arange(2))
    np.testing.assert_allclose(agg.pop()[0], (w[0] * 1.0 + w[1] * 10.0) / w.sum())
    agg.add(np.array([[20.0], [21.0], [22.0]]))
    w = np.exp(-0.1 * np.arange(3))
    np.testing.assert_allclose(agg.pop()[0], (w @ np.array([2.0, 11.0, 20.0])) / w.sum())
    agg.add(np.array([[30.0], [31.0], [32.0]]))  # the first chunk no longer covers this step
    np.testing.assert_allclose(agg.pop()[0], (w @ np.array([12.0, 21.0, 30.0])) / w.sum())


def test_shifted_window_on_a_hand_made_sequence():
    gen = torch.arange(8, dtype=torch.float32).view(1, 8, 1)  # action j is meant for tick t_g + j
    acts, mask = shifted_window(gen, age=0, chunk_size=4)
    assert acts[0, :, 0].tolist() == [0, 1, 2, 3] and mask.all()
    acts, mask = shifted_window(gen, age=3, chunk_size=4)
    assert acts[0, :, 0].tolist() == [3, 4, 5, 6] and mask.all()
    acts, mask = shifted_window(gen, age=6, chunk_size=4)  # only k_g - age = 2 left
    assert acts[0, :, 0].tolist() == [6, 7, 0, 0] and mask[0].tolist() == [True, True, False, False]
    acts, mask = shifted_window(gen, age=8, chunk_size=4)
    assert not mask.any()
    with pytest.raises(ValueError):
        shifted_window(gen, age=-1, chunk_size=4)


# --- the scheduler seam -------------------------------------------------------------------------
@pytest.mark.parametrize("name,cls", [("DDPM", DDPMScheduler), ("DPMSolverMultistep", DPMSolverMultistepScheduler)])
def test_swapped_scheduler_samples_eagerly_with_one_warning(name, cls, monkeypatch):
    monkeypatch.setattr(diffusion, "_warned", set())
    cfg = tiny_cfg(noise_scheduler_type=name)
    model = SpecialistModel(cfg).eval()
    randomize(model, seed=1)
    sched = make_scheduler(cfg)
    assert type(sched) is cls and sched.config.num_train_timesteps == 100
    assert sched.config.prediction_type == "sample" and sched.config.beta_schedule == "squaredcos_cap_v2"
    cond = make_cond()
    with pytest.warns(UserWarning, match=f"{cls.__name__}.*only .*DDIMScheduler"):
        a = sample(model, sched, cond, generator=torch.Generator().manual_seed(0), inference="auto")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        b = sample(model, sched, cond, generator=torch.Generator().manual_seed(0))
        c = sample(model, sched, cond, generator=torch.Generator().manual_seed(0), inference="eager")
    assert not [w for w in caught if "specialist sampling" in str(w.message)]  # once per reason, not per step
    assert a.shape == (2, 6, 3) and torch.isfinite(a).all()
    assert torch.equal(a, b) and torch.equal(a, c)  # "auto" ran the eager path
    with pytest.raises(ValueError, match=f"inference='fast'.*{cls.__name__}"):
        sample(model, sched, cond, inference="fast")
    loss = training_loss(model, cfg, sched, torch.rand(2, 6, 3) * 2 - 1, cond)  # after set_timesteps too
    assert torch.isfinite(loss)


def test_any_diffusers_scheduler_class_name_works():
    for name, cls in (("EulerDiscrete", EulerDiscreteScheduler), ("DDIMScheduler", NextStepDDIM)):
        cfg = tiny_cfg(noise_scheduler_type=name)
        sched = make_scheduler(cfg)
        assert type(sched) is cls
    assert issubclass(NextStepDDIM, DDIMScheduler)
    # a sigma-space scheduler: training sees the same variance-preserving sample as DDIM's
    cfg = tiny_cfg(noise_scheduler_type="EulerDiscrete")
    euler, ddim = make_scheduler(cfg), make_scheduler(tiny_cfg())
    x0, eps, t = torch.rand(3, 6, 3), torch.randn(3, 6, 3), torch.tensor([0, 50, 99])
    torch.testing.assert_close(diffusion.add_noise(euler, x0, eps, t), ddim.add_noise(x0, eps, t))
    model = SpecialistModel(cfg).eval()
    randomize(model)
    out = sample(model, euler, make_cond(), generator=torch.Generator().manual_seed(0), inference="eager")
    assert torch.isfinite(out).all()


def test_unknown_noise_scheduler_type_is_a_config_error():
    with pytest.raises(ValueError, match="noise_scheduler_type 'Foo' is not a diffusers scheduler"):
        tiny_cfg(noise_scheduler_type="Foo")
    with pytest.raises(ValueError, match="noise_scheduler_type 'FlowMatchEulerDiscrete'.*not a DDPM-style"):
        tiny_cfg(noise_scheduler_type="FlowMatchEulerDiscrete")
    d = tiny_cfg().to_dict()
    with pytest.raises(ValueError, match="noise_scheduler_type"):
        SpecialistConfig.from_dict({**d, "noise_scheduler_type": "DDIMM"})


def test_old_config_without_scheduler_type_loads_as_ddim():
    d = cpu(["observation.images.a"]).to_dict()
    assert d["noise_scheduler_type"] == "DDIM"
    del d["noise_scheduler_type"], d["timestep_spacing"]  # a checkpoint saved before the fields existed
    cfg = saved(d)
    assert cfg.noise_scheduler_type == "DDIM" and cfg == cpu(["observation.images.a"], timestep_spacing="leading")
    sched = make_scheduler(cfg)
    # exactly the scheduler built before the seam existed (timestep spacing included)
    before = DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", prediction_type="sample",
                           clip_sample=True, clip_sample_range=1.0, set_alpha_to_one=True, steps_offset=0)
    values = lambda c: {k: v for k, v in c.items() if k != "_use_default_values"}  # noqa: E731 (which were passed)
    assert type(sched) is NextStepDDIM and values(sched.config) == values(before.config)
    assert sched.config.timestep_spacing == "leading"
    sched.set_timesteps(5)
    before.set_timesteps(5)
    assert torch.equal(sched.timesteps, before.timesteps)
    with pytest.raises(ValueError, match=r"unknown fields \['colour', 'layerz'\]"):
        SpecialistConfig.from_dict({**d, "layerz": 3, "colour": 1})
    bad = dict(d, sensors=[dict(d["sensors"][0], widht=3)])
    with pytest.raises(ValueError, match=r"sensor config: unknown fields \['widht'\]"):
        SpecialistConfig.from_dict(bad)


# --- config validation ----------------------------------------------------------------------
@pytest.mark.parametrize(
    "kw,field",
    [(dict(layers=0), "layers"), (dict(chunk_size=2.5), "chunk_size"), (dict(heads=3), "width"),
     (dict(num_inference_steps=101), "num_inference_steps"), (dict(prediction_type="x0"), "prediction_type"),
     (dict(proprio_drop_prob=1.5), "proprio_drop_prob"), (dict(dropout=-0.1), "dropout"),
     (dict(uncond_prob=1.0), "uncond_prob"), (dict(uncond_prob="0.1"), "uncond_prob"),
     (dict(uncond_stale_prob=1.5), "uncond_stale_prob"), (dict(uncond_stale_prob=-0.1), "uncond_stale_prob"),
     (dict(timestep_spacing="uniform"), "timestep_spacing"),
     (dict(guidance_scale=-1.0), "guidance_scale"), (dict(beta_schedule="cosine"), "beta_schedule"),
     (dict(use_proprio="yes"), "use_proprio"), (dict(aggregation_m=-0.1), "aggregation_m"),
     (dict(guided_conditions=("proprio", "colour")), "guided_conditions"), (dict(mlp_ratio=0), "mlp_ratio"),
     (dict(sensors=[SensorConfig(name="a"), SensorConfig(name="a")]), "sensors")],
)
def test_specialist_config_errors_name_the_field(kw, field):
    with pytest.raises(ValueError, match=rf"specialist config: {field} must be"):
        SpecialistConfig(**kw)


@pytest.mark.parametrize(
    "kw,field",
    [(dict(name=""), "name"), (dict(patch_size=0), "patch_size"), (dict(channels=0), "channels"),
     (dict(width=100, heads=8, image_size=32, patch_size=8), "width"), (dict(resampler_tokens=0), "resampler_tokens"),
     (dict(encoder="hf"), "pretrained_path"), (dict(mlp_ratio=float("nan")), "mlp_ratio")],
)
def test_sensor_config_errors_name_the_field(kw, field):
    with pytest.raises(ValueError, match=rf"{field} must be"):
        SensorConfig(**{"name": "x", **kw})


def test_configs_validate_on_construction_and_document_every_field():
    cfg = preset("cpu")
    cfg.layers = -1  # mutated after construction: validate() is still there to call
    with pytest.raises(ValueError, match="layers must be a positive integer, got -1"):
        cfg.validate()
    cfg = preset("paper")
    cfg.sensors[0].image_size = 100
    with pytest.raises(ValueError, match="image_size must be a multiple of patch_size 16"):
        cfg.validate()
    assert SpecialistConfig(guided_conditions=["latents"]).guided_conditions == ("latents",)
    for cls in (SensorConfig, SpecialistConfig):
        args = cls.__doc__.split("Args:")[1]
        for f in dataclasses.fields(cls):
            assert f"\n        {f.name}: " in args, (cls.__name__, f.name)


# --- classifier-free guidance: training drops the branches sampling uses ------------------------
def _drop_fractions(drop: dict[str, torch.Tensor], guided_conditions) -> dict[str, float]:
    guided_all = torch.stack([drop[c] for c in guided_conditions]).all(0)
    none = ~torch.stack(list(drop.values())).any(0)
    return {
        "uncond": guided_all.float().mean().item(),  # the unconditional branch (generalist actions either way)
        "null": (guided_all & drop["generalist_actions"]).float().mean().item(),  # ... of a stale tick
        "cond": none.float().mean().item(),  # the plain conditional branch
        "stale_cond": (~torch.stack([drop[c] for c in guided_conditions]).any(0)
                       & drop["generalist_actions"]).float().mean().item(),
    }


def _expected_fractions(u, s, pp, pl, g) -> dict[str, float]:
    """Exact rates of condition_drops' scheme: uncond u, stale share s, independent pp, pl, g."""
    joint = pp * pl  # both guided conditions dropped by the independent draws alone
    return {
        "uncond": u + (1 - u) * joint,
        "null": u * (s + (1 - s) * g) + (1 - u) * joint * g,
        "cond": (1 - u) * (1 - pp) * (1 - pl) * (1 - g),
        "stale_cond": (1 - u) * (1 - pp) * (1 - pl) * g,
    }


@pytest.mark.parametrize(
    "kw,expected",
    [
        # the defaults: u 0.1, s 0.5, independent proprio 0, latents 0, generalist actions 0.1
        ({}, {"uncond": 0.1, "null": 0.055, "cond": 0.81, "stale_cond": 0.09}),
        # a config saved under the old scheme keeps its independent 0.1 drops, in addition
        (dict(proprio_drop_prob=0.1, latents_drop_prob=0.1),
         {"uncond": 0.109, "null": 0.0559, "cond": 0.6561, "stale_cond": 0.0729}),
    ],
)
def test_condition_drops_train_both_unconditional_branches(kw, expected):
    cfg = tiny_cfg(**kw)
    assert _expected_fractions(cfg.uncond_prob, cfg.uncond_stale_prob, cfg.proprio_drop_prob, cfg.latents_drop_prob,
                               cfg.generalist_actions_drop_prob) == pytest.approx(expected, abs=1e-12)
    B = 20_000
    drop = condition_drops(cfg, B, torch.Generator().manual_seed(0), "cpu")
    assert set(drop) == {"proprio", "latents", "generalist_actions"}
    assert all(v.shape == (B,) and v.dtype == torch.bool for v in drop.values())
    got = _drop_fractions(drop, cfg.guided_conditions)
    for k in expected:
        assert abs(got[k] - expected[k]) < 0.01, (k, got[k], expected[k])
    # the unconditional rows are exactly the branch sampling evaluates
    ref = guidance_drop(cfg, 1, "cpu")
    assert set(ref) == set(cfg.guided_conditions)
    # deterministic given the generator
    again = condition_drops(cfg, B, torch.Generator().manual_seed(0), "cpu")
    assert all(torch.equal(drop[c], again[c]) for c in drop)


def test_condition_drops_follow_guided_conditions_and_probabilities():
    B, g = 20_000, lambda: torch.Generator().manual_seed(1)  # noqa: E731
    cfg = tiny_cfg(guided_conditions=("latents",), uncond_prob=0.3, uncond_stale_prob=1.0,
                   generalist_actions_drop_prob=0.0)
    drop = condition_drops(cfg, B, g())
    assert not drop["proprio"].any()  # not guided, no independent drop
    assert torch.equal(drop["generalist_actions"], drop["latents"])  # every unconditional sample is stale
    assert abs(drop["latents"].float().mean().item() - 0.3) < 0.01
    off = condition_drops(tiny_cfg(uncond_prob=0.0, generalist_actions_drop_prob=0.0), B, g())
    assert not any(v.any() for v in off.values())
    every = condition_drops(tiny_cfg(guided_conditions=("proprio", "latents", "generalist_actions"),
                                     uncond_stale_prob=0.0, generalist_actions_drop_prob=0.0), B, g())
    assert torch.equal(every["proprio"], every["latents"]) and torch.equal(every["proprio"], every["generalist_actions"])


class _RecordingModel(torch.nn.Module):
    """Stands in for the SpecialistModel: records the drops `training_loss` passes."""

    def forward(self, noisy, t, cond, drop):
        self.drop = drop
        return torch.zeros_like(noisy)


def test_training_loss_drops_guided_conditions_together():
    cfg, B = tiny_cfg(), 20_000
    model, sched = _RecordingModel(), make_scheduler(tiny_cfg())
    training_loss(model, cfg, sched, torch.zeros(B, 6, 3), make_cond(), generator=torch.Generator().manual_seed(0))
    got = _drop_fractions(model.drop, cfg.guided_conditions)
    expected = _expected_fractions(0.1, 0.5, 0.0, 0.0, 0.1)  # 0.1, 0.055, 0.81, 0.09
    for k in expected:
        assert abs(got[k] - expected[k]) < 0.01, (k, got[k], expected[k])
    # the drops are condition_drops' own, drawn after the noise and the time steps
    g = torch.Generator().manual_seed(0)
    torch.randn(B, 6, 3, generator=g)
    torch.randint(0, 100, (B,), generator=g)
    ref = condition_drops(cfg, B, g)
    assert all(torch.equal(model.drop[c], ref[c]) for c in ref)


def test_old_config_dict_keeps_its_drop_probs_and_gets_the_uncond_defaults():
    d = tiny_cfg().to_dict()
    for k in ("uncond_prob", "uncond_stale_prob", "timestep_spacing"):
        del d[k]  # saved before those fields existed, with the old independent 0.1 drops
    d.update(proprio_drop_prob=0.1, latents_drop_prob=0.1)
    cfg = saved(d)
    assert (cfg.proprio_drop_prob, cfg.latents_drop_prob, cfg.generalist_actions_drop_prob) == (0.1, 0.1, 0.1)
    assert (cfg.uncond_prob, cfg.uncond_stale_prob) == (0.1, 0.5)
    assert SpecialistConfig.from_dict(cfg.to_dict()) == cfg


# --- DDIM timestep spacing ------------------------------------------------------------------------
def _timesteps(cfg: SpecialistConfig, steps: int = 5) -> list[int]:
    sched = make_scheduler(cfg)
    sched.set_timesteps(steps)
    return sched.timesteps.tolist()


def test_new_configs_sample_from_the_last_training_step_down_to_zero():
    cfg = tiny_cfg()
    assert cfg.timestep_spacing == "linspace" and paper().timestep_spacing == "linspace"
    sched = make_scheduler(cfg)
    assert sched.config.timestep_spacing == "linspace"
    assert _timesteps(cfg) == [99, 74, 50, 25, 0]
    assert _timesteps(tiny_cfg(timestep_spacing="leading")) == [80, 60, 40, 20, 0]
    assert _timesteps(tiny_cfg(timestep_spacing="trailing")) == [99, 79, 59, 39, 19]
    # the round trip keeps the spacing; only a dict without the field is an old checkpoint
    assert SpecialistConfig.from_dict(cfg.to_dict()).timestep_spacing == "linspace"
    trailing = tiny_cfg(timestep_spacing="trailing")  # saved while trailing was the default
    assert SpecialistConfig.from_dict(trailing.to_dict()).timestep_spacing == "trailing"
    # schedulers that take the option get it too
    assert make_scheduler(tiny_cfg(noise_scheduler_type="DDPM")).config.timestep_spacing == "linspace"


def test_old_config_without_timestep_spacing_samples_as_before():
    d = tiny_cfg().to_dict()
    del d["timestep_spacing"]
    cfg = saved(d)
    assert cfg.timestep_spacing == "leading" and _timesteps(cfg) == [80, 60, 40, 20, 0]
    assert cfg == tiny_cfg(timestep_spacing="leading")
    # other schedulers keep their own former default (DPM-Solver's is "linspace")
    d["noise_scheduler_type"] = "DPMSolverMultistep"
    assert saved(d).timestep_spacing == "linspace"
    d["noise_scheduler_type"] = "DDPM"
    assert saved(d).timestep_spacing == "leading"
    # a current-format file is read as written: no migration touches it
    assert saved({**tiny_cfg().to_dict()}).timestep_spacing == "linspace"


@pytest.mark.parametrize("generalist", [False, True])
def test_unguided_steps_run_the_conditional_rows_alone(generalist, monkeypatch):
    """Outside the guidance interval a step runs the conditional branch's B rows, not 2B of which
    half are thrown away: the default interval runs [2B, B, B, B, B] rows (eager and fast), and
    the fast denoiser's conditional rows alone equal those of the stacked call."""
    from robodual.specialist import inference as fast_impl
    from robodual.specialist.guidance import encode_branches

    kw = dict(use_generalist_actions=True, guided_conditions=("proprio", "latents", "generalist_actions")) if generalist else {}
    cfg = tiny_cfg(timestep_spacing="linspace", **kw)
    model = SpecialistModel(cfg).eval()
    randomize(model)
    sched = make_scheduler(cfg)
    cond = make_cond()
    if generalist:
        g = torch.Generator().manual_seed(3)
        cond.generalist_actions = torch.randn(2, 6, 3, generator=g)
        cond.generalist_actions_mask = torch.tensor([[True] * 6, [True] * 3 + [False] * 3])
    noise = torch.randn(2, 6, 3, generator=torch.Generator().manual_seed(1))

    rows: list[int] = []
    denoise, call = model.denoise, fast_impl.FastDenoiser.__call__
    monkeypatch.setattr(model, "denoise", lambda x, t, enc: rows.append(x.shape[0]) or denoise(x, t, enc))
    monkeypatch.setattr(fast_impl.FastDenoiser, "__call__",
                        lambda self, i, x, branches=None: (lambda out: rows.append(out.shape[0]) or out)(
                            call(self, i, x, branches)))
    outs = {}
    for path in ("eager", "fast"):
        for scale, interval, want in [(3.0, (0.8, 1.0), [4, 2, 2, 2, 2]), (3.0, (0.0, 1.0), [4] * 5),
                                      (1.0, (0.8, 1.0), [2] * 5)]:
            model.cfg.guidance_interval = interval
            rows.clear()
            outs[path, scale, interval] = sample(model, sched, cond, guidance_scale=scale, noise=noise, inference=path)
            assert rows == want, (path, scale, interval)
    model.cfg.guidance_interval = (0.8, 1.0)
    first = outs["eager", 3.0, (0.8, 1.0)]
    torch.testing.assert_close(first, _manual_guided_loop(model, sched, cond, noise, 3.0, [0]), rtol=0, atol=1e-4)
    torch.testing.assert_close(outs["fast", 3.0, (0.8, 1.0)], first, rtol=0, atol=1e-4)

    with torch.no_grad():
        enc, use_cfg = encode_branches(model, cond, 3.0, fast=True)
        ts = torch.tensor([99, 74, 50, 25, 0])
        den = fast_impl.FastDenoiser(model, enc, ts, 2)
        for i in range(5):
            both, alone = call(den, i, noise), call(den, i, noise, 1)
            assert both.shape[0] == 4 and alone.shape[0] == 2
            torch.testing.assert_close(alone, both[:2], rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(alone, denoise(noise, ts[i].expand(2), enc.head(2)), rtol=1e-4, atol=1e-5)
        with pytest.raises(ValueError, match="branches must be 1 to 2"):
            call(den, 0, noise, 3)


@pytest.mark.parametrize("how", ["cross_attention", "film", "in_context"])
def test_each_latent_conditioning_method_reads_the_valid_latents_only(how):
    """The paper's conditioning-method ablation: the latents condition the DiT through
    cross-attention (the paper's), FiLM on the adaLN condition, or in-context self-attention
    keys. Each is read (other latents, other output), masked tokens are not, a dropped latent
    condition (guidance) is its null, and only cross-attention runs on the fast path."""
    cfg = tiny_cfg(latent_conditioning=how)
    model = SpecialistModel(cfg).eval()
    randomize(model, seed=3)
    cond = make_cond()
    noisy, t = torch.randn(2, 6, 3, generator=torch.Generator().manual_seed(1)), torch.tensor([50, 50])
    with torch.no_grad():
        base = model(noisy, t, cond)
        other = dataclasses.replace(cond, latents=cond.latents + 1.0)
        assert (model(noisy, t, other) - base).abs().max() > 1e-3  # the latents are read
        masked = cond.latents.clone()
        masked[0, -2:] = 100.0  # row 0's last two tokens are padding
        out = model(noisy, t, dataclasses.replace(cond, latents=masked))
        torch.testing.assert_close(out[0], base[0], rtol=1e-5, atol=1e-5)
        dropped = model(noisy, t, cond, drop={"latents": torch.tensor([True, True])})
        also = model(noisy, t, other, drop={"latents": torch.tensor([True, True])})
        torch.testing.assert_close(dropped, also, rtol=1e-5, atol=1e-5)  # dropped: whatever the latents were
    assert (inference.supports(model, make_scheduler(cfg)) is None) == (how == "cross_attention")
    out = sample(model, make_scheduler(cfg), cond, generator=torch.Generator().manual_seed(0))
    assert out.shape == (2, 6, 3) and torch.isfinite(out).all()
    loss = training_loss(model, cfg, make_scheduler(cfg), torch.rand(2, 6, 3) * 2 - 1, cond)
    loss.backward()
    name = {"cross_attention": "blocks.0.cross_attn.kv", "film": "latent_film.1", "in_context": "blocks.0.self_attn.qkv"}[how]
    assert dict(model.named_parameters())[name + ".weight"].grad.abs().sum() > 0
    with pytest.raises(ValueError, match="latent_conditioning must be one of"):
        tiny_cfg(latent_conditioning="concat")
