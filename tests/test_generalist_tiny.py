"""The tiny generalist backend, its training loop and the generalist-only policy."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from helpers import CAM, write_synthetic_dataset
from robodual.data import LeRobotDataset
from robodual.data.sampler import ChunkSampler
from robodual.data.stats import NormStats
from robodual.evaluation.rollout import check_compatible
from robodual.generalist.action_tokenizer import ActionTokenizer
from robodual.generalist.configuration import TinyGeneralistConfig
from robodual.generalist.tiny import BOS_ID, N_SPECIAL, SEP_ID, TinyGeneralist
from robodual.policies import from_pretrained
from robodual.policies.generalist_policy import GeneralistPolicy
from robodual.common.images import images_to_tensor
from robodual.training import train_generalist as tg
from robodual.training.checkpoint import latest_checkpoint
from robodual.training.config import GeneralistTrainConfig

TINY = {"width": 32, "layers": 2, "heads": 2, "vision_layers": 1, "text_max_tokens": 8}


def tiny_config(**kw) -> TinyGeneralistConfig:
    d = dict(action_dim=4, chunk_size=3, image_keys=[CAM], image_size=16, patch_size=8, **TINY)
    d.update(kw)
    return TinyGeneralistConfig(**d)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("gds") / "ds")


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return TinyGeneralist(tiny_config()).eval()


def images(b=2, seed=0):
    return {CAM: np.random.default_rng(seed).integers(0, 256, (b, 16, 16, 3), dtype=np.uint8)}


def cfg(dataset, out, steps=6, **kw):
    return GeneralistTrainConfig(dataset=str(dataset), out=str(out), steps=steps, batch_size=4, save_every=2,
                                 logger="none", random_shift=1, chunk_size=3, overrides=dict(TINY), **kw)


# --- tokens -----------------------------------------------------------------------------------
def test_action_tokenizer_round_trip():
    tok = ActionTokenizer(N_SPECIAL + 256, 256)
    assert tok.first_id == N_SPECIAL and len({BOS_ID, SEP_ID, 0}) == N_SPECIAL
    x = torch.linspace(-1, 1, 1001)
    ids = tok.encode(x)
    assert bool(tok.is_action(ids).all()) and ids.min() == N_SPECIAL and ids.max() == N_SPECIAL + 255
    assert (tok.decode(ids) - x).abs().max() <= 1.0 / 256 + 1e-6  # within half a bin (width 2/256)
    assert torch.equal(tok.encode(tok.centers), torch.arange(256) + N_SPECIAL)  # centres are fixed points
    assert torch.equal(tok.decode(tok.encode(tok.centers)), tok.centers)
    assert torch.equal(tok.bins(torch.tensor([-5.0, 5.0])), torch.tensor([0, 255]))  # clipped
    with pytest.raises(ValueError, match="outside the action-token range"):
        tok.decode(torch.tensor([SEP_ID]))
    with pytest.raises(ValueError, match="too small"):
        ActionTokenizer(256, 256)


def test_target_layout_and_masks(model):
    acts = torch.zeros(1, 3, 4)
    ids, lm = model.target_tokens(acts, torch.tensor([[True, True, False]]))
    assert ids.shape == (1, model.decode_len) == (1, 3 * 5 - 1)
    assert ids[0, 4] == SEP_ID and ids[0, 9] == SEP_ID and bool(model.tokenizer.is_action(ids[0, :4]).all())
    # step 2 is padding: its tokens and the separator announcing it are masked
    assert lm[0].tolist() == [True] * 5 + [True] * 4 + [False] + [False] * 4


# --- the model --------------------------------------------------------------------------------
def test_generate_shapes_ids_and_latents(model):
    out = model.generate(images(), ["push the block", "open the drawer"])
    k, A = model.config.chunk_size, model.config.action_dim
    assert out.actions.shape == (2, k, A) and out.actions.abs().max() <= 1
    ids = model.last_token_ids
    sep = model.separator_positions()
    assert ids.shape == (2, model.decode_len) and bool((ids[:, sep] == SEP_ID).all())
    assert bool(model.tokenizer.is_action(ids[:, ~sep]).all())
    assert torch.equal(out.actions, model.tokenizer.decode(ids[:, ~sep]).view(2, k, A))
    L = model.n_image_tokens + model.config.text_max_tokens + k * A
    assert out.latents.shape == (2, L, model.latent_dim) and out.latents_mask.shape == (2, L)
    assert out.latents_mask.dtype == torch.bool
    assert bool(out.latents_mask[:, : model.n_image_tokens].all()) and bool(out.latents_mask[:, -k * A:].all())
    assert not bool(out.latents_mask.all())  # text padding is masked
    # the key/value cache decodes exactly what recomputing the whole sequence does
    ref = model.generate(images(), ["push the block", "open the drawer"], use_cache=False)
    assert torch.equal(out.actions, ref.actions)
    torch.testing.assert_close(out.latents, ref.latents, rtol=1e-4, atol=1e-5)


def test_first_step_accuracy_scores_the_chunks_first_action_only(model):
    """The teacher-forced metrics: token accuracy over every real action token, first-step
    accuracy over the first action's tokens, each the greedy argmax of the same logits."""
    imgs = {CAM: torch.as_tensor(images()[CAM])}
    states, mask = model.encode_text(["push the block", "open the drawer"])
    own = model.generate(imgs, ["push the block", "open the drawer"]).actions  # its own greedy chunk: all hits
    with torch.no_grad():
        _, m = model(imgs, states, mask, own, return_accuracy=True)
    assert float(m["token_accuracy"]) == 1.0 and float(m["first_step_accuracy"]) == 1.0
    acts = own.clone()
    acts[:, 0, 0] = torch.where(acts[:, 0, 0] > 0, -0.99, 0.99)  # the first token of each chunk now misses
    with torch.no_grad():
        _, m = model(imgs, states, mask, acts, return_accuracy=True)
        assert float(m["first_step_accuracy"]) <= 0.75
        prefix, valid = model.embed_prompt(imgs, states, mask)
        ids, lm = model.target_tokens(acts)
        P = prefix.shape[1]
        x = torch.cat([prefix, model.embed(ids[:, :-1]) + model.pos[:, P: P + ids.shape[1] - 1]], 1)
        kv = torch.cat([valid, torch.ones_like(ids[:, :-1], dtype=torch.bool)], 1)
        logits = model.run(x, kv)[0][:, P - 1:]
    first_id = model.tokenizer.first_id
    hit = (logits[..., first_id:].argmax(-1) + first_id) == ids
    act = ~model.separator_positions()
    assert float(m["token_accuracy"]) == pytest.approx(hit[:, act].float().mean().item())
    assert float(m["first_step_accuracy"]) == pytest.approx(hit[:, :4].float().mean().item())
    assert set(model.compute_loss({"images": imgs, "instructions": ["push the block", "open the drawer"],
                                   "actions": acts})[1]) == {"token_accuracy", "first_step_accuracy"}


