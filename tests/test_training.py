import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from helpers import write_synthetic_dataset
from robodual.data import LeRobotDataset
from robodual.policies import from_pretrained
from robodual.training import train_specialist as ts
from robodual.training.checkpoint import latest_checkpoint
from robodual.training.config import SpecialistTrainConfig

TINY = {"layers": 1, "width": 32, "heads": 2}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("ds") / "ds")


def cfg(dataset, out, steps=6, **kw):
    return SpecialistTrainConfig(dataset=str(dataset), out=str(out), steps=steps, batch_size=4, save_every=2,
                       logger="none", random_shift=1, overrides=dict(TINY), **kw)


def weights(run: Path) -> dict:
    return load_file(str(latest_checkpoint(run) / "pretrained_model" / "model.safetensors"))


def test_train_saves_a_loadable_policy_with_stats(dataset, tmp_path):
    final = ts.train_specialist(cfg(dataset, tmp_path / "run", steps=4), progress=False)
    policy = from_pretrained(tmp_path / "run")
    assert final.is_dir() and policy.config.specialist.width == 32
    assert set(policy.stats) == {"observation.state", "action"}
    obs = {"observation.images.cam": torch.zeros(16, 16, 3, dtype=torch.uint8).numpy(),
           "observation.state": torch.zeros(4).numpy()}
    action = policy.select_action(obs, "push the block")
    assert action.shape == (4,)
    lo, hi = policy.stats["action"].min, policy.stats["action"].max
    assert ((action >= lo - 1e-4) & (action <= hi + 1e-4)).all()  # un-normalised into the data's range
    assert (tmp_path / "run" / "train_summary.json").is_file()


def test_resume_after_interruption_matches_uninterrupted_run(dataset, tmp_path, monkeypatch):
    ts.train_specialist(cfg(dataset, tmp_path / "full"), progress=False)

    calls = {"n": 0}
    real = ts.augment_images

    def dying_shift(*a, **k):
        calls["n"] += 1
        if calls["n"] == 6:  # during step index 5, after the checkpoint at step 4
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(ts, "augment_images", dying_shift)
    with pytest.raises(KeyboardInterrupt):
        ts.train_specialist(cfg(dataset, tmp_path / "cut"), progress=False)
    monkeypatch.setattr(ts, "augment_images", real)
    assert latest_checkpoint(tmp_path / "cut").name == "step-0000004"
    with pytest.raises(FileExistsError, match="--resume"):
        ts.train_specialist(cfg(dataset, tmp_path / "cut"), progress=False)
    ts.train_specialist(cfg(dataset, tmp_path / "cut"), resume=True, progress=False)

    a, b = weights(tmp_path / "full"), weights(tmp_path / "cut")
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    sa = torch.load(latest_checkpoint(tmp_path / "full") / "training_state.pt", weights_only=False)
    sb = torch.load(latest_checkpoint(tmp_path / "cut") / "training_state.pt", weights_only=False)
    assert sa["step"] == sb["step"] == 6
    assert sa["lr_scheduler"]["last_epoch"] == sb["lr_scheduler"]["last_epoch"]


def test_interrupted_checkpoint_write_keeps_the_previous_one(dataset, tmp_path, monkeypatch):
    ts.train_specialist(cfg(dataset, tmp_path / "run", steps=2), progress=False)
    before = weights(tmp_path / "run")
    from robodual.training import checkpoint as ck

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(ck.torch, "save", boom)
    with pytest.raises(KeyboardInterrupt):
        ts.train_specialist(cfg(dataset, tmp_path / "run", steps=4), resume=True, progress=False)
    monkeypatch.undo()
    assert latest_checkpoint(tmp_path / "run").name == "step-0000002"
    assert not [p for p in (tmp_path / "run" / "checkpoints").iterdir() if p.name.startswith(".")]
    after = weights(tmp_path / "run")
    assert all(torch.equal(before[k], after[k]) for k in before)


@pytest.mark.slow
def test_two_process_ddp_ends_with_identical_weights(dataset, tmp_path):
    dump = tmp_path / "dump"
    dump.mkdir()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    worker = Path(__file__).with_name("train_worker.py")
    r = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
         str(worker), str(dataset), str(tmp_path / "run"), str(dump)],
        env=env, capture_output=True, text=True, timeout=240, cwd=Path(__file__).parent,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    w0, w1 = load_file(str(dump / "rank0.safetensors")), load_file(str(dump / "rank1.safetensors"))
    for k in w0:
        torch.testing.assert_close(w0[k], w1[k], rtol=0, atol=0, msg=k)
    # and training did move the weights away from the zero-initialised output layer
    assert w0["action_out.weight"].abs().sum() > 0
    # each rank drew its frames from its own half of the dataset, read from one frame store
    n = LeRobotDataset(dataset).num_frames
    f0, f1 = np.load(dump / "rank0_frames.npy"), np.load(dump / "rank1_frames.npy")
    assert f0.size == f1.size == 12 and f0.max() < n // 2 <= f1.min() and f1.max() < n
    stores = list((Path(dataset) / ".robodual").glob("frames-*"))
    assert len(stores) == 1 and [p.name for p in stores[0].glob("*.json")] == ["observation.images.cam.json"]


