"""The on-disk frame store (robodual.data.frame_store): identical frames to the in-memory path,
reuse and rebuild, reads of only the frames a batch needs, and the rank shards of the sampler."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import CAM as IMG_CAM
from helpers import write_synthetic_dataset
from test_dataset import CAM, build_lerobot_style_dataset, make_episode, make_features, write_dataset

from robodual.data import LeRobotDataset, LeRobotDatasetWriter
from robodual.data.frame_store import fallback_dir, open_frame_store, store_path
from robodual.data.sampler import ChunkSampler, shard_range

SAMPLER_KEYS = [CAM, "observation.state", "action", "episode_index", "task_index"]


def _committed_keys(store: Path) -> list[str]:
    return sorted(p.stem for p in store.glob("*.json"))


@pytest.mark.parametrize("layout", ["video", "image", "lerobot-packed"])
def test_store_frames_are_bit_identical_to_load_columns(tmp_path, layout):
    root = tmp_path / "ds"
    if layout == "lerobot-packed":
        build_lerobot_style_dataset(root)
    else:
        write_dataset(root, dtype=layout)
    ds = LeRobotDataset(root)
    expected = ds.load_columns([CAM])[CAM]
    store = open_frame_store(ds, [CAM], progress=False)
    assert store.path.parent == root / ".robodual" and _committed_keys(store.path) == [CAM]
    col = store[CAM]
    assert col.shape == expected.shape and len(col) == ds.num_frames
    np.testing.assert_array_equal(col[np.arange(ds.num_frames)], expected)
    idx = np.array([[5, 0], [ds.num_frames - 1, 5], [-1, 3]])  # any shape, repeats, negative
    np.testing.assert_array_equal(col[idx], expected[idx])
    np.testing.assert_array_equal(col[3], expected[3])
    with pytest.raises(IndexError, match="out of range"):
        col[np.array([ds.num_frames])]
    # a sampler over the store gathers exactly what it gathers in memory
    mem = ChunkSampler(ds.load_columns(SAMPLER_KEYS), image_keys=[CAM], chunk_size=4)
    disk_cols = {**ds.load_columns(SAMPLER_KEYS[1:]), CAM: col}
    disk = ChunkSampler(disk_cols, image_keys=[CAM], chunk_size=4)
    a, b = mem.sample(16, np.random.default_rng(3)), disk.sample(16, np.random.default_rng(3))
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_store_is_reused_then_rebuilt_when_the_dataset_changes(tmp_path):
    root = tmp_path / "ds"
    write_dataset(root, n=2)
    store = open_frame_store(LeRobotDataset(root), [CAM], progress=False)
    data = store.path / f"{CAM}.u8"
    first = data.stat()
    again = open_frame_store(LeRobotDataset(root), [CAM], progress=False)
    assert again.path == store.path and data.stat().st_ino == first.st_ino
    assert data.stat().st_mtime_ns == first.st_mtime_ns  # reused, not rewritten

    w = LeRobotDatasetWriter.create(root, fps=10, features=make_features(), resume=True, pix_fmt="yuv444p")
    w.add_episode(make_episode(6, 7), "push the block")
    w.close()
    ds = LeRobotDataset(root)
    new = open_frame_store(ds, [CAM], progress=False)
    assert new.path != store.path and new.path == store_path(ds)
    assert [p.name for p in (root / ".robodual").glob("frames-*")] == [new.path.name]  # the stale one is gone
    np.testing.assert_array_equal(new[CAM][np.arange(ds.num_frames)], ds.load_columns([CAM])[CAM])
    # the old store's reader keeps reading what it opened (an open file outlives its removal)
    assert store[CAM][np.arange(3)].shape == (3, 32, 32, 3)


def test_truncated_or_foreign_store_is_rebuilt_not_used(tmp_path):
    root = tmp_path / "ds"
    write_dataset(root, n=2)
    ds = LeRobotDataset(root)
    expected = ds.load_columns([CAM])[CAM]
    store = open_frame_store(ds, [CAM], progress=False)
    data, meta = store.path / f"{CAM}.u8", store.path / f"{CAM}.json"
    with open(data, "r+b") as f:
        f.truncate(data.stat().st_size - 100)
    with pytest.warns(UserWarning, match="rebuilding.*bytes"):
        again = open_frame_store(ds, [CAM], progress=False)
    np.testing.assert_array_equal(again[CAM][np.arange(ds.num_frames)], expected)
    meta.write_text("{half")
    with pytest.warns(UserWarning, match="rebuilding.*unreadable"):
        again = open_frame_store(ds, [CAM], progress=False)
    np.testing.assert_array_equal(again[CAM][np.arange(ds.num_frames)], expected)


def test_build_killed_half_way_is_never_read_and_is_rebuilt(tmp_path):
    root = tmp_path / "ds"
    write_dataset(root)
    script = textwrap.dedent(f"""
        import os, signal
        from robodual.data import LeRobotDataset
        from robodual.data import frame_store

        real = LeRobotDataset.iter_frames
        def dying(self, key, rows=256):
            for n, item in enumerate(real(self, key, rows)):
                if n == 1:  # one episode written, then killed
                    os.kill(os.getpid(), signal.SIGKILL)
                yield item
        LeRobotDataset.iter_frames = dying
        frame_store.open_frame_store(LeRobotDataset({str(root)!r}), [{CAM!r}], progress=False)
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.returncode == -9, r.stderr[-2000:]
    ds = LeRobotDataset(root)
    path = store_path(ds)
    assert _committed_keys(path) == [] and not (path / f"{CAM}.u8").exists()
    assert list(path.glob(".*.tmp"))  # the half-written file, under its temporary name only
    store = open_frame_store(ds, [CAM], progress=False)
    assert not list(path.glob(".*.tmp"))
    np.testing.assert_array_equal(store[CAM][np.arange(ds.num_frames)], ds.load_columns([CAM])[CAM])