def test_first_step_weight_weighs_the_first_steps_tokens_in_the_loss(model):
    """The loss is a weighted mean of the per-token cross-entropy: weight w on the first action
    step's tokens, 1 on the rest (separators included); w = 1 is the plain loss."""
    import torch.nn.functional as F

    imgs = {CAM: torch.as_tensor(images()[CAM])}
    texts = ["push the block", "open the drawer"]
    states, mask = model.encode_text(texts)
    acts = torch.rand(2, 3, 4, generator=torch.Generator().manual_seed(1)) * 2 - 1
    with torch.no_grad():
        plain = model(imgs, states, mask, acts)
        weighted = model(imgs, states, mask, acts, first_step_weight=4.0)
        prefix, valid = model.embed_prompt(imgs, states, mask)
        ids, lm = model.target_tokens(acts)
        P = prefix.shape[1]
        x = torch.cat([prefix, model.embed(ids[:, :-1]) + model.pos[:, P: P + ids.shape[1] - 1]], 1)
        kv = torch.cat([valid, torch.ones_like(ids[:, :-1], dtype=torch.bool)], 1)
        ce = F.cross_entropy(model.run(x, kv)[0][:, P - 1:].transpose(1, 2), ids, reduction="none")
    w = torch.ones_like(ce)
    w[:, :4] = 4.0
    assert float(plain) == pytest.approx(float(ce.mean()), rel=1e-5)
    assert float(weighted) == pytest.approx(float((ce * w).sum() / w.sum()), rel=1e-5)
    assert float(weighted) != pytest.approx(float(plain))
    batch = {"images": imgs, "instructions": texts, "actions": acts}
    with torch.no_grad():
        assert float(model.compute_loss({**batch, "first_step_weight": 4.0})[0]) == pytest.approx(float(weighted))


