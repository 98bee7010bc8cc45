"""Training memory and speed with the on-disk frame store, at 1x, 10x and 100x the quickstart's
dataset (9,236 frames of one 64 px camera in episodes of ~77 frames).

    python benchmarks/bench_training_memory.py [--parts rss,speed] [--sizes 10,100] [--steps 20]
        [--speed-steps 40] [--repeats 2] [--batch-size 64] [--threads 1] [--workdir DIR] [--keep]

Data: the 1x dataset is written by robodual's LeRobotDatasetWriter (120 episodes, H.264 videos of
synthetic frames: gradients and a moving block, cheap to encode); an Nx dataset tiles it: N copies
of every episode, each copy a new episode with its own data rows (new `index` / `episode_index`,
one data parquet per copy) whose video span is the original episode's mp4 (LeRobot v3 episodes
name any file and span). The frame store decodes every episode of it, so building and reading it
cost what a dataset of that size costs.

Parts (each training runs in its own subprocess: the cpu-preset specialist, `--batch-size`,
`--threads` torch threads; peak RSS is the child's ru_maxrss from wait4):
- rss: a training run of `--steps` steps with `frame_store: disk` at 1x and each of `--sizes`
  (the first run at a size builds its store; its time is `setup_s`), and with `frame_store:
  memory` at 1x and 10x for contrast. Reports peak RSS and samples/s; the target is peak RSS at
  the largest size within 1.5x of that at the smallest of `--sizes`.
- speed: at 1x, `--repeats` alternating pairs of runs (memory, then disk) of `--speed-steps`
  steps on a store built beforehand; samples/s of each and the disk/memory ratio of the medians
  (target >= 0.8); the same ratio from `--speed-steps` training steps of two identical specialists
  in this process, one fed from memory and one from the store, alternating step by step (machine
  drift hits both alike); and the time to gather one batch from each. Run it on a quiet machine.

Generated data lives in `--workdir` (default /tmp/robodual-bench-memory; the 100x store is about
11 GB) and is removed at the end unless `--keep` (a later run reuses kept datasets and stores).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from robodual.data import LeRobotDataset, LeRobotDatasetWriter
from robodual.data.lerobot.layout import DEFAULT_EPISODES_PATH, INFO_PATH, STATS_PATH, TASKS_PATH

CAM = "observation.images.topview"
QUICKSTART_FRAMES = 9236
EPISODES = 120  # 116 episodes of 77 frames and 4 of 76: 9,236 frames
TASKS = ["open the drawer", "close the drawer", "press the button down", "press the handle down"]


def log(msg: str) -> None:
    print(f"[bench_training_memory] {msg}", file=sys.stderr, flush=True)


def synthetic_frames(T: int, episode: int, size: int = 64) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size]
    rng = np.random.default_rng(episode)
    base = rng.integers(0, 120, size=3)
    frames = np.empty((T, size, size, 3), np.uint8)
    for t in range(T):
        frames[t, ..., 0] = (base[0] + 2 * xx + t) % 256
        frames[t, ..., 1] = (base[1] + 2 * yy) % 256
        frames[t, ..., 2] = base[2] + 60
        x = int(8 + (size - 24) * t / max(T - 1, 1))
        frames[t, 28:36, x : x + 8] = (230, 40, 40)  # the "object", moving
    return frames


def write_base(root: Path) -> None:
    """The 1x dataset, with robodual's writer."""
    features = {
        CAM: {"dtype": "video", "shape": [64, 64, 3], "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": [4], "names": ["x", "y", "z", "grip"]},
        "action": {"dtype": "float32", "shape": [4], "names": ["dx", "dy", "dz", "grip"]},
    }
    w = LeRobotDatasetWriter.create(root, fps=20, features=features, robot_type="sawyer", preset="veryfast")
    rng = np.random.default_rng(0)
    for e in range(EPISODES):
        T = 77 if e < 116 else 76
        w.add_episode({CAM: synthetic_frames(T, e), "observation.state": rng.normal(size=(T, 4)).astype(np.float32),
                       "action": rng.uniform(-1, 1, size=(T, 4)).astype(np.float32)}, task=TASKS[e % 4])
        if (e + 1) % 20 == 0:
            log(f"1x dataset: {e + 1}/{EPISODES} episodes")
    w.close()


