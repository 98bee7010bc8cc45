"""Generalist caches with one record per (frame, training phrasing), and dual training reading them."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from helpers import CAM, write_synthetic_dataset
from robodual.data import LeRobotDataset
from robodual.data.generalist_cache import INFO_NAME, GeneralistCache
from robodual.training.cache_generalist import cache_generalist
from test_generalist_cache import FakeGeneralist

PHRASINGS = {
    "push the block": ["push the block", "shove the block", "nudge the cube forward"],
    "open the drawer": ["pull the drawer open"],  # the task string is not listed: the cache puts it first
}


def with_phrasings(src: Path, dst: Path, phrasings: dict) -> Path:
    shutil.copytree(src, dst)
    (dst / "meta" / "robodual_phrasings.json").write_text(json.dumps(phrasings))
    return dst


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("ds")
    return with_phrasings(write_synthetic_dataset(base / "plain", episodes=3, length=12), base / "ds", PHRASINGS)


@pytest.fixture(scope="module")
def all_cache(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("cache") / "all"
    gen = FakeGeneralist()
    # batches of whole frames (V = 3 records each), so no (frame, phrasing) pair is computed twice
    summary = cache_generalist(gen, "fake-0", dataset, out, batch_size=6, shard_frames=12, progress=False,
                               latents_dtype="float32", phrasings="all")
    return out, gen, summary


def test_multi_phrasing_round_trip(dataset, all_cache):
    out, gen, summary = all_cache
    cache = GeneralistCache(out)
    held = {"push the block": PHRASINGS["push the block"], "open the drawer": ["open the drawer", "pull the drawer open"]}
    assert cache.phrasings == held and cache.records_per_frame == 3
    assert (cache.total_frames, cache.total_records, len(cache)) == (36, 108, 36) and cache.complete
    assert summary["total_records"] == summary["computed_records"] == 108
    assert gen.frames == 24 * 3 + 12 * 2  # the drawer task's third slot repeats its first, computed once
    cache.check("fake-0", dataset, phrasings=held)

    ds = LeRobotDataset(dataset)
    cols = ds.load_columns([CAM, "task_index"])
    tasks = ds.frame_tasks(cols["task_index"])
    ref = FakeGeneralist()
    for f in range(36):
        texts = held[tasks[f]]
        for slot in range(3):
            want = ref.generate({CAM: torch.from_numpy(cols[CAM][f:f + 1])}, [texts[slot % len(texts)]])
            got = cache.get_numpy([f], slots=[slot])
            n = int(want.latents_mask.sum())
            np.testing.assert_array_equal(got["actions"][0], want.actions[0].numpy())
            np.testing.assert_array_equal(got["latents"][0, :n], want.latents[0].numpy())
            assert got["latents_mask"][0, :n].all() and not got["latents_mask"][0, n:].any()
            assert got["index"][0] == f * 3 + slot
    # the phrasings really give different records; slot 0 is the task string's
    a = cache.get_numpy([0, 0], slots=[0, 1])
    assert not np.array_equal(a["latents"][0], a["latents"][1])
    first = cache.get_numpy(np.arange(36))
    task_only = cache_generalist(FakeGeneralist(), "fake-0", dataset, out.parent / "task", batch_size=6,
                                 shard_frames=12, progress=False, latents_dtype="float32", phrasings="task")
    assert task_only["records_per_frame"] == 1
    second = GeneralistCache(out.parent / "task").get_numpy(np.arange(36))
    np.testing.assert_array_equal(first["actions"], second["actions"])
    with pytest.raises(IndexError, match="slots"):
        cache.get_numpy([0], slots=[3])


def test_cache_for_other_phrasings_is_refused(dataset, all_cache, tmp_path):
    out, _, _ = all_cache
    gen = FakeGeneralist()
    with pytest.raises(ValueError, match="other phrasings"):
        cache_generalist(gen, "fake-0", dataset, out, progress=False, phrasings="task")
    changed = with_phrasings(dataset, tmp_path / "changed", {**PHRASINGS, "open the drawer": ["slide the drawer out"]})
    with pytest.raises(ValueError, match="other phrasings"):
        cache_generalist(gen, "fake-0", changed, out, progress=False, phrasings="all")
    assert gen.calls == 0
    cache = GeneralistCache(out)
    cache.check("fake-0", changed)  # same frames; training with its phrasings is what is refused
    with pytest.raises(ValueError, match="other phrasings.*slide the drawer out"):
        cache.check("fake-0", changed, phrasings=LeRobotDataset(changed).phrasings())
    with pytest.raises(ValueError, match="phrasings must be one of"):
        cache_generalist(gen, "fake-0", dataset, tmp_path / "x", progress=False, phrasings="some")


def test_format_1_cache_still_loads(dataset, tmp_path):
    out = tmp_path / "old"
    cache_generalist(FakeGeneralist(), "fake-0", dataset, out, batch_size=5, shard_frames=10, progress=False,
                     phrasings="task")
    want = GeneralistCache(out).get_numpy(np.arange(36))
    info = json.loads((out / INFO_NAME).read_text())  # what version 1 wrote: no phrasings, records = frames
    for key in ("records_per_frame", "total_records", "phrasings", "phrasings_hash"):
        del info[key]
    info["format_version"] = 1
    (out / INFO_NAME).write_text(json.dumps(info))
    old = GeneralistCache(out)
    assert old.records_per_frame == 1 and old.phrasings is None and old.complete
    old.check("fake-0", dataset, phrasings={t: [t] for t in LeRobotDataset(dataset).tasks})
    got = old.get_numpy(np.arange(36), slots=np.zeros(36, dtype=np.int64))
    for k in want:
        np.testing.assert_array_equal(got[k], want[k])
    # resuming it (the task strings, as it holds) keeps it, now described as format 2
    gen = FakeGeneralist()
    s = cache_generalist(gen, "fake-0", dataset, out, batch_size=5, shard_frames=10, progress=False, phrasings="task")
    assert gen.calls == 0 and s["computed_records"] == 0
    again = GeneralistCache(out)
    assert again.info["format_version"] == 2 and again.phrasings == {t: [t] for t in LeRobotDataset(dataset).tasks}
    with pytest.raises(ValueError, match="other phrasings"):
        cache_generalist(gen, "fake-0", dataset, out, progress=False, phrasings="all")


# --- dual training ------------------------------------------------------------------------------

def _batches(dual_ds: Path, gen_run: Path, cache, seed: int, n: int = 3, augment: bool = True):
    from robodual.training.config import SpecialistTrainConfig
    from robodual.training.train_specialist import build_task

    tc = SpecialistTrainConfig(dataset=str(dual_ds), out=str(dual_ds.parent / "unused"), steps=2, batch_size=16,
                               logger="none", random_shift=0, overrides={"layers": 1, "width": 32, "heads": 2},
                               generalist=str(gen_run), cache=None if cache is None else str(cache),
                               instruction_augmentation=augment)
    task = build_task(tc, torch.device("cpu"))
    rng, g = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
    return [task.make_batch(rng, g) for _ in range(n)]


@pytest.fixture(scope="module")
def dual_phrased(dual, tmp_path_factory):
    from robodual.generalist.fingerprint import generalist_fingerprint
    from robodual.policies.generalist_policy import GeneralistPolicy

    root = tmp_path_factory.mktemp("dualphr")
    ds = with_phrasings(dual["dataset"], root / "ds", PHRASINGS)
    cache = root / "cache"
    cache_generalist(GeneralistPolicy.from_pretrained(dual["generalist"]).generalist,
                     generalist_fingerprint(dual["generalist"]), ds, cache, batch_size=12, progress=False)
    return ds, cache


def test_dual_training_reads_the_drawn_phrasings_record(dual, dual_phrased, monkeypatch):
    ds, cache = dual_phrased
    slots_seen = []
    orig_get = GeneralistCache.get

    def spy(self, indices, *, slots=None, **kw):
        slots_seen.append(None if slots is None else np.asarray(slots).copy())
        return orig_get(self, indices, slots=slots, **kw)

    monkeypatch.setattr(GeneralistCache, "get", spy)
    a = _batches(ds, dual["generalist_run"], cache, seed=3)
    drawn = np.concatenate(slots_seen)
    assert set(drawn.tolist()) == {0, 1, 2}  # push the block's three phrasings and the drawer's two
    slots_seen.clear()
    b = _batches(ds, dual["generalist_run"], cache, seed=3)
    np.testing.assert_array_equal(np.concatenate(slots_seen), drawn)  # deterministic for a seed
    for x, y in zip(a, b):
        torch.testing.assert_close(x["generalist"].latents, y["generalist"].latents, rtol=0, atol=0)
    slots_seen.clear()
    _batches(ds, dual["generalist_run"], cache, seed=4)
    assert not np.array_equal(np.concatenate(slots_seen), drawn)

    # augmentation off: the task string's record (slot 0), and the same samples as before phrasings
    slots_seen.clear()
    off = _batches(ds, dual["generalist_run"], cache, seed=3, augment=False)
    assert all((s == 0).all() for s in slots_seen)
    plain = _batches(dual["dataset"], dual["generalist_run"], dual["cache"], seed=3)
    for x, y in zip(off, plain):
        torch.testing.assert_close(x["actions"], y["actions"], rtol=0, atol=0)
        torch.testing.assert_close(x["age"], y["age"], rtol=0, atol=0)


def test_on_the_fly_runs_the_generalist_on_the_drawn_phrasing(dual, dual_phrased, monkeypatch):
    from robodual.generalist.tiny import TinyGeneralist

    ds, cache = dual_phrased
    prompts, slots_seen = [], []
    orig_gen, orig_get = TinyGeneralist.generate, GeneralistCache.get

    def gen_spy(self, images, instructions, *a, **k):
        prompts.append(list(instructions))
        return orig_gen(self, images, instructions, *a, **k)

    def get_spy(self, indices, *, slots=None, **kw):
        slots_seen.append(np.asarray(slots).copy())
        return orig_get(self, indices, slots=slots, **kw)

    monkeypatch.setattr(TinyGeneralist, "generate", gen_spy)
    monkeypatch.setattr(GeneralistCache, "get", get_spy)
    fly = _batches(ds, dual["generalist_run"], None, seed=5, n=2)
    cached = _batches(ds, dual["generalist_run"], cache, seed=5, n=2)
    held = GeneralistCache(cache).phrasings
    # the same draws give the same phrasings either way (a record's slot names its phrasing)
    assert len(prompts) == len(slots_seen) == 2
    for p, sl in zip(prompts, slots_seen):
        from_cache = [next(ps[j] for ps in held.values() if text in ps) for text, j in zip(p, sl)]
        assert from_cache == p
    assert len({t for p in prompts for t in p}) > 2  # several phrasings, not just the task strings
    for x, y in zip(fly, cached):  # and the same records (float16 in the cache)
        torch.testing.assert_close(x["generalist"].actions, y["generalist"].actions, rtol=0, atol=0)


def test_task_string_cache_gives_todays_conditioning_with_a_warning(dual, dual_phrased, tmp_path):
    ds, _ = dual_phrased
    with pytest.warns(UserWarning, match="task strings' outputs only"):
        a = _batches(ds, dual["generalist_run"], dual["cache"], seed=3)
    b = _batches(dual["dataset"], dual["generalist_run"], dual["cache"], seed=3)
    for x, y in zip(a, b):
        torch.testing.assert_close(x["generalist"].latents, y["generalist"].latents, rtol=0, atol=0)
        torch.testing.assert_close(x["actions"], y["actions"], rtol=0, atol=0)


def test_cli_phrasings_option(dual, dual_phrased, tmp_path, capsys):
    from robodual.cli.main import main

    ds, _ = dual_phrased
    args = ["cache", "generalist", "--generalist", str(dual["generalist_run"]), "--dataset", str(ds)]
    assert main([*args, "--out", str(tmp_path / "task"), "--phrasings", "task", "--batch-size", "12"]) == 0
    assert json.loads(capsys.readouterr().out)["records_per_frame"] == 1
    assert GeneralistCache(tmp_path / "task").records_per_frame == 1
    assert main([*args, "--out", str(tmp_path / "task")]) == 2  # the default, all, is another cache
    assert "other phrasings" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*args, "--out", str(tmp_path / "x"), "--phrasings", "some"])