@pytest.mark.parametrize("value,match", [(0, r"first_step_weight.*\(0, 100\]"), (-1, "first_step_weight"),
                                         ("2", "first_step_weight")])
def test_first_step_weight_is_validated(tmp_path, value, match):
    with pytest.raises(ValueError, match=match):
        GeneralistTrainConfig(dataset=str(tmp_path), out=str(tmp_path / "o"), first_step_weight=value)
    with pytest.raises(ValueError, match="first_step_weight.*backend hf"):
        GeneralistTrainConfig(dataset=str(tmp_path), out=str(tmp_path / "o"), backend="hf", model_path="m",
                              first_step_weight=2.0)


def test_latent_layer_selects_a_hidden_state():
    torch.manual_seed(0)
    a = TinyGeneralist(tiny_config(latent_layer=-1)).eval()
    b = TinyGeneralist(tiny_config(latent_layer=1)).eval()
    b.load_state_dict(a.state_dict())
    oa, ob = a.generate(images(1), ["push the block"]), b.generate(images(1), ["push the block"])
    assert torch.equal(oa.actions, ob.actions) and not torch.allclose(oa.latents, ob.latents)
    with pytest.raises(ValueError, match="latent_layer"):
        tiny_config(latent_layer=5).validate()


def test_training_steps_reduce_the_loss(dataset):
    torch.manual_seed(0)
    ds = LeRobotDataset(dataset)
    stats = NormStats.from_stats(ds.stats["action"])
    m = TinyGeneralist(tiny_config()).train()
    b = ChunkSampler(ds.load_columns([CAM, "observation.state", "action", "episode_index", "task_index"]),
                     image_keys=[CAM], chunk_size=3).sample(16, np.random.default_rng(0))
    imgs = {CAM: images_to_tensor(b[CAM], 16, torch.device("cpu"))}
    acts, mask = stats.normalize(torch.as_tensor(b["actions"])), torch.as_tensor(b["action_mask"])
    texts = [ds.tasks[i] for i in b["task_index"]]
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    batch = {"images": imgs, "instructions": texts, "actions": acts, "action_mask": mask}
    first = m.compute_loss(batch)[0].item()
    for _ in range(30):
        loss = m.compute_loss(batch)[0]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert first > 5.0  # ~log(259) at initialisation
    assert loss.item() < 0.6 * first


def test_save_load_round_trip_gives_identical_generate(model, tmp_path):
    saved = GeneralistPolicy(model, {"action": NormStats.identity(4)}, extra={"image_size": 16})
    saved.save_pretrained(tmp_path / "g")
    saved.save_pretrained(tmp_path / "g")  # overwriting an existing directory is atomic too
    raw = json.loads((tmp_path / "g" / "config.json").read_text())
    assert raw["policy_type"] == "generalist" and raw["backend"] == "tiny"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g"]
    loaded_policy = GeneralistPolicy.from_pretrained(tmp_path / "g")
    loaded = loaded_policy.generalist
    assert isinstance(loaded, TinyGeneralist)
    a, b = model.generate(images(), ["push the block"] * 2), loaded.generate(images(), ["push the block"] * 2)
    assert torch.equal(a.actions, b.actions) and torch.equal(a.latents, b.latents)
    assert torch.equal(a.latents_mask, b.latents_mask)
    assert loaded_policy.stats["action"].to_dict() == saved.stats["action"].to_dict()
    policy = from_pretrained(tmp_path / "g")
    assert isinstance(policy, GeneralistPolicy) and policy.image_size == 16
    (tmp_path / "g" / "model.safetensors").write_bytes(b"junk")
    with pytest.raises(ValueError, match="corrupt weights"):
        from_pretrained(tmp_path / "g")


# --- training loop ----------------------------------------------------------------------------
def weights(run):
    return load_file(str(latest_checkpoint(run) / "pretrained_model" / "model.safetensors"))