def test_bad_inputs_give_clear_errors(dataset, tmp_path):
    with pytest.raises(ValueError, match="camera 'nope'"):
        ts.train_specialist(cfg(dataset, tmp_path / "a", cameras=["nope"]), progress=False)
    with pytest.raises(ValueError, match="steps"):
        ts.train_specialist(cfg(dataset, tmp_path / "b", steps=0), progress=False)
    bad = tmp_path / "badpolicy"
    bad.mkdir()
    (bad / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt policy config"):
        from_pretrained(bad)
    with pytest.raises(FileNotFoundError, match="neither a policy directory"):
        from_pretrained(tmp_path / "missing")


def test_corrupt_or_mismatched_checkpoint_is_a_clear_error(dataset, tmp_path):
    ts.train_specialist(cfg(dataset, tmp_path / "run", steps=2), progress=False)
    pdir = latest_checkpoint(tmp_path / "run") / "pretrained_model"
    weights_file = pdir / "model.safetensors"
    good = weights_file.read_bytes()
    weights_file.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="corrupt weights"):
        from_pretrained(pdir)
    weights_file.write_bytes(good)
    import json

    c = json.loads((pdir / "config.json").read_text())
    c["specialist"]["action_dim"] = 7
    (pdir / "config.json").write_text(json.dumps(c))
    with pytest.raises(ValueError, match="does not match its config"):
        from_pretrained(pdir)


def test_weight_decay_skips_norms_biases_embeddings_and_null_tokens():
    from robodual.generalist.configuration import TinyGeneralistConfig
    from robodual.generalist.tiny import TinyGeneralist
    from robodual.policies.specialist_policy import SpecialistPolicy, SpecialistPolicyConfig
    from robodual.specialist.configuration import preset
    from robodual.data.stats import NormStats
    from robodual.training.loop import parameter_groups

    spec = preset("cpu", sensor_names=["observation.images.rgb"], action_dim=4, proprio_dim=4, latent_dim=8,
                  image_size=16, **TINY)
    dit = SpecialistPolicy(SpecialistPolicyConfig(spec), {"action": NormStats.identity(4),
                                                           "observation.state": NormStats.identity(4)}).model
    gen = TinyGeneralist(TinyGeneralistConfig(action_dim=4, image_keys=["observation.images.rgb"], image_size=16,
                                              width=32, layers=1, heads=2, vision_layers=1))
    for model in (dit, gen):
        decay, rest = parameter_groups(model, 0.01)
        assert decay["weight_decay"] == 0.01 and rest["weight_decay"] == 0.0
        names = {id(p): n for n, p in model.named_parameters()}
        no_decay = {names[id(p)] for p in rest["params"]}
        decayed = {names[id(p)] for p in decay["params"]}
        assert len(no_decay) + len(decayed) == sum(1 for _ in model.parameters())
        assert all(p.ndim >= 2 for p in decay["params"])  # only matrices of linear / conv layers
        assert not [n for n in decayed if n.endswith("bias") or "norm" in n or "null" in n or "register" in n
                    or "embed" in n.split(".")[0] or n in ("pos",)]
        assert any("bias" in n for n in no_decay) and any("norm" in n for n in no_decay)
        assert not [n for n in no_decay if n.endswith("in_proj_weight")]  # attention input projections decay
    assert any("null" in n for n in {n for n, _ in dit.named_parameters()} & no_decay_names(dit))
    assert "register" in no_decay_names(dit) and "pos" in no_decay_names(gen) and "embed.weight" in no_decay_names(gen)


def no_decay_names(model):
    from robodual.training.loop import parameter_groups

    names = {id(p): n for n, p in model.named_parameters()}
    return {names[id(p)] for p in parameter_groups(model, 0.01)[1]["params"]}


@pytest.mark.parametrize("pooling, tokens", [("mean", 1), ("tokens", 32), ("tokens+mean", 33)])
def test_text_pooling_is_trained_saved_and_used_at_control_time(dataset, tmp_path, pooling, tokens):
    run = tmp_path / pooling
    ts.train_specialist(cfg(dataset, run, steps=2, text_pooling=pooling), progress=False)
    policy = from_pretrained(run)
    assert policy.config.text_pooling == pooling
    lat, mask = policy.text_latents(["push the block", "push the block to the goal"])
    assert lat.shape[:2] == mask.shape == (2, tokens) and mask[:, 0].all()
    obs = {"observation.images.cam": np.zeros((16, 16, 3), np.uint8), "observation.state": np.zeros(4, np.float32)}
    assert np.isfinite(policy.select_action(obs, "push the block")).all()


