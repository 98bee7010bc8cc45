"""LeRobot v3.0 dataset writing/reading (robodual.data)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from robodual.data import LeRobotDataset, LeRobotDatasetWriter, NormStats, aggregate_stats, compute_stats
from robodual.data.lerobot import layout, schema, writer

FPS = 10
H = W = 32
CAM = "observation.images.corner2"


def make_features(dtype: str = "video") -> dict:
    return {
        CAM: {"dtype": dtype, "shape": [H, W, 3], "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": [4], "names": ["x", "y", "z", "gripper"]},
        "action": {"dtype": "float32", "shape": [4], "names": ["dx", "dy", "dz", "grip"]},
    }


def make_images(T: int, seed: int) -> np.ndarray:
    """Smooth frames whose brightness changes every frame (a frame shift would be a large error)."""
    yy, xx = np.mgrid[0:H, 0:W]
    frames = np.empty((T, H, W, 3), np.uint8)
    for t in range(T):
        base = 20 + 9 * t + 40 * seed
        frames[t, ..., 0] = np.clip(base + 2 * xx, 0, 255)
        frames[t, ..., 1] = np.clip(base + 2 * yy, 0, 255)
        frames[t, ..., 2] = np.clip(200 - base // 2 + xx // 4, 0, 255)
        cx = (3 * t + 5 * seed) % (W - 4)
        frames[t, 10:14, cx : cx + 4] = (250, 30, 30)  # small marker
    return frames


def make_episode(T: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {
        CAM: make_images(T, seed),
        "observation.state": rng.normal(size=(T, 4)).astype(np.float32),
        "action": rng.uniform(-1, 1, size=(T, 4)).astype(np.float32),
    }


EPISODES = [(12, "reach the goal"), (9, "push the block"), (15, "reach the goal")]


def write_dataset(root: Path, n: int = 3, dtype: str = "video", **kw) -> list[dict]:
    eps = [make_episode(EPISODES[i][0], i) for i in range(n)]
    w = LeRobotDatasetWriter.create(root, fps=FPS, features=make_features(dtype), robot_type="sawyer", **kw)
    for i in range(n):
        assert w.add_episode(eps[i], EPISODES[i][1]) == i
    w.close()
    return eps


def check_content(ds: LeRobotDataset, eps: list[dict], image_tol: float | None, tasks=None) -> None:
    tasks = tasks or [t for _, t in EPISODES[: len(eps)]]
    cols = ds.load_columns()
    assert ds.num_episodes == len(eps)
    lengths = [len(e["action"]) for e in eps]
    assert ds.num_frames == sum(lengths) == len(cols["index"])
    np.testing.assert_array_equal(cols["observation.state"], np.concatenate([e["observation.state"] for e in eps]))
    np.testing.assert_array_equal(cols["action"], np.concatenate([e["action"] for e in eps]))
    assert cols["observation.state"].dtype == np.float32 and cols["observation.state"].shape == (sum(lengths), 4)
    np.testing.assert_array_equal(cols["index"], np.arange(sum(lengths)))
    np.testing.assert_array_equal(cols["episode_index"], np.repeat(np.arange(len(eps)), lengths))
    frame_index = np.concatenate([np.arange(n) for n in lengths])
    np.testing.assert_array_equal(cols["frame_index"], frame_index)
    np.testing.assert_array_equal(cols["timestamp"], (frame_index / FPS).astype(np.float32))
    for k in ("index", "episode_index", "frame_index", "task_index"):
        assert cols[k].dtype == np.int64 and cols[k].ndim == 1
    assert cols["timestamp"].dtype == np.float32
    assert ds.frame_tasks(cols["task_index"]) == [tasks[i] for i, n in enumerate(lengths) for _ in range(n)]
    images = np.concatenate([e[CAM] for e in eps])
    assert cols[CAM].dtype == np.uint8 and cols[CAM].shape == images.shape
    if image_tol is None:
        np.testing.assert_array_equal(cols[CAM], images)
    else:
        err = np.abs(cols[CAM].astype(np.int16) - images.astype(np.int16)).mean(axis=(1, 2, 3))
        assert err.max() < image_tol, err


# ----------------------------------------------------------------------------------------------
def test_roundtrip_video(tmp_path):
    root = tmp_path / "ds"
    eps = write_dataset(root)
    ds = LeRobotDataset(root)
    check_content(ds, eps, image_tol=3.0)

    assert ds.tasks == ["reach the goal", "push the block"]
    assert ds.image_keys == [CAM] and ds.video_keys == [CAM]
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 36, 2)
    assert info["splits"] == {"train": "0:3"} and info["fps"] == FPS and info["robot_type"] == "sawyer"
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert list(info["features"])[-5:] == ["timestamp", "frame_index", "episode_index", "index", "task_index"]
    vinfo = info["features"][CAM]["info"]
    assert vinfo["video.codec"] == "h264" and vinfo["video.pix_fmt"] == "yuv444p" and vinfo["video.fps"] == FPS
    assert (vinfo["video.height"], vinfo["video.width"]) == (H, W)
    for i in range(3):
        assert (root / f"data/chunk-000/file-{i:03d}.parquet").exists()
        assert (root / f"videos/{CAM}/chunk-000/file-{i:03d}.mp4").exists()
    assert not (root / layout.STAGING_DIR).exists()

    # per-episode access and metadata
    ep1 = ds.episode_frames(1)
    np.testing.assert_array_equal(ep1["action"], eps[1]["action"])
    np.testing.assert_array_equal(ep1["index"], np.arange(12, 21))
    assert ds.episodes[1]["tasks"] == ["push the block"] and ds.episodes[1]["length"] == 9
    assert ds.episodes[2]["dataset_from_index"] == 21 and ds.episodes[2]["dataset_to_index"] == 36
    assert ds.episodes[2][f"videos/{CAM}/to_timestamp"] == pytest.approx(1.5)
    assert ds.task_of_frame(13) == "push the block"
    assert set(ds.load_columns(["action"])) == {"action"}
    with pytest.raises(KeyError, match="nope"):
        ds.load_columns(["nope"])

    # the parquet layout LeRobot expects
    t = pq.read_table(root / "data/chunk-000/file-001.parquet")
    assert t.column_names == ["observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index"]
    assert pa.types.is_fixed_size_list(t.schema.field("action").type)
    hf = json.loads(t.schema.metadata[b"huggingface"])["info"]["features"]
    assert hf["action"] == {"feature": {"dtype": "float32", "_type": "Value"}, "length": 4, "_type": "List"}
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column("task").to_pylist() == ["reach the goal", "push the block"]
    assert tasks.column("task_index").to_pylist() == [0, 1]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    epm = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    for col in ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                "dataset_to_index", f"videos/{CAM}/chunk_index", f"videos/{CAM}/file_index",
                f"videos/{CAM}/from_timestamp", f"videos/{CAM}/to_timestamp", "meta/episodes/chunk_index",
                "meta/episodes/file_index", "stats/action/mean", f"stats/{CAM}/q99", "stats/index/count"):
        assert col in epm.column_names, col


def test_roundtrip_image_mode(tmp_path):
    root = tmp_path / "ds"
    eps = write_dataset(root, n=2, use_videos=False)  # "video" features stored as PNG images
    ds = LeRobotDataset(root)
    check_content(ds, eps, image_tol=None)  # exact
    assert ds.features[CAM]["dtype"] == "image" and ds.video_keys == [] and ds.image_keys == [CAM]
    assert ds.info["video_path"] is None and not (root / "videos").exists()
    t = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert t.schema.field(CAM).type == pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    assert t.column(CAM)[0]["bytes"].as_py()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads(t.schema.metadata[b"huggingface"])["info"]["features"][CAM] == {"_type": "Image"}


def test_video_yuv444p_option_keeps_small_markers(tmp_path):
    root = tmp_path / "ds"
    eps = write_dataset(root, n=1, pix_fmt="yuv444p")
    ds = LeRobotDataset(root)
    assert ds.features[CAM]["info"]["video.pix_fmt"] == "yuv444p"
    got = ds.load_columns([CAM])[CAM].astype(np.int16)
    marker = got[:, 10:14] - eps[0][CAM][:, 10:14].astype(np.int16)  # rows holding the red marker
    assert np.abs(marker).mean() < 3.0


def test_stats_match_numpy(tmp_path):
    root = tmp_path / "ds"
    eps = write_dataset(root)
    ds = LeRobotDataset(root)
    cols = ds.load_columns(["observation.state", "action", "index"])
    for key in ("observation.state", "action"):
        x = cols[key].astype(np.float64)
        st = ds.stats[key]
        np.testing.assert_allclose(st["mean"], x.mean(0), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(st["std"], x.std(0), rtol=1e-9)
        np.testing.assert_array_equal(st["min"], x.min(0))
        np.testing.assert_array_equal(st["max"], x.max(0))
        assert st["count"].tolist() == [36]
        assert np.all(st["min"] <= st["q01"]) and np.all(st["q01"] <= st["q50"]) and np.all(st["q99"] <= st["max"])
    assert ds.stats["index"]["mean"].tolist() == [17.5] and ds.stats["timestamp"]["max"].shape == (1,)
    # images: per channel, (3, 1, 1), in [0, 1] (episodes < 100 frames: every frame counts)
    images = np.concatenate([e[CAM] for e in eps]).astype(np.float64) / 255
    st = ds.stats[CAM]
    assert st["mean"].shape == (3, 1, 1) and st["count"].tolist() == [36]
    np.testing.assert_allclose(st["mean"].reshape(3), images.mean((0, 1, 2)), rtol=1e-10)
    np.testing.assert_allclose(st["std"].reshape(3), images.std((0, 1, 2)), rtol=1e-9)
    assert 0 <= st["min"].min() and st["max"].max() <= 1
    # per-episode stats as stored in meta/episodes
    ep_st = ds.episode_stats(1)
    np.testing.assert_allclose(ep_st["action"]["mean"], eps[1]["action"].astype(np.float64).mean(0), rtol=1e-12)
    assert ep_st["action"]["count"].tolist() == [9]


def test_compute_and_aggregate_stats():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(101, 3))
    whole = compute_stats(x)
    assert whole["mean"].shape == (3,) and whole["count"].tolist() == [101]
    np.testing.assert_allclose(whole["q50"], np.median(x, 0))
    np.testing.assert_allclose(whole["q01"], np.quantile(x, 0.01, axis=0))
    parts = aggregate_stats([{"x": compute_stats(x[:40])}, {"x": compute_stats(x[40:])}])["x"]
    for k in ("mean", "std", "min", "max"):
        np.testing.assert_allclose(parts[k], whole[k], rtol=1e-12)
    assert parts["count"].tolist() == [101]
    assert compute_stats(np.arange(5.0))["mean"].shape == (1,)
    img = rng.integers(0, 256, size=(4, 8, 8, 3), dtype=np.uint8)
    st = compute_stats(img)
    assert st["min"].shape == (3, 1, 1)
    np.testing.assert_allclose(st["q90"].reshape(3), np.quantile(img.reshape(-1, 3), 0.9, axis=0) / 255)
    np.testing.assert_allclose(st["std"].reshape(3), img.reshape(-1, 3).std(0) / 255)


# ----------------------------------------------------------------------------------------------
# interruption and resume
# ----------------------------------------------------------------------------------------------
N_COMMIT_STEPS = 6  # video, data, tasks, episodes, stats, info (third episode brings a new task)


class _Killed(BaseException):
    pass


@pytest.mark.parametrize("step", range(N_COMMIT_STEPS))
def test_interrupted_commit_then_resume(tmp_path, monkeypatch, step):
    root = tmp_path / "ds"
    eps = write_dataset(root, n=2)
    w = LeRobotDatasetWriter.create(root, fps=FPS, features=make_features(), resume=True)
    third = make_episode(15, 2)
    calls = {"n": 0}
    real = writer._commit_replace

    def dying_replace(src, dst):
        if calls["n"] == step:
            raise _Killed(f"killed before moving {dst}")
        calls["n"] += 1
        real(src, dst)

    monkeypatch.setattr(writer, "_commit_replace", dying_replace)
    with pytest.raises(_Killed):
        w.add_episode(third, "a new task")
    monkeypatch.setattr(writer, "_commit_replace", real)

    ds = LeRobotDataset(root)  # loads with the two committed episodes only
    check_content(ds, eps, image_tol=3.0)
    assert ds.tasks == ["reach the goal", "push the block"]
    assert ds.stats["action"]["count"].tolist() == [21]

    w = LeRobotDatasetWriter.create(root, fps=FPS, features=make_features(), resume=True)
    assert w.num_episodes == 2
    assert w.add_episode(third, "a new task") == 2
    w.close()
    ds = LeRobotDataset(root)
    check_content(ds, [*eps, third], image_tol=3.0, tasks=[t for _, t in EPISODES[:2]] + ["a new task"])
    assert ds.tasks == ["reach the goal", "push the block", "a new task"]
    np.testing.assert_array_equal(ds.episode_frames(2)["task_index"], np.full(15, 2))
    assert ds.stats["action"]["count"].tolist() == [36]
    assert sorted(p.name for p in (root / "data/chunk-000").iterdir()) == [f"file-00{i}.parquet" for i in range(3)]
    assert not (root / layout.STAGING_DIR).exists()


def test_killed_process_leaves_loadable_dataset(tmp_path):
    root = tmp_path / "ds"
    script = textwrap.dedent(
        f"""
        import os, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        import test_dataset as T
        from robodual.data.lerobot import writer
        from robodual.data import LeRobotDatasetWriter
        w = LeRobotDatasetWriter.create({str(root)!r}, fps=T.FPS, features=T.make_features())
        w.add_episode(T.make_episode(12, 0), "reach the goal")
        calls = [0]
        real = writer._commit_replace
        def replace(src, dst):
            if calls[0] == 3:   # after video, data and episodes: die hard, no cleanup
                os._exit(9)
            calls[0] += 1
            real(src, dst)
        writer._commit_replace = replace
        w.add_episode(T.make_episode(9, 1), "reach the goal")
        """
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, timeout=60)
    assert proc.returncode == 9, proc.stderr.decode()[-2000:]
    assert (root / layout.STAGING_DIR).exists()  # the dead process left its staging behind
    ds = LeRobotDataset(root)
    assert ds.num_episodes == 1 and ds.num_frames == 12
    w = LeRobotDatasetWriter.create(root, fps=FPS, features=make_features(), resume=True)
    w.add_episode(make_episode(9, 1), "reach the goal")
    w.close()
    ds = LeRobotDataset(root)
    check_content(ds, [make_episode(12, 0), make_episode(9, 1)], image_tol=3.0, tasks=["reach the goal"] * 2)
    assert not (root / layout.STAGING_DIR).exists()


def test_existing_dir_needs_resume(tmp_path):
    root = tmp_path / "ds"
    write_dataset(root, n=1)
    with pytest.raises(FileExistsError, match="resume=True"):
        LeRobotDatasetWriter.create(root, fps=FPS, features=make_features())
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("hi")
    with pytest.raises(FileExistsError, match="another directory"):
        LeRobotDatasetWriter.create(other, fps=FPS, features=make_features())
    with pytest.raises(ValueError, match="not a LeRobot dataset"):
        LeRobotDatasetWriter.create(other, fps=FPS, features=make_features(), resume=True)
    # resume into an empty (or missing) directory just creates
    w = LeRobotDatasetWriter.create(tmp_path / "fresh", fps=FPS, features=make_features(), resume=True)
    assert w.num_episodes == 0
    w.close()
    assert LeRobotDataset(tmp_path / "fresh").num_episodes == 0


def test_resume_mismatch_names_the_problem(tmp_path):
    root = tmp_path / "ds"
    write_dataset(root, n=1)
    feats = make_features()
    feats["observation.state"]["shape"] = [5]
    feats["observation.state"]["names"] = None
    with pytest.raises(ValueError, match=r"observation.state.*shape"):
        LeRobotDatasetWriter.create(root, fps=FPS, features=feats, resume=True)
    with pytest.raises(ValueError, match="fps"):
        LeRobotDatasetWriter.create(root, fps=20, features=make_features(), resume=True)
    with pytest.raises(ValueError, match=CAM.replace(".", r"\.") + ".*dtype"):
        LeRobotDatasetWriter.create(root, fps=FPS, features=make_features(), resume=True, use_videos=False)
    feats = make_features()
    feats["extra"] = {"dtype": "float32", "shape": [1], "names": None}
    with pytest.raises(ValueError, match="'extra' is given but not in the dataset"):
        LeRobotDatasetWriter.create(root, fps=FPS, features=feats, resume=True)


def test_bad_frames_error_clearly(tmp_path):
    w = LeRobotDatasetWriter.create(tmp_path / "ds", fps=FPS, features=make_features())
    good = make_episode(5, 0)
    bad = dict(good, **{"observation.state": np.zeros((5, 3), np.float32)})
    with pytest.raises(ValueError, match=r"observation\.state.*\(T, 4\)"):
        w.add_episode(bad, "t")
    bad = dict(good, **{CAM: np.zeros((5, H, W + 1, 3), np.uint8)})
    with pytest.raises(ValueError, match=rf"{CAM}.*\(T, {H}, {W}, 3\)"):
        w.add_episode(bad, "t")
    with pytest.raises(ValueError, match="uint8"):
        w.add_episode(dict(good, **{CAM: good[CAM].astype(np.float32) / 255}), "t")
    with pytest.raises(ValueError, match="missing features.*action"):
        w.add_episode({k: v for k, v in good.items() if k != "action"}, "t")
    with pytest.raises(ValueError, match="unknown features.*reward"):
        w.add_episode(dict(good, reward=np.zeros(5)), "t")
    with pytest.raises(ValueError, match="different numbers of frames"):
        w.add_episode(dict(good, action=np.zeros((4, 4), np.float32)), "t")
    nan = good["action"].copy()
    nan[2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        w.add_episode(dict(good, action=nan), "t")
    with pytest.raises(ValueError, match="reserved"):
        LeRobotDatasetWriter.create(tmp_path / "x", fps=FPS, features={"timestamp": {"dtype": "float32", "shape": [1]}})
    assert w.num_episodes == 0
    # float64 input is cast; channel-first images are accepted
    ok = dict(good, action=good["action"].astype(np.float64), **{CAM: good[CAM].transpose(0, 3, 1, 2)})
    assert w.add_episode(ok, "t") == 0
    w.close()
    cols = LeRobotDataset(tmp_path / "ds").load_columns(["action"])
    np.testing.assert_array_equal(cols["action"], good["action"])


def test_reader_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        LeRobotDataset(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"meta/info\.json"):
        LeRobotDataset(tmp_path / "empty")
    root = tmp_path / "ds"
    write_dataset(root, n=1)
    info = json.loads((root / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="v2.1"):
        LeRobotDataset(root)


def test_extra_metadata(tmp_path):
    root = tmp_path / "ds"
    w = LeRobotDatasetWriter.create(root, fps=FPS, features=make_features())
    w.write_extra("collection", {"seeds": np.arange(3), "env": "reach-v3", "success_rate": np.float32(0.5)})
    assert w.read_extra("collection") == {"seeds": [0, 1, 2], "env": "reach-v3", "success_rate": 0.5}
    assert w.read_extra("absent") is None
    for name in ("info", "../x", "a/b", ""):
        with pytest.raises(ValueError):
            w.write_extra(name, {})
    w.add_episode(make_episode(4, 0), "t")
    w.close()
    assert LeRobotDataset(root).read_extra("collection")["seeds"] == [0, 1, 2]


# ----------------------------------------------------------------------------------------------
# a dataset laid out the way LeRobot writes it: episodes packed into shared files
# ----------------------------------------------------------------------------------------------
def _encode_concatenated(path: Path, frames: np.ndarray) -> str:
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1: errors only
    codec = "libsvtav1"  # LeRobot's default codec
    try:
        av.codec.Codec(codec, "w")
    except Exception:  # pragma: no cover - depends on the PyAV build
        codec = "libx264"
    with av.open(str(path), "w") as out:
        opts = {"g": "2", "crf": "10", "preset": "10"} if codec == "libsvtav1" else {"g": "2", "crf": "14"}
        stream = out.add_stream(codec, rate=FPS, options=opts)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        for img in frames:
            for p in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(p)
        for p in stream.encode():
            out.mux(p)
    return codec


def build_lerobot_style_dataset(root: Path) -> list[dict]:
    """Two episodes concatenated in data/chunk-000/file-000.parquet and one mp4, as LeRobot packs them."""
    lens, tasks = [7, 11], ["open the drawer", "close the drawer"]
    eps = [make_episode(n, 10 + i) for i, n in enumerate(lens)]
    feats = make_features()
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    (root / "data/chunk-000").mkdir(parents=True)
    (root / f"videos/{CAM}/chunk-000").mkdir(parents=True)
    codec = _encode_concatenated(root / f"videos/{CAM}/chunk-000/file-000.mp4", np.concatenate([e[CAM] for e in eps]))

    n = sum(lens)
    frame_index = np.concatenate([np.arange(k) for k in lens])
    data = pa.table({
        "observation.state": pa.FixedSizeListArray.from_arrays(
            pa.array(np.concatenate([e["observation.state"] for e in eps]).reshape(-1)), 4),
        "action": pa.FixedSizeListArray.from_arrays(pa.array(np.concatenate([e["action"] for e in eps]).reshape(-1)), 4),
        "timestamp": pa.array((frame_index / FPS).astype(np.float32)),
        "frame_index": pa.array(frame_index),
        "episode_index": pa.array(np.repeat(np.arange(2), lens)),
        "index": pa.array(np.arange(n)),
        "task_index": pa.array(np.repeat(np.arange(2), lens)),
    })
    pq.write_table(data, root / "data/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": [0, 1], "task": tasks}), root / "meta/tasks.parquet")

    rows, start_ts, start = [], 0.0, 0
    for i, (k, e) in enumerate(zip(lens, eps)):
        st = {key: compute_stats(e[key]) for key in ("observation.state", "action")}
        row = {"episode_index": i, "tasks": [tasks[i]], "length": k, "data/chunk_index": 0, "data/file_index": 0,
               "dataset_from_index": start, "dataset_to_index": start + k,
               f"videos/{CAM}/chunk_index": 0, f"videos/{CAM}/file_index": 0,
               f"videos/{CAM}/from_timestamp": start_ts, f"videos/{CAM}/to_timestamp": start_ts + k / FPS}
        row.update({f"stats/{f}/{s}": v.tolist() for f, d in st.items() for s, v in d.items()})
        row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        rows.append(row)
        start, start_ts = start + k, start_ts + k / FPS
    pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")
    info = {
        "codebase_version": "v3.0", "robot_type": "so100", "total_episodes": 2, "total_frames": n,
        "total_tasks": 2, "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
        "fps": FPS, "splits": {"train": "0:2"}, "data_path": layout.DEFAULT_DATA_PATH, "video_path": layout.DEFAULT_VIDEO_PATH,
        "features": {**feats, **schema.DEFAULT_FEATURES},
    }
    info["features"][CAM]["info"] = {"video.codec": "av1" if codec == "libsvtav1" else "h264", "video.fps": FPS}
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    stats = aggregate_stats([{k: compute_stats(e[k]) for k in ("observation.state", "action")} for e in eps])
    (root / "meta/stats.json").write_text(json.dumps({k: {s: v.tolist() for s, v in d.items()} for k, d in stats.items()}))
    return eps


def test_reads_lerobot_packed_layout_and_resumes(tmp_path):
    root = tmp_path / "lerobot_ds"
    eps = build_lerobot_style_dataset(root)
    ds = LeRobotDataset(root)
    assert ds.num_episodes == 2 and ds.num_frames == 18
    assert ds.tasks == ["open the drawer", "close the drawer"]
    cols = ds.load_columns()
    np.testing.assert_array_equal(cols["action"], np.concatenate([e["action"] for e in eps]))
    for i, e in enumerate(eps):  # the second episode starts mid-file, at from_timestamp
        frames = ds.episode_frames(i, [CAM, "observation.state"])
        np.testing.assert_array_equal(frames["observation.state"], e["observation.state"])
        err = np.abs(frames[CAM].astype(np.int16) - e[CAM].astype(np.int16)).mean(axis=(1, 2, 3))
        assert err.max() < 4.0, (i, err)  # lossy AV1 at 32 px; a one-frame shift would be ~7.5
    np.testing.assert_array_equal(cols[CAM][7:], ds.episode_frames(1, [CAM])[CAM])

    # appending to it continues the numbering in new files
    codec = ds.info["features"][CAM]["info"]["video.codec"]
    w = LeRobotDatasetWriter.create(root, fps=FPS, features=make_features(), resume=True,
                                    vcodec="libsvtav1" if codec == "av1" else "libx264", crf=10,
                                    pix_fmt=ds.info["features"][CAM]["info"].get("video.pix_fmt", "yuv420p"))
    new = make_episode(6, 5)
    assert w.add_episode(new, "close the drawer") == 2
    w.close()
    ds = LeRobotDataset(root)
    assert ds.episodes[2]["data/file_index"] == 1 and ds.episodes[2][f"videos/{CAM}/file_index"] == 1
    check_ep = ds.episode_frames(2)
    np.testing.assert_array_equal(check_ep["action"], new["action"])
    np.testing.assert_array_equal(check_ep["index"], np.arange(18, 24))
    np.testing.assert_array_equal(check_ep["task_index"], np.ones(6))
    assert ds.stats["action"]["count"].tolist() == [24]
    allcols = ds.load_columns(["action"])
    np.testing.assert_array_equal(allcols["action"], np.concatenate([e["action"] for e in [*eps, new]]))


# ----------------------------------------------------------------------------------------------
# normalization
# ----------------------------------------------------------------------------------------------
def test_normstats_numpy_torch_and_serialization():
    torch = pytest.importorskip("torch")
    x = np.array([[0.0, 5.0, 2.0], [10.0, 5.0, 4.0], [5.0, 5.0, 3.0]])
    st = compute_stats(x)
    ns = NormStats.from_stats(st)
    y = ns.normalize(x)
    np.testing.assert_allclose(y, [[-1, 0, -1], [1, 0, 1], [0, 0, 0]])
    np.testing.assert_allclose(ns.unnormalize(y), x)
    assert ns.normalize(x.astype(np.float32)).dtype == np.float32
    ns2 = NormStats.from_dict(json.loads(json.dumps(ns.to_dict())))
    np.testing.assert_array_equal(ns2.min, ns.min)
    np.testing.assert_array_equal(ns2.max, ns.max)
    for dtype in (torch.float32, torch.float64):
        t = torch.tensor(x, dtype=dtype)
        ty = ns2.normalize(t)
        assert isinstance(ty, torch.Tensor) and ty.dtype == dtype and ty.device == t.device
        torch.testing.assert_close(ty, torch.tensor(y, dtype=dtype))
        torch.testing.assert_close(ns2.unnormalize(ty), t)
    batch = torch.zeros(2, 8, 3)  # broadcasting over leading dims
    assert ns.unnormalize(batch).shape == (2, 8, 3)
    ms = NormStats.from_stats(st, mode="mean_std")
    np.testing.assert_allclose(ms.unnormalize(ms.normalize(x)), x)


def test_a_nearly_constant_dimension_does_not_blow_deviations_up():
    """A range of 2e-6 (an ALOHA joint that barely moves) below the 1e-4 floor maps to 0, instead of an
    input 1e-4 off becoming 100; statistics saved without a floor load with the old one and act the same."""
    st = {"mean": [0.0, 0.0], "std": [1.0, 1e-6], "min": [-1.0, 0.0], "max": [1.0, 2e-6]}
    ns = NormStats.from_stats(st)
    x = np.array([0.5, 1e-4])
    y = ns.normalize(x)
    assert y[0] == pytest.approx(0.5) and y[1] == 0.0
    assert ns.unnormalize(y)[1] == pytest.approx(1e-6)
    again = NormStats.from_dict(json.loads(json.dumps(ns.to_dict())))
    assert again.eps == ns.eps == 1e-4 and np.array_equal(again.normalize(x), y)
    legacy = ns.to_dict()
    del legacy["eps"]  # as checkpoints wrote it before the floor was recorded (format version 1)
    from robodual.policies.pretrained import migrate

    old = NormStats.from_dict(migrate("stats", {"observation.state": legacy})["observation.state"])
    assert old.eps == 1e-8 and old.normalize(x)[1] == pytest.approx(99.0)
