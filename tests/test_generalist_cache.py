"""The generalist-output cache (robodual.data.generalist_cache, robodual.training.cache_generalist)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from helpers import CAM, write_synthetic_dataset
from robodual.data.generalist_cache import INFO_NAME, GeneralistCache, GeneralistCacheWriter, dataset_fingerprint
from robodual.data import LeRobotDataset
from robodual.generalist.base import Generalist
from robodual.generalist.configuration import TinyGeneralistConfig
from robodual.records import GeneralistOutput
from robodual.training.cache_generalist import cache_generalist, generalist_fingerprint

K_G, A, D = 3, 4, 8


class FakeGeneralist(Generalist):
    """Deterministic per frame; exact small dyadic values (exact in float16 too).

    Each frame's latent length depends on its image and instruction; a batch is padded to its
    longest frame (mask False), as a real VLA pads its prompts.
    """

    def __init__(self, seed: int = 0, fail_at: int | None = None):
        super().__init__()
        self.config = TinyGeneralistConfig(action_dim=A, chunk_size=K_G, image_keys=[CAM])
        self.proj = torch.nn.Linear(2, 2)
        self.seed, self.fail_at, self.calls, self.frames = seed, fail_at, 0, 0

    @property
    def latent_dim(self) -> int:
        return D

    def compute_loss(self, batch, model=None):
        raise NotImplementedError

    def save_weights(self, directory, state_dict=None):
        raise NotImplementedError

    @classmethod
    def load(cls, config, directory, saved, device="cpu", trainable=False):
        raise NotImplementedError

    def generate(self, images, instructions) -> GeneralistOutput:
        self.calls += 1
        if self.fail_at is not None and self.calls == self.fail_at:
            raise RuntimeError("boom: simulated crash inside generate")
        img = images[CAM]
        assert img.dtype == torch.uint8 and img.ndim == 4 and img.shape[-1] == 3
        B = img.shape[0]
        assert len(instructions) == B
        self.frames += B
        b = img.to(torch.int64).sum(dim=(1, 2, 3)) % 1000  # (B,)
        inst = torch.tensor([sum(s.encode()) % 97 for s in instructions])
        n = 1 + (b % 7) + torch.tensor([len(s.split()) for s in instructions])  # 4 .. 10 tokens
        L = int(n.max())
        j = torch.arange(L)[None, :, None]
        d = torch.arange(D)[None, None, :]
        lat = ((b[:, None, None] * 7 + j * 13 + d * 3 + self.seed * 31 + inst[:, None, None]) % 251).float() / 16
        mask = torch.arange(L)[None] < n[:, None]
        lat = lat * mask[..., None]
        t = torch.arange(K_G)[None, :, None]
        a = torch.arange(A)[None, None, :]
        act = (((b[:, None, None] + t * 5 + a * 11 + self.seed) % 17) - 8).float() / 8
        return GeneralistOutput(actions=act, latents=lat, latents_mask=mask)


def reference(ds_root: Path, gen: FakeGeneralist) -> list[GeneralistOutput]:
    """The generalist run frame by frame (no batching, no cache)."""
    ds = LeRobotDataset(ds_root)
    cols = ds.load_columns([CAM, "task_index"])
    tasks = ds.frame_tasks(cols["task_index"])
    return [gen.generate({CAM: torch.from_numpy(cols[CAM][i : i + 1])}, [tasks[i]]) for i in range(len(tasks))]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return write_synthetic_dataset(tmp_path_factory.mktemp("ds") / "ds", episodes=3, length=12)


@pytest.fixture(scope="module")
def full_cache(dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cache") / "c"
    cache_generalist(FakeGeneralist(), "fake-0", dataset, out, batch_size=5, shard_frames=10, progress=False,
                     latents_dtype="float32")
    return out


def test_round_trip_exact_and_padding(dataset, full_cache):
    ref = reference(dataset, FakeGeneralist())
    cache = GeneralistCache(full_cache)
    assert cache.complete and len(cache) == 36 == cache.total_frames
    assert (cache.k_g, cache.action_dim, cache.latent_dim, cache.latents_dtype) == (K_G, A, D, "float32")
    lengths = [int(r.latents_mask.sum()) for r in ref]
    assert len(set(lengths)) > 2  # the lengths really vary
    assert cache.max_latents == max(lengths)
    info = json.loads((full_cache / INFO_NAME).read_text())
    assert [(s["start"], s["stop"]) for s in info["shards"]] == [(0, 10), (10, 20), (20, 30), (30, 36)]
    assert len({s["latents_len"] for s in info["shards"]}) > 1  # shards padded to different lengths
    cache.check("fake-0", dataset)

    out = cache.get(np.arange(36))
    assert out.actions.dtype == torch.float32 and out.latents.dtype == torch.float32
    assert out.latents_mask.dtype == torch.bool
    assert out.latents.shape == (36, cache.max_latents, D)
    for i, r in enumerate(ref):
        n = lengths[i]
        torch.testing.assert_close(out.actions[i], r.actions[0], rtol=0, atol=0)
        torch.testing.assert_close(out.latents[i, :n], r.latents[0], rtol=0, atol=0)
        assert out.latents_mask[i, :n].all() and not out.latents_mask[i, n:].any()
        assert (out.latents[i, n:] == 0).all()


def test_lookup_arbitrary_indices(dataset, full_cache):
    cache = GeneralistCache(full_cache)
    full = cache.get_numpy(np.arange(36))
    rng = np.random.default_rng(0)
    idx = rng.integers(0, 36, size=64)  # unsorted, repeated, spanning every shard
    got = cache.get_numpy(idx)
    for k in ("actions", "latents", "latents_mask"):
        np.testing.assert_array_equal(got[k], full[k][idx])
    np.testing.assert_array_equal(got["index"], idx)
    one = cache.get_numpy([31])  # a single shard, shorter than max_latents
    np.testing.assert_array_equal(one["latents"], full["latents"][[31]])

    trimmed = cache.get([3, 4], trim=True)
    n = int(trimmed.latents_mask.sum(1).max())
    assert trimmed.latents.shape == (2, n, D) and trimmed.latents_mask[:, -1].any()
    np.testing.assert_array_equal(trimmed.latents.numpy(), full["latents"][[3, 4], :n])

    # (episode_index, frame_index) -> global index: episodes of 12 frames, in order
    np.testing.assert_array_equal(cache.global_index([0, 1, 2, 2], [0, 5, 0, 11]), [0, 17, 24, 35])
    with pytest.raises(IndexError):
        cache.global_index(1, 12)
    with pytest.raises(IndexError):
        cache.global_index(7, 0)
    with pytest.raises(IndexError, match="not in the cache"):
        cache.get([0, 36])
    with pytest.raises(IndexError):
        cache.get([-1])

    # the reader pickles without its maps (DataLoader workers) and works after
    clone = pickle.loads(pickle.dumps(cache))
    np.testing.assert_array_equal(clone.get_numpy(idx)["latents"], got["latents"])
    assert len(pickle.dumps(cache)) < 20_000


def test_float16_storage(dataset, tmp_path):
    out = tmp_path / "c16"
    summary = cache_generalist(FakeGeneralist(), "fake-0", dataset, out, batch_size=8, shard_frames=16,
                               progress=False)
    assert summary["latents_dtype"] == "float16" and summary["computed_records"] == 36
    ref = reference(dataset, FakeGeneralist())
    got = GeneralistCache(out).get(np.arange(36), latents_dtype=torch.float32)
    assert got.latents.dtype == torch.float32
    for i, r in enumerate(ref):
        n = r.latents.shape[1]
        torch.testing.assert_close(got.latents[i, :n], r.latents[0].half().float(), rtol=0, atol=0)
    assert GeneralistCache(out).get([0]).latents.dtype == torch.float16

    # values beyond float16's range are refused with a hint
    w = GeneralistCacheWriter(tmp_path / "big", generalist_fingerprint="x", dataset=dataset)
    with pytest.raises(ValueError, match="float32"):
        w.add(torch.zeros(1, K_G, A), torch.full((1, 2, D), 1e6), torch.ones(1, 2, dtype=torch.bool))


def test_interrupted_run_resumes_identically(dataset, full_cache, tmp_path):
    out = tmp_path / "c"
    # batches of 4 in shards of 8: the 5th call fails with shards [0, 8) and [8, 16) committed
    crashing = FakeGeneralist(fail_at=5)
    with pytest.raises(RuntimeError, match="boom"):
        cache_generalist(crashing, "fake-0", dataset, out, batch_size=4, shard_frames=8, progress=False,
                         latents_dtype="float32")
    info = json.loads((out / INFO_NAME).read_text())
    assert not info["complete"] and [(s["start"], s["stop"]) for s in info["shards"]] == [(0, 8), (8, 16)]
    assert sorted(p.name for p in out.iterdir()) == [INFO_NAME, "shard-00000.safetensors", "shard-00001.safetensors"]
    partial = GeneralistCache(out)
    assert len(partial) == 16 and not partial.complete
    with pytest.raises(ValueError, match="incomplete"):
        partial.check("fake-0", dataset)

    with pytest.raises(ValueError, match="stores latents as float32"):
        cache_generalist(FakeGeneralist(), "fake-0", dataset, out, batch_size=4, shard_frames=8, progress=False,
                         latents_dtype="float16")

    # what a kill between a shard's os.replace and the info update (or mid-write) leaves behind
    (out / "shard-00002.safetensors").write_bytes(b"half")
    (out / ".shard-00003.safetensors.123.abc.tmp").write_bytes(b"half")

    gen = FakeGeneralist()
    summary = cache_generalist(gen, "fake-0", dataset, out, batch_size=4, shard_frames=8, progress=False)
    assert (summary["skipped_records"], summary["computed_records"]) == (16, 20)
    assert gen.frames == 20 and gen.calls == 5  # only the missing frames were run
    assert not (out / ".shard-00003.safetensors.123.abc.tmp").exists()

    # identical to an uninterrupted run with the same settings, file for file
    ref = tmp_path / "ref"
    cache_generalist(FakeGeneralist(), "fake-0", dataset, ref, batch_size=4, shard_frames=8, progress=False,
                     latents_dtype="float32")
    names = sorted(p.name for p in ref.iterdir())
    assert names == sorted(p.name for p in out.iterdir())
    assert (out / INFO_NAME).read_bytes() == (ref / INFO_NAME).read_bytes()
    for name in names[1:]:  # safetensors' header order is not deterministic: compare the tensors
        x, y = load_file(out / name), load_file(ref / name)
        assert sorted(x) == sorted(y)
        for k in x:
            assert x[k].dtype == y[k].dtype and np.array_equal(x[k], y[k]), (name, k)
    # and the same records as the cache made with other batch/shard sizes
    a, b = GeneralistCache(out).get_numpy(np.arange(36)), GeneralistCache(full_cache).get_numpy(np.arange(36))
    for k in ("actions", "latents", "latents_mask"):
        np.testing.assert_array_equal(a[k], b[k])

    # resuming a complete cache runs nothing
    idle = FakeGeneralist()
    mtime = (out / INFO_NAME).stat().st_mtime_ns
    s = cache_generalist(idle, "fake-0", dataset, out, batch_size=4, shard_frames=8, progress=False)
    assert idle.calls == 0 and s["computed_records"] == 0 and s["skipped_records"] == 36
    assert (out / INFO_NAME).stat().st_mtime_ns == mtime
    # resume=False recomputes it
    again = FakeGeneralist()
    cache_generalist(again, "fake-0", dataset, out, batch_size=4, shard_frames=8, progress=False, resume=False)
    assert again.frames == 36


def _snapshot(d: Path) -> dict:
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(d.iterdir())}


def test_refuses_other_generalist_or_dataset(dataset, full_cache, tmp_path):
    before = _snapshot(full_cache)
    gen = FakeGeneralist(seed=1)
    with pytest.raises(ValueError, match="another generalist"):
        cache_generalist(gen, "fake-1", dataset, full_cache, progress=False)
    other = write_synthetic_dataset(tmp_path / "other", episodes=3, length=12, seed=5)
    with pytest.raises(ValueError, match="another dataset"):
        cache_generalist(gen, "fake-0", other, full_cache, progress=False)
    with pytest.raises(ValueError, match="another dataset"):
        cache_generalist(gen, "fake-0", other, full_cache, progress=False, resume=False)
    assert gen.calls == 0
    assert _snapshot(full_cache) == before  # nothing touched

    cache = GeneralistCache(full_cache)
    with pytest.raises(ValueError, match="another generalist"):
        cache.check("fake-1", dataset)
    with pytest.raises(ValueError, match="another dataset"):
        cache.check("fake-0", other)
    with pytest.raises(ValueError, match="total_frames"):
        cache.check("fake-0", write_synthetic_dataset(tmp_path / "longer", episodes=3, length=13))
    cache.check("fake-0", LeRobotDataset(dataset))

    # a non-empty folder that is no cache is never written into
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty"):
        cache_generalist(gen, "fake-0", dataset, foreign, progress=False)
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]

    # a generalist reading a camera the dataset lacks
    bad = FakeGeneralist()
    bad.config.image_keys = ["observation.images.wrist"]
    with pytest.raises(ValueError, match="cameras"):
        cache_generalist(bad, "fake-0", dataset, tmp_path / "new", progress=False)
    assert not (tmp_path / "new").exists()


def test_copied_dataset_keeps_fingerprint(dataset, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(dataset, copy)
    a, b = dataset_fingerprint(dataset), dataset_fingerprint(copy)
    assert a["hash"] == b["hash"] and a["root"] != b["root"]


def test_generalist_fingerprint(tmp_path):
    d = tmp_path / "gen"
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"backend": "tiny", "width": 64}))
    (d / "model.safetensors").write_bytes(b"\x00" * 1000)
    (d / "adapter").mkdir()
    (d / "adapter" / "adapter_model.safetensors").write_bytes(b"\x01" * 10)
    fp = generalist_fingerprint(d)
    assert fp.startswith("sha256:") and fp == generalist_fingerprint(d)
    (d / "config.json").write_text(json.dumps({"width": 64, "backend": "tiny"}, indent=4))  # same config
    (d / ".lock").write_text("x")  # hidden files do not count
    assert generalist_fingerprint(d) == fp
    (d / "adapter" / "adapter_model.safetensors").write_bytes(b"\x01" * 9 + b"\x02")
    assert generalist_fingerprint(d) != fp
    (d / "adapter" / "adapter_model.safetensors").write_bytes(b"\x01" * 10)
    (d / "config.json").write_text(json.dumps({"backend": "tiny", "width": 65}))
    assert generalist_fingerprint(d) != fp
    with pytest.raises(ValueError, match="config.json"):
        generalist_fingerprint(d / "adapter")
    with pytest.raises(ValueError, match="not a directory"):
        generalist_fingerprint(d / "model.safetensors")


def test_generalist_fingerprint_ignores_the_model_card_and_honours_its_pin(tmp_path):
    d = tmp_path / "gen"
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"backend": "tiny"}))
    (d / "model.safetensors").write_bytes(b"\x00" * 100)
    fp = generalist_fingerprint(d)
    (d / "README.md").write_text("# a card\nprose that gets edited")
    (d / "card.json").write_text(json.dumps({"name": "gen", "generalist_only": {"pc_success": 13.3}}))
    assert generalist_fingerprint(d) == fp  # the card is not what the generalist computes
    (d / "card.json").write_text(json.dumps({"fingerprint_pin": {"files": fp, "fingerprint": "sha256:old"}}))
    assert generalist_fingerprint(d) == "sha256:old"
    (d / "model.safetensors").write_bytes(b"\x00" * 99 + b"\x01")  # new weights: the pin no longer applies
    assert generalist_fingerprint(d) not in (fp, "sha256:old")


def test_shipped_generalist_keeps_the_fingerprint_its_results_were_recorded_under():
    from robodual.policies.shipped import shipped_policy_dir

    # experiments/results/*/ hash their fine-tuning steps with it; a new value would stale them all
    assert generalist_fingerprint(shipped_policy_dir("tiny-mt50")) == (
        "sha256:e4610293701beb2c16fe911655a8606844a6a7135ee7d4222c2e84c5dddc9a69")
