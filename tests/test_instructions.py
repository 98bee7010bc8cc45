"""Instruction robustness: training phrasings (disjoint from the held-out paraphrases), their
storage in the dataset (meta/robodual_phrasings.json), and instruction augmentation in training."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import write_synthetic_dataset
from safetensors.torch import load_file

from robodual.data import LeRobotDataset, LeRobotDatasetWriter
from robodual.data.lerobot.reader import PHRASINGS_META
from robodual.envs import env_module, resolve_tasks
from robodual.envs.instructions import (
    heldout_phrasings,
    instruction_for,
    training_phrasings,
)
from robodual.training.checkpoint import latest_checkpoint
from robodual.training.config import GeneralistTrainConfig, SpecialistTrainConfig

SIM_TASKS = [("metaworld", t) for t in resolve_tasks("metaworld", "mt50")] + \
            [("aloha", t) for t in resolve_tasks("aloha", "all")]
TASKS = ["push the block", "open the drawer"]  # the synthetic dataset's task strings
PHRASED = {"push the block": ["push the block", "shove the block", "slide the block along"],
           "open the drawer": ["open the drawer", "pull the drawer out"]}


def _norm(s: str) -> str:
    return s.strip().lower()


# ---------------------------------------------------------------------------------- the tables
def test_52_tasks_have_at_least_4_training_phrasings_disjoint_from_every_heldout_paraphrase():
    assert len(SIM_TASKS) == 52
    heldout = {_norm(p) for env, t in SIM_TASKS for p in heldout_phrasings(env, t)}
    seen: dict[str, str] = {}
    for env, task in SIM_TASKS:
        train = training_phrasings(env, task)
        assert len(train) >= 4, task
        assert all(isinstance(p, str) and p.strip() == p and p for p in train), task
        assert len({_norm(p) for p in train}) == len(train), task  # no duplicates
        assert train[0] == env_module(env).instruction_for(task), task  # the training instruction (the dataset's task string) first
        assert len(heldout_phrasings(env, task)) >= 3, task
        overlap = {_norm(p) for p in train} & heldout
        assert not overlap, (task, overlap)
        for p in train:  # a phrasing names one task only
            assert seen.setdefault(_norm(p), task) == task, (p, task, seen[_norm(p)])
    assert training_phrasings("metaworld", "drawer-open-v3") == training_phrasings("metaworld", "drawer-open")


# ---------------------------------------------------------------------------------- the dataset
@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    """A dataset as collected before phrasings existed: no meta/robodual_phrasings.json."""
    return write_synthetic_dataset(tmp_path_factory.mktemp("plain") / "ds")


@pytest.fixture(scope="module")
def phrased(tmp_path_factory):
    """The same data with the file a user would write by hand for their own dataset."""
    root = write_synthetic_dataset(tmp_path_factory.mktemp("phrased") / "ds")
    (root / "meta" / f"{PHRASINGS_META}.json").write_text(
        json.dumps({**PHRASED, "a task it does not have": ["ignored"]}))
    return root


def test_reader_defaults_to_the_task_string_and_reads_the_file(plain, phrased, tmp_path):
    assert not (plain / "meta" / f"{PHRASINGS_META}.json").exists()
    assert LeRobotDataset(plain).phrasings() == {t: [t] for t in TASKS}
    assert LeRobotDataset(phrased).phrasings() == PHRASED
    # a file naming only some tasks; duplicates dropped; bad files are clear errors
    import shutil

    root = shutil.copytree(plain, tmp_path / "partial")
    path = root / "meta" / f"{PHRASINGS_META}.json"
    path.write_text(json.dumps({"open the drawer": ["open the drawer", "yank it open", "open the drawer"]}))
    assert LeRobotDataset(root).phrasings() == {"push the block": ["push the block"],
                                                "open the drawer": ["open the drawer", "yank it open"]}
    for bad in (["x"], {"open the drawer": "one string"}, {"open the drawer": []}, {"open the drawer": [""]}):
        path.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=PHRASINGS_META):
            LeRobotDataset(root).phrasings()


def test_collect_stores_the_training_phrasings(tmp_path):
    from robodual.envs.collect import _register_phrasings, collect

    out = tmp_path / "ds"
    collect("metaworld", ["handle-press"], 1, image_size=16, cameras=["topview"], out=out, use_videos=False,
            progress=False)
    ds = LeRobotDataset(out)
    task = instruction_for("handle-press")
    assert ds.tasks == [task]
    stored = json.loads((out / "meta" / f"{PHRASINGS_META}.json").read_text())
    assert stored == {task: training_phrasings("metaworld", "handle-press")}
    assert ds.phrasings() == stored
    # an entry already in the file (edited by a user) is kept
    features = {k: v for k, v in ds.features.items()
                if k not in ("timestamp", "frame_index", "episode_index", "index", "task_index")}
    w = LeRobotDatasetWriter.create(out, fps=ds.fps, features=features, resume=True, use_videos=False)
    w.write_extra(PHRASINGS_META, {task: [task, "my own words"]})
    _register_phrasings(w, "metaworld", "handle-press", task)
    _register_phrasings(w, "metaworld", "drawer-open", instruction_for("drawer-open"))
    w.close()
    assert LeRobotDataset(out).read_extra(PHRASINGS_META) == {
        task: [task, "my own words"], instruction_for("drawer-open"): training_phrasings("metaworld", "drawer-open")}


# ---------------------------------------------------------------------------------- training
TINY = {"layers": 1, "width": 32, "heads": 2}
GEN_TINY = {"layers": 1, "width": 32, "heads": 2, "vision_layers": 1, "patch_size": 8, "text_max_tokens": 8}


def spec_cfg(dataset, out, **kw) -> SpecialistTrainConfig:
    return SpecialistTrainConfig(dataset=str(dataset), out=str(out), steps=2, batch_size=4, save_every=2,
                                 logger="none", random_shift=1, overrides=dict(TINY), **kw)


def gen_cfg(dataset, out, **kw) -> GeneralistTrainConfig:
    return GeneralistTrainConfig(dataset=str(dataset), out=str(out), steps=2, batch_size=4, save_every=2,
                                 logger="none", random_shift=1, chunk_size=3, overrides=dict(GEN_TINY), **kw)


def weights(run: Path) -> dict:
    return load_file(str(latest_checkpoint(run) / "pretrained_model" / "model.safetensors"))


def test_config_field_and_flag():
    from robodual.cli.main import build_parser

    assert SpecialistTrainConfig(dataset="d", out="o").instruction_augmentation is True
    with pytest.raises(ValueError, match="instruction_augmentation"):
        SpecialistTrainConfig(dataset="d", out="o", instruction_augmentation="yes")
    a = build_parser().parse_args(["train", "specialist", "--dataset", "d", "--out", "o",
                                   "--no-instruction-augmentation"])
    assert a.instruction_augmentation is False


def test_without_phrasings_augmentation_trains_bit_identically(plain, tmp_path):
    """A dataset with one phrasing per task (no file): augmentation on = off = today's training."""
    from robodual.training.train_specialist import train_specialist

    train_specialist(spec_cfg(plain, tmp_path / "on"), progress=False)
    train_specialist(spec_cfg(plain, tmp_path / "off", instruction_augmentation=False), progress=False)
    a, b = weights(tmp_path / "on"), weights(tmp_path / "off")
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)