def test_text_pooling_defaults_to_the_sentence_embedding_and_a_run_resumes_as_it_began(dataset, tmp_path):
    import json

    assert cfg(dataset, tmp_path / "a").text_pooling == "mean"
    assert cfg(dataset, tmp_path / "b", generalist=str(tmp_path / "g")).text_pooling == "tokens"  # the generalist's
    run = tmp_path / "old"  # a run whose train_config.json was written before the field: token states then
    ts.train_specialist(cfg(dataset, run, steps=2, text_pooling="tokens"), progress=False)
    saved = json.loads((run / "train_config.json").read_text())
    assert saved["format_version"] == 2
    del saved["text_pooling"], saved["format_version"]  # format version 1
    (run / "train_config.json").write_text(json.dumps(saved))
    ts.train_specialist(cfg(dataset, run, steps=4), resume=True, progress=False)
    assert from_pretrained(run).config.text_pooling == "tokens"


def test_text_pooling_is_refused_where_it_means_nothing(dataset, tmp_path):
    from robodual.policies.specialist_policy import SpecialistPolicyConfig

    with pytest.raises(ValueError, match="text_pooling must be tokens or mean or tokens\\+mean, got 'max'"):
        cfg(dataset, tmp_path / "a", text_pooling="max")
    with pytest.raises(ValueError, match="text_pooling must be tokens for a dual specialist"):
        cfg(dataset, tmp_path / "b", text_pooling="mean", generalist=str(tmp_path / "g"))
    d = SpecialistPolicyConfig.from_dict(  # a checkpoint saved before the field: its token states, as then
        {k: v for k, v in _saved_config(dataset, tmp_path).items() if k != "text_pooling"})
    assert d.text_pooling == "tokens"
    with pytest.raises(ValueError, match="text_pooling must be one of"):
        SpecialistPolicyConfig.from_dict({**_saved_config(dataset, tmp_path), "text_pooling": "sum"})


def _saved_config(dataset, tmp_path) -> dict:
    import json

    run = tmp_path / "saved"
    if not run.exists():
        ts.train_specialist(cfg(dataset, run, steps=2), progress=False)
    return json.loads((latest_checkpoint(run) / "pretrained_model" / "config.json").read_text())


def test_a_run_started_with_relative_paths_resumes_from_anywhere_and_records_where_it_is(dataset, tmp_path,
                                                                                         monkeypatch):
    import json
    import shutil

    work = tmp_path / "work"
    work.mkdir()
    shutil.copytree(dataset, work / "data")
    monkeypatch.chdir(work)
    ts.train_specialist(cfg("data", "run", steps=2), progress=False)
    saved = json.loads((work / "run" / "train_config.json").read_text())
    assert saved["dataset"] == str(work / "data") and saved["out"] == str(work / "run")  # resolved
    # moved, and resumed from another directory with the dataset given again (it wins)
    shutil.move(str(work / "run"), str(tmp_path / "moved"))
    shutil.move(str(work / "data"), str(tmp_path / "data2"))
    monkeypatch.chdir(tmp_path)
    ts.train_specialist(cfg(str(tmp_path / "data2"), "moved", steps=4), resume=True, progress=False)
    saved = json.loads((tmp_path / "moved" / "train_config.json").read_text())
    assert saved["dataset"] == str(tmp_path / "data2") and saved["out"] == str(tmp_path / "moved")
    assert latest_checkpoint(tmp_path / "moved").name == "step-0000004"


def test_color_jitter_is_deterministic_bounded_and_off_by_default(dataset, tmp_path):
    from robodual.training.augment import color_jitter

    g = torch.Generator().manual_seed(0)
    x = torch.rand(6, 3, 8, 8, generator=g)
    assert color_jitter(x, 0.0) is x  # off: the images themselves, nothing drawn
    a = color_jitter(x, 1.0, torch.Generator().manual_seed(1))
    b = color_jitter(x, 1.0, torch.Generator().manual_seed(1))
    assert torch.equal(a, b) and a.min() >= 0 and a.max() <= 1 and (a - x).abs().max() > 0.01
    gray = x.mean(1, keepdim=True).expand(-1, 3, -1, -1).contiguous()  # no chroma: saturation and hue keep it gray
    out = color_jitter(gray, 1.0, torch.Generator().manual_seed(2))
    assert (out.max(1).values - out.min(1).values).max() < 1e-4
    # brightness alone at its bounds: one sample's mean moves by at most 20% at strength 1
    small = color_jitter(torch.full((64, 3, 2, 2), 0.5), 1.0, torch.Generator().manual_seed(3))
    assert small.mean(dim=(1, 2, 3)).sub(0.5).abs().max() <= 0.1 + 1e-6
    assert cfg(dataset, tmp_path / "a").color_jitter == 0.0
    with pytest.raises(ValueError, match="color_jitter must be a number in"):
        cfg(dataset, tmp_path / "b", color_jitter=-1)
    run = ts.train_specialist(cfg(dataset, tmp_path / "c", steps=2, color_jitter=0.5), progress=False)
    assert from_pretrained(run).config.extra["augmentation"] == {"random_shift": 1, "color_jitter": 0.5}