def test_train_saves_a_policy_that_acts_open_loop_or_replanning(dataset, tmp_path):
    final = tg.train_generalist(cfg(dataset, tmp_path / "run", steps=4), progress=False)
    assert final.is_dir() and (tmp_path / "run" / "train_summary.json").is_file()
    policy = from_pretrained(tmp_path / "run")
    assert isinstance(policy, GeneralistPolicy) and policy.image_keys == [CAM]
    assert (policy.action_dim, policy.proprio_dim, policy.image_size, policy.replan_every) == (4, None, 16, 3)
    check_compatible(policy, SimpleNamespace(action_dim=4, proprio_dim=7, task="t"))
    with pytest.raises(ValueError, match="action_dim"):
        check_compatible(policy, SimpleNamespace(action_dim=7, proprio_dim=4, task="t"))
    calls = {"n": 0}
    real = policy.generalist.generate

    def counting(*a, **k):
        calls["n"] += 1
        return real(*a, **k)

    policy.generalist.generate = counting
    obs = {CAM: np.zeros((16, 16, 3), np.uint8), "observation.state": np.zeros(4, np.float32)}
    lo, hi = policy.stats["action"].min, policy.stats["action"].max
    for _ in range(7):
        a = policy.select_action(obs, "push the block")
        assert a.shape == (4,) and ((a >= lo - 1e-4) & (a <= hi + 1e-4)).all()
    assert calls["n"] == 3  # chunks of 3 executed open loop: steps 0, 3, 6
    policy.reset()
    policy.replan_every = 1
    calls["n"] = 0
    for _ in range(4):
        policy.select_action(obs, "push the block")
    assert calls["n"] == 4
    with pytest.raises(ValueError, match="replan_every"):
        policy.replan_every = 4


def test_resume_after_interruption_matches_uninterrupted_run(dataset, tmp_path, monkeypatch):
    tg.train_generalist(cfg(dataset, tmp_path / "full"), progress=False)
    calls = {"n": 0}
    real = tg.augment_images

    def dying_shift(*a, **k):
        calls["n"] += 1
        if calls["n"] == 6:  # during step index 5, after the checkpoint at step 4
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(tg, "augment_images", dying_shift)
    with pytest.raises(KeyboardInterrupt):
        tg.train_generalist(cfg(dataset, tmp_path / "cut"), progress=False)
    monkeypatch.setattr(tg, "augment_images", real)
    assert latest_checkpoint(tmp_path / "cut").name == "step-0000004"
    with pytest.raises(FileExistsError, match="--resume"):
        tg.train_generalist(cfg(dataset, tmp_path / "cut"), progress=False)
    tg.train_generalist(cfg(dataset, tmp_path / "cut"), resume=True, progress=False)
    a, b = weights(tmp_path / "full"), weights(tmp_path / "cut")
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    sa = torch.load(latest_checkpoint(tmp_path / "full") / "training_state.pt", weights_only=False)
    sb = torch.load(latest_checkpoint(tmp_path / "cut") / "training_state.pt", weights_only=False)
    assert sa["step"] == sb["step"] == 6
    for k in sa["model"]:
        torch.testing.assert_close(sa["model"][k], sb["model"][k], rtol=0, atol=0, msg=k)


def test_bad_generalist_inputs_give_clear_errors(dataset, tmp_path):
    with pytest.raises(ValueError, match="camera 'nope'"):
        tg.train_generalist(cfg(dataset, tmp_path / "a", cameras=["nope"]), progress=False)
    with pytest.raises(ValueError, match="unknown fields"):
        tg.train_generalist(GeneralistTrainConfig(dataset=str(dataset), out=str(tmp_path / "b"), steps=1,
                                                  logger="none", overrides={"wdith": 3}), progress=False)
    with pytest.raises(ValueError, match="multiple of patch_size"):
        tiny_config(image_size=20).validate()