def _rchar() -> int:
    for line in Path("/proc/self/io").read_text().splitlines():
        if line.startswith("rchar:"):
            return int(line.split()[1])
    raise AssertionError("no rchar in /proc/self/io")


@pytest.mark.skipif(not Path("/proc/self/io").exists(), reason="needs Linux /proc")
def test_gather_reads_only_the_frames_it_returns_and_maps_nothing(tmp_path):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=20, length=20, size=32)  # 400 frames, 1.2 MB
    ds = LeRobotDataset(root)
    col = open_frame_store(ds, [IMG_CAM], progress=False)[IMG_CAM]
    frame = 32 * 32 * 3
    col[np.array([0])]  # warm up whatever a first call does
    before = _rchar()
    out = col[np.array([7, 350, 123, 7])]
    read = _rchar() - before
    assert out.shape == (4, 32, 32, 3)
    assert 4 * frame <= read < 4 * frame + 4096  # its frames, not the file (400 frames)
    maps = Path("/proc/self/maps").read_text()
    assert str(col.path) not in maps  # read into owned buffers: the store is not memory-mapped
    assert out.flags.owndata or out.base is not None and out.base.flags.owndata


def test_unwritable_store_place_is_a_clear_error(tmp_path):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=2, length=5)
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(ValueError, match="frame_store_dir.*frame_store: memory"):
        open_frame_store(LeRobotDataset(root), [IMG_CAM], blocker / "stores", progress=False)
    with pytest.raises(ValueError, match="not an image or video feature"):
        open_frame_store(LeRobotDataset(root), ["action"], progress=False)