def _batches(build_task, tc, n=3):
    task = build_task(tc, torch.device("cpu"))
    out = []
    for step in range(n):
        rng = np.random.default_rng([tc.seed, 0, step])
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        out.append((task.make_batch(rng, gen), rng.integers(2**62)))
    return out


@pytest.mark.parametrize("trainer", ["specialist", "generalist"])
def test_make_batch_draws_phrasings_only_when_there_are_several(trainer, plain, phrased, tmp_path):
    if trainer == "specialist":
        from robodual.training.train_specialist import build_task
        make = spec_cfg
    else:
        from robodual.training.train_generalist import build_task
        make = gen_cfg
    base = _batches(build_task, make(plain, tmp_path / "a", instruction_augmentation=False))
    # augmentation on, one phrasing per task: the same batches and the same random stream after them
    same = _batches(build_task, make(plain, tmp_path / "b"))
    # phrasings but augmentation off: the task strings, the same stream
    off = _batches(build_task, make(phrased, tmp_path / "c", instruction_augmentation=False))
    for (b0, r0), (b1, r1), (b2, r2) in zip(base, same, off):
        assert b0["instructions"] == b1["instructions"] == b2["instructions"]
        assert r0 == r1 == r2
        assert set(b0["instructions"]) <= set(TASKS)
        torch.testing.assert_close(b0["actions"], b1["actions"], rtol=0, atol=0)
    # phrasings, augmentation on: each sample's instruction is one of its task's phrasings, drawn
    # after the sampler's draws (the data of the batch is unchanged)
    on = _batches(build_task, make(phrased, tmp_path / "d"), n=8)
    used = set()
    for (b0, _), (b1, _) in zip(base, on):
        torch.testing.assert_close(b0["actions"], b1["actions"], rtol=0, atol=0)
        for task, text in zip(b0["instructions"], b1["instructions"]):
            assert text in PHRASED[task]
    for b, _ in on:
        used.update(b["instructions"])
    assert len(used) > len(TASKS)  # other phrasings than the task strings were drawn