def test_fine_tuning_starts_from_the_pretrained_weights_and_keeps_its_statistics(dataset, tmp_path):
    pre = tg.train_generalist(cfg(dataset, tmp_path / "pre", steps=4), progress=False)
    # another dataset (other actions, so other statistics) of the same cameras and action size
    other = write_synthetic_dataset(tmp_path / "other", episodes=2, seed=5)
    tc = GeneralistTrainConfig(dataset=str(other), out=str(tmp_path / "ft"), steps=2, batch_size=4, save_every=2,
                               logger="none", random_shift=1, init_from=str(tmp_path / "pre"), lr=1e-5)
    task = tg.build_task(tc, torch.device("cpu"))
    base = GeneralistPolicy.from_pretrained(pre)
    start = {k: v.clone() for k, v in task.model.state_dict().items()}
    assert all(torch.equal(start[k], v) for k, v in base.generalist.state_dict().items())  # not fresh weights
    assert task.model.training and task.lr == 1e-5
    assert np.array_equal(task.policy.action_stats.min, base.action_stats.min)  # the tokens keep their meaning
    assert task.policy.extra["init_from"] == str(tmp_path / "pre")
    final = tg.train_generalist(tc, progress=False)
    tuned = GeneralistPolicy.from_pretrained(final)
    assert tuned.config.to_dict() == base.config.to_dict()
    moved = [k for k, v in tuned.generalist.state_dict().items() if not torch.equal(v, start[k])]
    assert moved  # and training changed them


def test_init_reset_starts_the_named_parts_from_a_fresh_models_weights(dataset, tmp_path):
    pre = tg.train_generalist(cfg(dataset, tmp_path / "pre", steps=4), progress=False)
    base = GeneralistPolicy.from_pretrained(pre).generalist.state_dict()
    fresh = tg.build_task(cfg(dataset, tmp_path / "scratch", steps=1), torch.device("cpu")).model.state_dict()
    tc = GeneralistTrainConfig(dataset=str(dataset), out=str(tmp_path / "ft"), steps=1, batch_size=4, logger="none",
                               init_from=str(pre), init_reset=["vision"])
    task = tg.build_task(tc, torch.device("cpu"))
    start = task.model.state_dict()
    vision = [k for k in start if k.startswith(("vision.", "vision_proj."))]
    assert vision and len(vision) < len(start)
    for k, v in start.items():  # the vision is what a run from scratch starts with, the rest pretrained
        torch.testing.assert_close(v, fresh[k] if k in vision else base[k], rtol=0, atol=0, msg=k)
    assert not torch.equal(fresh["head.weight"], base["head.weight"])  # so the check above can tell them apart
    assert task.policy.extra["init_reset"] == ["vision"]
    n = task.model.reinitialize(["text", "decoder"])
    assert n == sum(v.numel() for k, v in start.items() if k not in vision)
    with pytest.raises(ValueError, match="unknown module group"):
        task.model.reinitialize(["eyes"])


@pytest.mark.parametrize("kw,match", [
    ({"init_reset": ["vision"]}, "init_reset must be unset without init_from"),
    ({"init_from": "x", "init_reset": ["eyes"]}, r"init_reset must be a non-empty list of distinct groups"),
    ({"init_from": "x", "init_reset": []}, "init_reset must be a non-empty list"),
    ({"init_from": "x", "init_reset": ["text", "text"]}, "init_reset must be a non-empty list"),
    ({"init_from": "x", "init_reset": ["vision"], "backend": "hf"}, "init_reset must be unset with backend hf"),
])
def test_init_reset_is_validated(tmp_path, kw, match):
    with pytest.raises(ValueError, match=match):
        GeneralistTrainConfig(dataset=str(tmp_path), out=str(tmp_path / "o"), **kw)


def test_fine_tuning_refuses_what_does_not_fit_the_pretrained_generalist(dataset, tmp_path):
    tg.train_generalist(cfg(dataset, tmp_path / "pre", steps=2), progress=False)

    def ft(**kw):
        return GeneralistTrainConfig(dataset=str(dataset), out=str(tmp_path / "ft"), steps=1, batch_size=4,
                                     logger="none", init_from=str(tmp_path / "pre"), **kw)

    with pytest.raises(ValueError, match="overrides must be empty with init_from"):
        ft(overrides={"width": 64})
    with pytest.raises(ValueError, match="chunk_size must be unset with init_from"):
        ft(chunk_size=4)
    with pytest.raises(ValueError, match="cannot load a generalist from"):
        tg.build_task(GeneralistTrainConfig(dataset=str(dataset), out=str(tmp_path / "x"), steps=1,
                                            init_from=str(tmp_path / "nowhere")), torch.device("cpu"))
    with pytest.raises(ValueError, match="image_size 24 differs from the generalist's 16"):
        tg.build_task(ft(image_size=24), torch.device("cpu"))
    with pytest.raises(ValueError, match="is not in the dataset"):
        tg.build_task(ft(cameras=["nope"]), torch.device("cpu"))
    assert not (tmp_path / "ft").exists()  # nothing written for a refused start