def _shift_stats(row: dict, feature: str, offset: int) -> None:
    for stat in ("min", "max", "mean", "q01", "q10", "q50", "q90", "q99"):
        key = f"stats/{feature}/{stat}"
        if row.get(key) is not None:
            row[key] = [v + offset for v in row[key]]


def tile(base: Path, root: Path, copies: int) -> None:
    """``copies`` copies of every episode of ``base`` as a LeRobot v3 dataset at ``root`` (see the module)."""
    ds = LeRobotDataset(base)
    n, n_eps = ds.num_frames, ds.num_episodes
    tmp = root.with_name(root.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(base / "videos", tmp / "videos")
    (tmp / "meta").mkdir(parents=True)
    shutil.copy(base / TASKS_PATH, tmp / TASKS_PATH)
    base_rows = pq.read_table(base / DEFAULT_EPISODES_PATH.format(chunk_index=0, file_index=0)).to_pylist()
    data = pa.concat_tables([pq.read_table(base / ds.info["data_path"].format(
        chunk_index=int(e["data/chunk_index"]), file_index=int(e["data/file_index"]))) for e in ds.episodes])
    rows = []
    for c in range(copies):
        chunk, file = divmod(c, int(ds.info["chunks_size"]))
        table = data.set_column(data.schema.get_field_index("index"), "index",
                                pa.array(data.column("index").to_numpy() + c * n))
        table = table.set_column(table.schema.get_field_index("episode_index"), "episode_index",
                                 pa.array(table.column("episode_index").to_numpy() + c * n_eps))
        path = tmp / ds.info["data_path"].format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        for r in base_rows:
            row = dict(r)
            row.update({"episode_index": r["episode_index"] + c * n_eps, "data/chunk_index": chunk,
                        "data/file_index": file, "dataset_from_index": r["dataset_from_index"] + c * n,
                        "dataset_to_index": r["dataset_to_index"] + c * n})
            _shift_stats(row, "index", c * n)
            _shift_stats(row, "episode_index", c * n_eps)
            rows.append(row)
    episodes_path = tmp / DEFAULT_EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes_path.parent.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), episodes_path)
    info = dict(ds.info, total_episodes=n_eps * copies, total_frames=n * copies, splits={"train": f"0:{n_eps * copies}"})
    (tmp / INFO_PATH).write_text(json.dumps(info, indent=4))
    stats = LeRobotDataset(tmp).stats  # without stats.json: aggregated from the tiled episodes' stats
    (tmp / STATS_PATH).write_text(json.dumps({k: {s: np.asarray(v).tolist() for s, v in d.items()}
                                              for k, d in stats.items()}))
    os.replace(tmp, root)


def dataset(work: Path, copies: int) -> Path:
    root = work / f"data-{copies}x"
    if (root / INFO_PATH).exists():
        return root
    base = work / "data-1x"
    if not (base / INFO_PATH).exists():
        t0 = time.perf_counter()
        shutil.rmtree(base, ignore_errors=True)
        write_base(base)
        log(f"1x dataset written in {time.perf_counter() - t0:.0f} s")
    if copies == 1:
        return base
    t0 = time.perf_counter()
    tile(base, root, copies)
    log(f"{copies}x dataset ({copies * QUICKSTART_FRAMES} frames) tiled in {time.perf_counter() - t0:.0f} s")
    return root


CHILD = textwrap.dedent("""
    import json, sys, time
    t0 = time.perf_counter()
    from robodual.training.config import SpecialistTrainConfig
    from robodual.training.train_specialist import train_specialist
    cfg = json.loads(sys.argv[1])
    train_specialist(SpecialistTrainConfig(**cfg), progress=False)
    summary = json.load(open(cfg["out"] + "/train_summary.json"))
    print(json.dumps({"total_s": time.perf_counter() - t0, "train_s": summary["wall_s"],
                      "samples_per_s": summary["samples_per_s"]}))
""")