def test_unwritable_dataset_directory_falls_back_to_the_user_cache(tmp_path, monkeypatch):
    """A dataset whose own directory cannot hold the store (here its `.robodual` place is a file,
    which blocks even root; a read-only mount acts the same) keeps its frames in the user cache
    directory, with a warning naming it, and reads the same frames as the in-memory path."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    root = write_synthetic_dataset(tmp_path / "ds", episodes=2, length=5)
    (Path(root) / ".robodual").write_text("not a directory")
    ds = LeRobotDataset(root)
    with pytest.warns(UserWarning, match="cannot be written.*frame_store_dir"):
        store = open_frame_store(ds, [IMG_CAM], progress=False)
    assert store.path.parent == fallback_dir(ds)
    assert str(store.path).startswith(str(tmp_path / "cache" / "robodual" / "frames"))
    np.testing.assert_array_equal(store[IMG_CAM][np.arange(ds.num_frames)], ds.load_columns([IMG_CAM])[IMG_CAM])
    other = write_synthetic_dataset(tmp_path / "ds2", episodes=1, length=5)
    assert fallback_dir(LeRobotDataset(other)) != fallback_dir(ds)  # one place per dataset


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_read_only_dataset_directory_falls_back(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    root = Path(write_synthetic_dataset(tmp_path / "ds", episodes=2, length=5))
    root.chmod(0o555)
    try:
        with pytest.warns(UserWarning, match="cannot be written"):
            store = open_frame_store(LeRobotDataset(root), [IMG_CAM], progress=False)
        assert store.path.parent == fallback_dir(LeRobotDataset(root))
    finally:
        root.chmod(0o755)


def test_shards_are_disjoint_balanced_and_cover_every_frame():
    for n, world in [(10, 1), (10, 3), (9236, 4), (5, 5)]:
        shards = [shard_range(n, r, world) for r in range(world)]
        assert shards[0][0] == 0 and shards[-1][1] == n
        assert all(a[1] == b[0] for a, b in zip(shards, shards[1:]))
        sizes = [hi - lo for lo, hi in shards]
        assert max(sizes) - min(sizes) <= 1 and min(sizes) >= 1
    with pytest.raises(ValueError, match="fewer than the 4 processes"):
        shard_range(3, 0, 4)
    with pytest.raises(ValueError, match="rank"):
        shard_range(10, 2, 2)


def test_sampler_draws_from_its_rank_shard_and_one_process_draws_as_before():
    ep = np.repeat(np.arange(10), 10)
    cols = {"img": np.zeros((100, 1, 1, 3), np.uint8), "s": np.zeros((100, 2), np.float32),
            "a": np.zeros((100, 2), np.float32), "episode_index": ep, "task_index": ep % 2}
    one = ChunkSampler(cols, image_keys=["img"], state_key="s", action_key="a")
    np.testing.assert_array_equal(one.draw(50, np.random.default_rng(1)),
                                  np.random.default_rng(1).integers(0, 100, size=50))
    seen = []
    for rank in range(3):
        s = ChunkSampler(cols, image_keys=["img"], state_key="s", action_key="a", rank=rank, world_size=3)
        lo, hi = s.shard
        idx = s.sample(1000, np.random.default_rng(rank))["frame"]
        assert lo <= idx.min() and idx.max() < hi and len(set(idx.tolist())) == hi - lo  # all of it, nothing else
        seen.append((lo, hi))
    assert seen == [(0, 33), (33, 66), (66, 100)]


def _batches(build_task, tc, n=2):
    task = build_task(tc, torch.device("cpu"))
    out = []
    for step in range(n):
        rng = np.random.default_rng([tc.seed, 0, step])
        gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        out.append(task.make_batch(rng, gen))
    return out


def _assert_same(a, b, where=""):
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _assert_same(a[k], b[k], f"{where}.{k}")
    elif torch.is_tensor(a):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=where)
    else:
        assert a == b, where


@pytest.mark.parametrize("trainer", ["specialist", "generalist"])
def test_trainers_make_identical_batches_from_disk_and_memory(trainer, tmp_path):
    from robodual.training.config import GeneralistTrainConfig, SpecialistTrainConfig

    root = write_synthetic_dataset(tmp_path / "ds")
    if trainer == "specialist":
        from robodual.training.train_specialist import build_task
        make = lambda **kw: SpecialistTrainConfig(
            dataset=str(root), out=str(tmp_path / "run"), batch_size=6, logger="none", random_shift=1,
            overrides={"layers": 1, "width": 32, "heads": 2}, **kw)
    else:
        from robodual.training.train_generalist import build_task
        make = lambda **kw: GeneralistTrainConfig(
            dataset=str(root), out=str(tmp_path / "run"), batch_size=6, logger="none", random_shift=1, chunk_size=3,
            overrides={"width": 32, "layers": 1, "heads": 2, "vision_layers": 1, "patch_size": 8, "text_max_tokens": 8},
            **kw)
    memory = _batches(build_task, make(frame_store="memory"))
    disk = _batches(build_task, make(frame_store_dir=str(tmp_path / "stores")))  # "disk" is the default
    assert list((tmp_path / "stores").glob("frames-*"))
    assert not (root / ".robodual").exists()  # a chosen place is used instead of the dataset's
    for a, b in zip(memory, disk):
        _assert_same(a, b)


def test_frame_store_config_is_validated():
    from robodual.training.config import SpecialistTrainConfig

    assert SpecialistTrainConfig(dataset="d", out="o").frame_store == "disk"
    with pytest.raises(ValueError, match="frame_store must be disk or memory, got 'ram'"):
        SpecialistTrainConfig(dataset="d", out="o", frame_store="ram")
    with pytest.raises(ValueError, match="frame_store_dir must be a directory path"):
        SpecialistTrainConfig(dataset="d", out="o", frame_store_dir="")