def test_camera_pool_fills_one_view_slot_from_every_camera(tmp_path):
    cams = ("observation.images.top", "observation.images.side")
    ds = write_synthetic_dataset(tmp_path / "two", cameras=cams)
    tc = cfg(ds, tmp_path / "pool", steps=2, camera_pool=True)
    tc.random_shift = 0
    task = tg.build_task(tc, torch.device("cpu"))
    assert task.policy.config.image_keys == [cams[0]]  # one slot, named after the first camera
    batch = task.make_batch(np.random.default_rng(0), torch.Generator().manual_seed(0))
    assert list(batch["images"]) == [cams[0]]
    columns = LeRobotDataset(ds).load_columns(list(cams))
    n = len(columns[cams[0]])
    picked = []
    for seed in range(3):  # the sampler's frames are the first draws of the batch's generator
        idx = np.random.default_rng(seed).integers(0, n, size=tc.batch_size)
        b = task.make_batch(np.random.default_rng(seed), torch.Generator().manual_seed(0))
        for row, i in zip(b["images"][cams[0]], idx):
            match = [k for k, cam in enumerate(cams) if torch.equal(row, images_to_tensor(columns[cam][i], 16, "cpu")[0])]
            assert len(match) == 1
            picked.append(match[0])
    assert set(picked) == {0, 1}  # every sample is one camera's frame, and both cameras are drawn
    tg.train_generalist(tc, progress=False)


def test_fine_tuning_maps_another_camera_and_image_size_onto_the_view_slot(dataset, tmp_path):
    pre = tg.train_generalist(cfg(dataset, tmp_path / "pre", steps=2), progress=False)
    other = write_synthetic_dataset(tmp_path / "corner", episodes=2, size=24, cameras=("observation.images.corner2",))
    tc = GeneralistTrainConfig(dataset=str(other), out=str(tmp_path / "ft"), steps=2, batch_size=4, save_every=2,
                               logger="none", random_shift=1, init_from=str(pre))
    final = tg.train_generalist(tc, progress=False)
    tuned = GeneralistPolicy.from_pretrained(final)
    assert tuned.image_keys == ["observation.images.corner2"]
    assert tuned.config.image_size == 16 and tuned.image_size == 24  # renders 24 px, resized to its 16
    assert tuned.extra["camera_map"] == {"observation.images.corner2": CAM}
    base = GeneralistPolicy.from_pretrained(pre)
    assert {k: v.shape for k, v in tuned.generalist.state_dict().items()} == \
        {k: v.shape for k, v in base.generalist.state_dict().items()}
    obs = {"observation.images.corner2": np.zeros((24, 24, 3), np.uint8), "observation.state": np.zeros(4, np.float32)}
    assert np.isfinite(tuned.select_action(obs, "push the block")).all()
    two = write_synthetic_dataset(tmp_path / "two", episodes=2, cameras=(CAM, "observation.images.b"))
    with pytest.raises(ValueError, match=r"1 view slot\(s\).*2 camera\(s\).*--cameras"):
        tg.build_task(GeneralistTrainConfig(dataset=str(two), out=str(tmp_path / "x"), steps=1, logger="none",
                                            init_from=str(pre)), torch.device("cpu"))