def train(root: Path, out: Path, mode: str, steps: int, a) -> dict:
    """One training run in a subprocess: its peak RSS (wait4's ru_maxrss of that child), setup time
    (dataset, frame store, model) and samples/s (the training loop's)."""
    shutil.rmtree(out, ignore_errors=True)
    cfg = dict(dataset=str(root), out=str(out), preset="cpu", steps=steps, batch_size=a.batch_size,
               save_every=10**6, log_every=10**6, logger="none", threads=a.threads, frame_store=mode,
               instruction_augmentation=False)
    env = dict(os.environ, OMP_NUM_THREADS=str(a.threads), MKL_NUM_THREADS=str(a.threads))
    stdout_path, stderr_path = out.with_suffix(".stdout"), out.with_suffix(".stderr")
    with open(stdout_path, "w") as so, open(stderr_path, "w") as se:
        pid = os.posix_spawn(sys.executable, [sys.executable, "-c", CHILD, json.dumps(cfg)], env, file_actions=[
            (os.POSIX_SPAWN_DUP2, so.fileno(), 1), (os.POSIX_SPAWN_DUP2, se.fileno(), 2)])
        _, status, usage = os.wait4(pid, 0)
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise RuntimeError(f"training ({mode}, {root.name}) failed ({code}):\n{stderr_path.read_text()[-3000:]}")
    res = json.loads(stdout_path.read_text().strip().splitlines()[-1])
    for p in (stdout_path, stderr_path):
        p.unlink()
    shutil.rmtree(out, ignore_errors=True)
    return {"mode": mode, "frames": LeRobotDataset(root).num_frames, "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),
            "samples_per_s": res["samples_per_s"], "train_s": res["train_s"],
            "setup_s": round(res["total_s"] - res["train_s"], 1)}


def store_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in (root / ".robodual").glob("frames-*/*.u8"))


def part_rss(work: Path, a) -> dict:
    sizes = sorted({1, *a.sizes})
    runs = []
    for copies in sizes:
        root = dataset(work, copies)
        for mode in ("disk", "memory") if copies <= 10 else ("disk",):
            log(f"rss: training {a.steps} steps, {copies}x, frame_store {mode}")
            r = train(root, work / f"run-{copies}x-{mode}", mode, a.steps, a)
            r.update(copies=copies, store_gb=round(store_bytes(root) / 1e9, 2) if mode == "disk" else None)
            log(f"rss: {r}")
            runs.append(r)
    disk = {r["copies"]: r for r in runs if r["mode"] == "disk"}
    lo, hi = min(a.sizes), max(a.sizes)
    ratio = disk[hi]["peak_rss_mb"] / disk[lo]["peak_rss_mb"]
    return {"runs": runs, f"disk_peak_rss_ratio_{hi}x_vs_{lo}x": round(ratio, 3), "target_ratio_max": 1.5,
            "meets_target": ratio <= 1.5}


def gather_ms(root: Path, a, reps: int = 200) -> dict:
    from robodual.data.frame_store import open_frame_store
    from robodual.data.sampler import ChunkSampler

    ds = LeRobotDataset(root)
    keys = [CAM, "observation.state", "action", "episode_index", "task_index"]
    mem_cols = ds.load_columns(keys)
    disk_cols = {**ds.load_columns(keys[1:]), CAM: open_frame_store(ds, [CAM], progress=False)[CAM]}
    out = {}
    for name, cols in (("memory", mem_cols), ("disk", disk_cols)):
        sampler = ChunkSampler(cols, image_keys=[CAM], chunk_size=16)
        rng = np.random.default_rng(0)
        sampler.sample(a.batch_size, rng)
        t0 = time.perf_counter()
        for _ in range(reps):
            sampler.sample(a.batch_size, rng)
        out[name] = round((time.perf_counter() - t0) / reps * 1e3, 3)
    return out


