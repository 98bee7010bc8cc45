"""Dual-system conditioning and training: the latency offset, the shifted window, training from
the cache or on the fly, the dual checkpoint, and the simulated / blocking runtimes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from dual_fixtures import K_G, SPEC_TINY
from helpers import CAM

from robodual.data.sampler import ChunkSampler
from robodual.policies.base import from_pretrained
from robodual.policies.conditioning import latency_pairs, latency_pairs_generalist_first, shifted_window
from robodual.policies.dual_policy import DualPolicy
from robodual.runtime import StaleGeneralistError, make_runtime
from robodual.training.config import SpecialistTrainConfig
from robodual.training.train_specialist import train_specialist


def obs(seed=0):
    rng = np.random.default_rng(seed)
    return {CAM: rng.integers(0, 256, (16, 16, 3), dtype=np.uint8), "observation.state": rng.normal(size=4).astype(np.float32)}


# --- the latency-aware pairing on a hand-made sequence ------------------------------------------
def test_latency_offset_pairs_the_right_generalist_actions_with_the_target():
    """A 'perfect' generalist at frame t outputs the true actions t .. t+k_g-1. After the offset tau
    the window's unmasked steps must be exactly the specialist's targets t+tau .. (no off-by-one)."""
    k_g, k_s, length = 5, 3, 9
    acts = np.arange(2 * length, dtype=np.float32).reshape(2 * length, 1) * 10  # action i = 10 i
    cols = {CAM: np.zeros((2 * length, 1)), "observation.state": np.zeros((2 * length, 1), np.float32),
            "action": acts, "episode_index": np.repeat([0, 1], length), "task_index": np.zeros(2 * length)}
    sampler = ChunkSampler(cols, image_keys=[CAM], chunk_size=k_s)
    rng = np.random.default_rng(0)
    s = np.arange(2 * length)
    for _ in range(20):
        t, tau = latency_pairs(s, sampler.episode_start, k_g, rng)
        assert tau.min() >= 0 and tau.max() <= k_g and np.array_equal(t + tau, s)
        assert np.all(t >= sampler.episode_start[s]) and np.all(t + tau < sampler.episode_end[t])  # one episode
        end = sampler.episode_end[t]
        gen = np.stack([acts[np.minimum(ti + np.arange(k_g), e - 1)] for ti, e in zip(t, end)])
        window, mask = shifted_window(torch.from_numpy(gen), torch.from_numpy(tau), k_s)
        target = sampler.gather(t + tau)
        both = mask.numpy() & target["action_mask"] & (t[:, None] + np.arange(k_g)[None, :k_s] < end[:, None])
        np.testing.assert_array_equal(window.numpy()[both], target["actions"][both])
        # the consumed part is exactly tau steps: k_g - tau generalist actions remain
        np.testing.assert_array_equal(mask.numpy().sum(1), np.clip(k_g - tau, 0, k_s))
    tau_seen = np.concatenate([latency_pairs(s, sampler.episode_start, k_g, rng)[1] for _ in range(50)])
    assert set(tau_seen) == set(range(k_g + 1))  # tau in [0, k_g], both ends included


def test_latency_pairs_train_every_frame_equally_and_tau_is_independent_of_position():
    """The specialist's frame is drawn uniformly; tau does not depend on where in the episode it is
    (except the clip at an episode's first k_g frames, which cannot reach back further)."""
    length, k_g, n = 30, 8, 300_000
    episode_start = np.repeat([0, length], length)
    rng = np.random.default_rng(0)
    s = rng.integers(0, 2 * length, size=n)  # what train_specialist draws
    t, tau = latency_pairs(s, episode_start, k_g, rng)
    hist = np.bincount(s, minlength=2 * length) / (n / (2 * length))
    assert np.abs(hist - 1).max() < 0.05  # every frame within 5% of uniform (first and last alike)
    pos = s - episode_start[s]
    late = pos >= k_g  # frames that tau can reach back from in full
    for p in range(k_g, length):  # tau's distribution is the same at every such position ...
        counts = np.bincount(tau[pos == p], minlength=k_g + 1) / max(1, (pos == p).sum())
        assert np.abs(counts - 1 / (k_g + 1)).max() < 0.03, p
    assert abs(np.corrcoef(pos[late], tau[late])[0, 1]) < 0.01  # ... and uncorrelated with it
    assert np.all(tau[~late] <= pos[~late])  # near the start it is clipped, never past the episode


def test_the_generalist_first_ablation_pairing_reproduces_the_released_codes_skew():
    """latency_pairing="generalist" (the ablation arm): t uniform, s = t + tau clipped at the
    episode's end. Its specialist frames are skewed (first ~1/(k_g+1), last ~1 + k_g/2 times
    uniform: 0.11 and 5 times at k_g 8), the pairs stay in one episode, and t = s - tau."""
    length, k_g, n = 30, 8, 300_000
    episode_end = np.repeat([length, 2 * length], length)
    episode_start = episode_end - length
    rng = np.random.default_rng(0)
    t = rng.integers(0, 2 * length, size=n)
    s, tau = latency_pairs_generalist_first(t, episode_end, k_g, rng)
    assert np.array_equal(s - tau, t) and tau.min() >= 0 and tau.max() <= k_g
    assert np.all(s < episode_end[t]) and np.all(s >= episode_start[t])
    hist = np.bincount(s, minlength=2 * length) / (n / (2 * length))
    assert abs(hist[0] - 1 / (k_g + 1)) < 0.03 and abs(hist[length - 1] - (1 + k_g / 2)) < 0.2
    # the default pairing on the same draws is uniform over the specialist's frames
    s2, tau2 = t, latency_pairs(t, episode_start, k_g, rng)[1]
    assert np.abs(np.bincount(s2, minlength=2 * length) / (n / (2 * length)) - 1).max() < 0.05


def test_a_dual_specialist_trains_with_the_generalist_first_pairing(dual, tmp_path):
    run = tmp_path / "run"
    train_specialist(SpecialistTrainConfig(dataset=str(dual["dataset"]), out=str(run), steps=2, batch_size=4,
                                           save_every=2, logger="none", random_shift=0, overrides=dict(SPEC_TINY),
                                           generalist=str(dual["generalist_run"]), cache=str(dual["cache"]),
                                           latency_pairing="generalist"), progress=False)
    saved = json.loads((run / "train_config.json").read_text())
    assert saved["latency_pairing"] == "generalist"
    assert isinstance(from_pretrained(run), DualPolicy)


# --- noise on the generalist's actions (training only) ------------------------------------------
def test_generalist_action_noise_is_gaussian_snapped_to_bin_centres_and_off_at_zero():
    from robodual.generalist.action_tokenizer import ActionTokenizer
    from robodual.training.augment import perturb_generalist_actions

    tok = ActionTokenizer(300, 256)
    clean = tok.discretize(torch.rand(4000, 8, 4) * 1.2 - 0.6)  # bin centres well inside [-1, 1]
    g = torch.Generator().manual_seed(0)
    state = g.get_state()
    assert perturb_generalist_actions(clean, 0.0, tok, g) is clean and torch.equal(g.get_state(), state)
    out = perturb_generalist_actions(clean, 0.1, tok, torch.Generator().manual_seed(1))
    assert torch.equal(out, perturb_generalist_actions(clean, 0.1, tok, torch.Generator().manual_seed(1)))
    assert torch.equal(tok.discretize(out), out)  # every entry is a centre the generalist can emit
    delta = out - clean
    assert abs(float(delta.std()) - (0.1 ** 2 + (2 / 256) ** 2 / 12) ** 0.5) < 0.003  # the std asked for
    assert abs(float(delta.mean())) < 0.002 and float((delta == 0).float().mean()) < 0.05
    edge = perturb_generalist_actions(torch.full((1000, 1, 1), tok.centers[-1].item()), 0.5, tok,
                                      torch.Generator().manual_seed(2))
    assert float(edge.max()) <= 1.0 and float(edge.min()) >= -1.0  # clipped to the range, as bins are


def test_dual_training_batches_carry_the_noisy_generalist_chunk_and_nothing_else_changes(dual):
    from robodual.training.train_specialist import build_task

    def batch(noise):
        tc = SpecialistTrainConfig(dataset=str(dual["dataset"]), out="unused", steps=1, batch_size=64,
                                   logger="none", random_shift=0, overrides=dict(SPEC_TINY),
                                   generalist=str(dual["generalist_run"]), cache=str(dual["cache"]),
                                   generalist_action_noise=noise)
        return build_task(tc, torch.device("cpu")).make_batch(np.random.default_rng(0),
                                                              torch.Generator().manual_seed(0))

    clean = batch(0.0)
    noisy = batch(0.3)
    for k in ("state", "actions", "action_mask", "age"):
        assert torch.equal(clean[k], noisy[k]), k  # the same frames, offsets and targets
    a, b = clean["generalist"].actions, noisy["generalist"].actions
    assert torch.equal(clean["generalist"].latents, noisy["generalist"].latents)
    assert float((a != b).float().mean()) > 0.9  # (almost) every entry moved ...
    assert 0.15 < float((b - a).std()) < 0.35  # ... by about the std asked for (less where clipped)
    from robodual.generalist.action_tokenizer import ActionTokenizer

    assert torch.equal(ActionTokenizer(300, 256).discretize(b), b)  # still bin centres


def test_generalist_action_noise_is_validated_by_name(dual, tmp_path):
    base = dict(dataset=str(dual["dataset"]), out=str(tmp_path / "r"))
    for bad in (-0.1, float("nan"), float("inf"), True, "0.1"):
        with pytest.raises(ValueError, match="generalist_action_noise must be a finite number >= 0"):
            SpecialistTrainConfig(**base, generalist=str(dual["generalist_run"]), generalist_action_noise=bad)
    with pytest.raises(ValueError, match="generalist_action_noise must be 0 without a generalist"):
        SpecialistTrainConfig(**base, generalist_action_noise=0.1)


def test_batched_window_matches_the_scalar_one():
    gen = torch.randn(4, 6, 2)
    ages = torch.tensor([0, 2, 5, 9])
    w, m = shifted_window(gen, ages, 4)
    for i, a in enumerate(ages.tolist()):
        ws, ms = shifted_window(gen[i : i + 1], a, 4)
        assert torch.equal(w[i], ws[0]) and torch.equal(m[i], ms[0])
    assert not m[3].any() and torch.all(w[3] == 0)


# --- training -----------------------------------------------------------------------------------
def test_dual_checkpoint_loads_as_a_dual_policy(dual):
    cfg = json.loads((dual["dual"] / "checkpoints" / "step-0000002" / "pretrained_model" / "config.json").read_text())
    assert cfg["policy_type"] == "dual" and cfg["latency_max"] == K_G
    p = from_pretrained(dual["dual"])
    assert isinstance(p, DualPolicy) and p.k_g == K_G
    assert p.specialist.config.specialist.latent_dim == p.generalist.latent_dim
    assert "generalist.action" in p.specialist.stats
    p.reset()
    for i in range(4):
        a = p.select_action(obs(i), "push the block")
        assert a.shape == (4,) and np.isfinite(a).all()


def test_cache_and_on_the_fly_train_the_same_model(dual, tmp_path):
    def run(name, cache):
        tc = SpecialistTrainConfig(dataset=str(dual["dataset"]), out=str(tmp_path / name), steps=2, batch_size=4, save_every=2,
                         logger="none", random_shift=0, overrides=dict(SPEC_TINY), generalist=str(dual["generalist_run"]),
                         cache=cache, mixed_precision="no")
        final = train_specialist(tc, progress=False)
        return from_pretrained(final).specialist.model.state_dict()

    a, b = run("cached", str(dual["cache"])), run("fly", None)
    for k in a:  # the cache stores float16 latents: equal up to that rounding
        torch.testing.assert_close(a[k], b[k], atol=2e-3, rtol=1e-2)


def test_wrong_cache_or_generalist_is_refused(dual, tmp_path):
    other = tmp_path / "other_gen"
    import shutil

    shutil.copytree(dual["generalist"], other)
    (other / "model.safetensors").write_bytes((other / "model.safetensors").read_bytes()[:-4] + b"\0\0\0\0")
    tc = SpecialistTrainConfig(dataset=str(dual["dataset"]), out=str(tmp_path / "r"), steps=1, logger="none",
                     overrides=dict(SPEC_TINY), generalist=str(other), cache=str(dual["cache"]))
    with pytest.raises(ValueError, match="another generalist"):
        train_specialist(tc, progress=False)
    assert not (tmp_path / "r").exists()
    with pytest.raises(ValueError, match="cache needs generalist"):
        SpecialistTrainConfig(dataset="d", out="o", cache="c")
    with pytest.raises(ValueError, match="not the one this specialist was trained with"):
        DualPolicy.from_pretrained(dual["dual"], generalist=other)


# --- runtimes on simulated time -----------------------------------------------------------------
def test_sync_runtime_ages_follow_the_blocking_schedule(dual):
    p = from_pretrained(dual["dual"])
    rt = make_runtime(p, "sync", generalist_every=2)
    for i in range(6):
        rt.step(obs(i), "push the block")
    assert [r.age for r in rt.records] == [0, 1, 0, 1, 0, 1]
    assert [r.generalist_tick for r in rt.records] == [0, 0, 2, 2, 4, 4]


def test_simulated_runtime_measures_age_and_drops_stale_actions(dual):
    p = from_pretrained(dual["dual"])
    # 0.12 s per generalist call at 20 Hz: each output lands 3 ticks after its observation.
    rt = make_runtime(p, "simulated", control_hz=20, generalist_latency_s=0.12, staleness_limit=100)
    for i in range(10):
        rt.step(obs(i), "push the block")
    recs = rt.records
    assert recs[0].age == 0  # the episode waits for its first plan
    # tick 0 waits for its output; the next call starts at tick 1 and lands at tick 4, and so on
    assert [r.generalist_tick for r in recs] == [0, 0, 0, 0, 1, 1, 1, 4, 4, 4]
    assert [r.age for r in recs] == [0, 1, 2, 3, 3, 4, 5, 3, 4, 5]
    assert all(r.window == max(0, K_G - r.age) for r in recs)
    assert any(r.window == 0 for r in recs)  # age >= k_g: continued without generalist actions


def test_staleness_limit_raises_a_fault_the_caller_can_handle(dual):
    p = from_pretrained(dual["dual"])
    rt = make_runtime(p, "simulated", control_hz=20, generalist_latency_s=1.0, staleness_limit=5)
    for i in range(6):  # ages 0..5: within the limit
        rt.step(obs(i), "push the block")
    with pytest.raises(StaleGeneralistError, match="6 ticks old .*limit 5.*hold position"):
        rt.step(obs(6), "push the block")
    rt.reset()
    assert rt.step(obs(0), "push the block").shape == (4,)  # a new episode starts cleanly


@pytest.mark.parametrize("switch", ["use_latents", "use_generalist_actions", "use_proprio", "use_sensors"])
def test_each_condition_can_be_switched_off(dual, tmp_path, switch):
    tc = SpecialistTrainConfig(dataset=str(dual["dataset"]), out=str(tmp_path / "r"), steps=1, batch_size=4, save_every=1,
                     logger="none", random_shift=0, overrides={**SPEC_TINY, switch: False},
                     generalist=str(dual["generalist_run"]), cache=str(dual["cache"]))
    p = from_pretrained(train_specialist(tc, progress=False))
    assert getattr(p.specialist.config.specialist, switch) is False
    names = {n.split(".")[0] for n, _ in p.specialist.model.named_parameters()}
    if switch == "use_latents":
        assert not any("latent" in n for n in names)
    p.reset()
    assert np.isfinite(p.select_action(obs(0), "push the block")).all()


# --- what the checkpoint trained on sets what the runtime accepts, and runtime edge cases ---------
def test_the_staleness_limit_defaults_to_what_training_covered(dual):
    p = from_pretrained(dual["dual"])
    trained = p.specialist.config.latency_max
    assert trained == p.k_g  # the default latency_max
    assert make_runtime(p, "sync").staleness_limit == trained
    with pytest.warns(UserWarning, match="beyond what the specialist was trained on"):
        make_runtime(p, "sync", staleness_limit=trained + 1)


def test_a_checkpoint_trained_without_latency_pairs_is_refused_by_default_and_acts_with_a_limit(dual):
    """latency_max = 0 (the no-latency-augmentation ablation): its default staleness limit, 0,
    is below what an asynchronous channel can deliver (1 tick), so every tick but the first would
    hold. The runtime refuses it, naming the flag; with a limit it acts on every tick."""
    from robodual.runtime import StaleGeneralistError

    p = from_pretrained(dual["dual"])
    p.specialist.config.latency_max = 0  # as a checkpoint trained with latency_max = 0 records it
    with pytest.raises(ValueError, match=r"latency_max 0 ticks.*at least 1 tick\(s\) old.*--staleness-limit"):
        make_runtime(p, "simulated", control_hz=20, generalist_latency_s=0.12)
    with pytest.warns(UserWarning, match="beyond what the specialist was trained on"):
        rt = make_runtime(p, "simulated", control_hz=20, generalist_latency_s=0.12, staleness_limit=5)
    held = 0
    for i in range(30):
        try:
            assert np.isfinite(rt.step(obs(i), "push the block")).all()
        except StaleGeneralistError:
            held += 1
    assert held == 0 and max(r.age for r in rt.records) == 5  # 0.12 s at 20 Hz: outputs 3-5 ticks old


def test_switching_the_instruction_drops_old_outputs_and_aggregation(dual):
    p = from_pretrained(dual["dual"])
    rt = make_runtime(p, "simulated", control_hz=20, generalist_latency_s=0.12, staleness_limit=100)
    for i in range(4):
        rt.step(obs(i), "push the block")
    assert not rt.channel.idle  # a call for the old instruction is in flight
    in_flight_tick = rt.channel._pending[1].output.tick
    rt.step(obs(4), "open the drawer")
    # the switch: the old output is gone (the new task waits for its own first plan, as an episode
    # start does), and aggregation started afresh at the new task's first tick
    assert in_flight_tick < 4 and rt.records[-1].generalist_tick == 4 and rt.records[-1].age == 0
    assert len(p.specialist.aggregator._chunks) == 1
    for i in range(5, 12):
        rt.step(obs(i), "open the drawer")
        assert rt.latest.output.tick >= 4  # nothing computed for the old task conditions the new one


def test_after_a_stale_hold_aggregation_restarts_in_step_with_the_ticks(dual):
    p = from_pretrained(dual["dual"])
    rt = make_runtime(p, "simulated", control_hz=20, generalist_latency_s=0.4, staleness_limit=3)
    for i in range(4):
        rt.step(obs(i), "push the block")
    held = 0
    for i in range(4, 10):
        try:
            rt.step(obs(i), "push the block")
        except StaleGeneralistError:
            held += 1
            # nothing the specialist predicted before the hold may be executed after it
            assert not p.specialist.aggregator._chunks and p.specialist.aggregator.step == 0
    assert held > 0


def test_dual_policy_select_action_is_the_blocking_loop_and_a_new_instruction_starts_afresh(dual):
    """DualPolicy.select_action runs the runtime's blocking loop: the generalist every
    `generalist_every` ticks, and a new instruction replans at once and restarts aggregation
    (before, its old output kept conditioning the new task until the next call)."""
    p = from_pretrained(dual["dual"])
    every = p.generalist_every
    ticks = []
    for i in range(every + 1):
        assert np.isfinite(p.select_action(obs(i), "push the block")).all()
        ticks.append(p.last_output.tick)
    assert ticks == [0] * every + [every]  # a new plan every `every` ticks
    p.select_action(obs(every + 1), "open the drawer")
    assert p.last_output.tick == every + 1 and len(p.specialist.aggregator._chunks) == 1
    p.reset()
    assert p.last_output is None