def _generalist_fit_module():
    """benchmarks/generalist_fit.py, imported from its file (benchmarks/ is not a package)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "generalist_fit", Path(__file__).resolve().parents[1] / "benchmarks" / "generalist_fit.py")
    gf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gf)
    return gf


def test_generalist_fit_decodes_what_its_cache_holds(dataset, tmp_path):
    """benchmarks/generalist_fit.py: decoding the frames itself gives the errors it reads from a
    cache of the same generalist (both greedy, on the task string), per step and per dimension,
    with steps past an episode's end left out."""
    from robodual.generalist.fingerprint import generalist_fingerprint
    from robodual.training.cache_generalist import cache_generalist

    gf = _generalist_fit_module()
    tg.train_generalist(cfg(dataset, tmp_path / "run", steps=2), progress=False)
    gdir = tmp_path / "run" / "checkpoints" / "step-0000002" / "pretrained_model"
    cache_generalist(GeneralistPolicy.from_pretrained(gdir).generalist, generalist_fingerprint(gdir), dataset,
                     tmp_path / "cache", batch_size=8, progress=False, phrasings="task")
    n = len(LeRobotDataset(dataset).load_columns(["episode_index"])["episode_index"])
    decoded = gf.fit(str(dataset), str(gdir), frames=10_000, batch_size=7)
    cached = gf.fit(str(dataset), str(gdir), cache_dir=str(tmp_path / "cache"))
    assert decoded["frames"] == cached["frames"] == n
    for key in ("mean_abs_error", "first_step_abs_error"):
        assert decoded[key] == pytest.approx(cached[key], abs=1e-5)
    assert decoded["per_step_abs_error"] == pytest.approx(cached["per_step_abs_error"], abs=1e-4)
    assert len(decoded["first_step_abs_error_per_dim"]) == 4 and 0 <= decoded["mean_abs_error"] <= 2
    assert set(decoded["teacher_forced"]) == {"token_accuracy", "first_step_accuracy"} and not cached["teacher_forced"]
    assert sum(t["frames"] for t in decoded["per_task"].values()) == n


def test_generalist_fit_shuffle_images_decodes_each_frame_on_another_frames_images(dataset, tmp_path, monkeypatch):
    """benchmarks/generalist_fit.py --shuffle-images: every decoded frame sees the images of another
    drawn frame (never its own), with its own task string; it refuses a cache, which holds no
    images to shuffle."""
    gf = _generalist_fit_module()
    tg.train_generalist(cfg(dataset, tmp_path / "run", steps=2), progress=False)
    gdir = tmp_path / "run" / "checkpoints" / "step-0000002" / "pretrained_model"
    policy = GeneralistPolicy.from_pretrained(gdir)
    seen = []
    real_generate = policy.generalist.generate
    monkeypatch.setattr(policy.generalist, "generate",
                        lambda images, texts, **kw: seen.append(np.concatenate(list(images.values()), -1))
                        or real_generate(images, texts, **kw))
    monkeypatch.setattr(gf.GeneralistPolicy, "from_pretrained", staticmethod(lambda d: policy))
    own = gf.fit(str(dataset), str(gdir), frames=10_000, batch_size=7)
    own_images, seen[:] = np.concatenate(seen), []
    shuffled = gf.fit(str(dataset), str(gdir), frames=10_000, batch_size=7, shuffle_images=True)
    shuffled_images = np.concatenate(seen)
    assert own["images"] == "the frame's own" and shuffled["images"].startswith("another frame's")
    assert own["frames"] == shuffled["frames"] == len(own_images)
    # a permutation of the same images, with no frame on its own
    assert sorted(map(bytes, shuffled_images)) == sorted(map(bytes, own_images))
    assert not any(np.array_equal(a, b) for a, b in zip(own_images, shuffled_images))
    with pytest.raises(ValueError, match="--shuffle-images"):
        gf.fit(str(dataset), str(gdir), cache_dir=str(tmp_path), shuffle_images=True)