def interleaved_steps(root: Path, work: Path, a) -> dict:
    """Training steps of two identical specialists in this process, one fed from memory and one
    from the store, alternating step by step (so drift of the machine hits both alike): median
    seconds per step of each."""
    import torch

    from robodual.training.config import SpecialistTrainConfig
    from robodual.training.train_specialist import build_task

    torch.set_num_threads(a.threads)
    tasks, opts, times = {}, {}, {"memory": [], "disk": []}
    for mode in times:
        tc = SpecialistTrainConfig(dataset=str(root), out=str(work / f"unused-{mode}"), preset="cpu",
                                   batch_size=a.batch_size, frame_store=mode, instruction_augmentation=False)
        tasks[mode] = build_task(tc, torch.device("cpu"))
        opts[mode] = torch.optim.AdamW(tasks[mode].model.parameters(), lr=1e-4)
    for step in range(a.speed_steps + 2):
        for mode, task in tasks.items():
            rng = np.random.default_rng([0, 0, step])
            gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
            t0 = time.perf_counter()
            loss, _ = task.compute_loss(task.make_batch(rng, gen), gen, task.model)
            opts[mode].zero_grad(set_to_none=True)
            loss.backward()
            opts[mode].step()
            if step >= 2:  # the first steps warm up allocators
                times[mode].append(time.perf_counter() - t0)
    med = {m: statistics.median(v) for m, v in times.items()}
    return {"steps": a.speed_steps, "median_step_s": {m: round(v, 4) for m, v in med.items()},
            "samples_per_s": {m: round(a.batch_size / v, 1) for m, v in med.items()},
            "disk_vs_memory": round(med["memory"] / med["disk"], 3)}


def part_speed(work: Path, a) -> dict:
    root = dataset(work, 1)
    from robodual.data.frame_store import open_frame_store

    t0 = time.perf_counter()
    open_frame_store(LeRobotDataset(root), [CAM], progress=False)  # built outside the timed runs
    log(f"speed: store ready in {time.perf_counter() - t0:.1f} s")
    runs = []
    for rep in range(a.repeats):
        for mode in ("memory", "disk"):
            log(f"speed: {mode} run {rep + 1}/{a.repeats} ({a.speed_steps} steps)")
            r = train(root, work / f"speed-{mode}", mode, a.speed_steps, a)
            runs.append(r)
            log(f"speed: {r}")
    med = {m: statistics.median(r["samples_per_s"] for r in runs if r["mode"] == m) for m in ("memory", "disk")}
    ratio = med["disk"] / med["memory"]
    log("speed: interleaved steps in one process")
    inter = interleaved_steps(root, work, a)
    return {"runs": runs, "median_samples_per_s": med, "disk_vs_memory": round(ratio, 3), "target_min": 0.8,
            "meets_target": ratio >= 0.8 and inter["disk_vs_memory"] >= 0.8, "interleaved": inter,
            "gather_ms_per_batch": gather_ms(root, a)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", default="rss,speed", help="comma list of rss, speed")
    ap.add_argument("--sizes", default="10,100", help="dataset sizes for the RSS part, in quickstart datasets")
    ap.add_argument("--steps", type=int, default=20, help="training steps of each RSS run")
    ap.add_argument("--speed-steps", type=int, default=40, help="training steps of each speed run")
    ap.add_argument("--repeats", type=int, default=2, help="alternating memory/disk pairs in the speed part")
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--workdir", default="/tmp/robodual-bench-memory")
    ap.add_argument("--keep", action="store_true", help="keep the generated datasets and stores")
    a = ap.parse_args(argv)
    a.sizes = [int(s) for s in a.sizes.split(",") if s.strip()]
    parts = [p.strip() for p in a.parts.split(",") if p.strip()]
    unknown = set(parts) - {"rss", "speed"}
    if unknown or not a.sizes or min(a.sizes) < 1:
        ap.error(f"--parts takes rss and speed (got {sorted(unknown)}); --sizes positive integers")
    work = Path(a.workdir)
    work.mkdir(parents=True, exist_ok=True)
    need = sum(QUICKSTART_FRAMES * c * 64 * 64 * 3 for c in {1, *a.sizes}) if "rss" in parts else 0
    free = shutil.disk_usage(work).free
    if need > free:
        ap.error(f"{work} has {free / 1e9:.1f} GB free; the stores of sizes {a.sizes} need {need / 1e9:.1f} GB")
    result = {"batch_size": a.batch_size, "threads": a.threads, "preset": "cpu", "image": "64x64, 1 camera",
              "quickstart_frames": QUICKSTART_FRAMES, "cpu_count": os.cpu_count()}
    try:
        if "rss" in parts:
            result["rss"] = {"steps": a.steps, **part_rss(work, a)}
        if "speed" in parts:
            result["speed"] = {"steps": a.speed_steps, **part_speed(work, a)}
    finally:
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