# --- the auxiliary state head -----------------------------------------------------------------
def test_aux_state_head_adds_its_error_to_the_loss_and_reaches_the_vision():
    """With aux_state_dim > 0 the loss is the token loss plus aux_state_weight times the mean
    squared error of the BOS state regression, and that error's gradient reaches the ViT (the
    point of the head: the state is only in the image). The head is never an input at inference."""
    torch.manual_seed(0)
    m = TinyGeneralist(tiny_config(aux_state_dim=4, aux_state_weight=2.0)).train()
    imgs = {CAM: torch.as_tensor(images()[CAM])}
    texts = ["push the block", "open the drawer"]
    acts = torch.rand(2, 3, 4, generator=torch.Generator().manual_seed(1)) * 2 - 1
    state = torch.rand(2, 4, generator=torch.Generator().manual_seed(2)) * 2 - 1
    batch = {"images": imgs, "instructions": texts, "actions": acts}
    loss, metrics = m.compute_loss({**batch, "state": state})
    plain = TinyGeneralist(tiny_config()).train()
    plain.load_state_dict({k: v for k, v in m.state_dict().items() if not k.startswith("state_head.")})
    token_loss = plain.compute_loss(batch)[0]
    assert float(loss.detach()) == pytest.approx(float(token_loss.detach()) + 2.0 * float(metrics["state_aux_loss"]), rel=1e-5)
    m.zero_grad()
    metrics_only = m.compute_loss({**batch, "state": state})[1]["state_aux_loss"]
    assert not metrics_only.requires_grad
    prefix_grad = torch.autograd.grad(
        torch.nn.functional.mse_loss(m.state_head(m.trunk(*m.embed_prompt(imgs, *m.encode_text(texts)))[0][:, -1]),
                                     state), m.vision[0].patch.weight)[0]
    assert prefix_grad.abs().sum() > 0
    # without a state (a benchmark's teacher-forced loss) the loss is the token loss alone
    assert float(m.compute_loss(batch)[0].detach()) == pytest.approx(float(token_loss.detach()), rel=1e-5)
    with pytest.raises(ValueError, match="no auxiliary state head"):
        plain.compute_loss({**batch, "state": state})
    with pytest.raises(ValueError, match=r"state has shape \(2, 3\), expected \(2, 4\)"):
        m.compute_loss({**batch, "state": state[:, :3]})
    out = m.eval().generate(images(1), ["push the block"])  # inference does not use it
    assert out.actions.shape == (1, 3, 4)


@pytest.mark.parametrize("kw,match", [({"aux_state_dim": -1}, "aux_state_dim must be an integer >= 0"),
                                      ({"aux_state_dim": 1.5}, "aux_state_dim"),
                                      ({"aux_state_weight": -1.0}, "aux_state_weight must be a finite number >= 0"),
                                      ({"aux_state_weight": float("inf")}, "aux_state_weight")])
def test_aux_state_config_is_validated(kw, match):
    with pytest.raises(ValueError, match=match):
        tiny_config(**kw)


def test_training_with_the_aux_state_head_and_fine_tuning_from_it(dataset, tmp_path):
    """A run with the head trains it on the dataset's normalised state and saves it; a fine-tune
    on data of the same state size keeps it; one whose state differs drops it (and says so),
    and a config whose head does not fit its own dataset is refused before training."""
    ds = LeRobotDataset(dataset)
    dim = int(ds.features["observation.state"]["shape"][0])
    tc = cfg(dataset, tmp_path / "pre", steps=4)
    tc.overrides.update(aux_state_dim=dim)
    pre = tg.train_generalist(tc, progress=False)
    summary = json.loads((tmp_path / "pre" / "train_summary.json").read_text())
    assert "aux_state_head" in summary["params"]
    assert any(k.startswith("state_head.") for k in weights(tmp_path / "pre"))
    batch = tg.build_task(GeneralistTrainConfig(dataset=str(dataset), out=str(tmp_path / "ft"), steps=2, batch_size=4,
                                                logger="none", init_from=str(pre)), torch.device("cpu"))
    b = batch.make_batch(np.random.default_rng(0), torch.Generator().manual_seed(0))
    assert b["state"].shape == (4, dim) and float(b["state"].abs().max()) <= 1.0 + 1e-6
    other = write_synthetic_dataset(tmp_path / "other", episodes=2, seed=5, state_dim=dim + 1)
    task = tg.build_task(GeneralistTrainConfig(dataset=str(other), out=str(tmp_path / "ft2"), steps=2, batch_size=4,
                                               logger="none", init_from=str(pre)), torch.device("cpu"))
    assert task.model.state_head is None and task.policy.config.aux_state_dim == 0
    assert "dropped" in task.policy.extra["aux_state_head"]
    assert "state" not in task.make_batch(np.random.default_rng(0), torch.Generator().manual_seed(0))
    bad = cfg(other, tmp_path / "bad", steps=2)
    bad.overrides.update(aux_state_dim=dim)
    with pytest.raises(ValueError, match=f"aux_state_dim is {dim}.*has {dim + 1} dimensions"):
        tg.train_generalist(bad, progress=False)
    assert not (tmp_path / "bad" / "checkpoints").exists()
