"""What each step kind does, through robodual's own APIs, and `run_step`, which runs one step
directory and marks it done.

A step writes only inside its directory. It is done when `done.json` exists: written atomically,
last, with its outputs (paths relative to the steps folder), wall and CPU time. A step directory
without the marker (a killed or failed run) is continued: collection and training resume where
they stopped (`resume=True`), the cache continues after its last complete shard, and the
evaluation, the subset and the benchmark start again.

`python -m robodual.experiment.steps STEP_DIR [--device D] [--threads N] [--num-envs N]` runs one step (what the
local and cluster executors start).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import time
from pathlib import Path

from ..atomic import atomic_directory, atomic_write_json
from .plan import DONE_MARKER, STEP_FILE, read_done


def _torch_device(device: str, threads: int | None) -> str:
    """cpu or cuda for `device` (auto: cuda where available); sets torch's CPU threads."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def _output(steps_root: Path, dep: str, key: str) -> Path:
    done = read_done(steps_root / dep)
    if done is None:
        raise ValueError(f"step {dep} is not done; it must run before the steps that read it")
    return steps_root / done["outputs"][key]


def _rel(steps_root: Path, p: Path) -> str:
    return str(Path(p).relative_to(steps_root))


def run_collect(sd: Path, params: dict, deps: dict, device: str, threads: int | None, **_options) -> dict:
    from ..envs import resolve_tasks
    from ..envs.collect import collect

    out = sd / "dataset"
    tasks = resolve_tasks(params["env"], ",".join(params["tasks"]))
    summary = collect(params["env"], tasks, params["episodes"], image_size=params["image_size"],
                      cameras=params["cameras"], out=out, seed_start=params["seed_start"], resume=out.exists(),
                      max_episode_steps=params["max_episode_steps"], progress=False)
    short = {t: v["episodes"] for t, v in summary["per_task"].items() if not v["complete"]}
    if short:
        raise ValueError(f"collect: the expert did not reach {params['episodes']} successful episodes of {short}")
    return {"dataset": out, "summary": {"total_episodes": summary["total_episodes"],
                                        "total_frames": summary["total_frames"]}}


def subset_episodes(dataset, n: int, seed: int) -> list[int]:
    """The episode indices of an n-per-task subset: the first n of one fixed permutation of each
    task's episodes (so each size's subset holds every smaller size's)."""
    import numpy as np

    by_task: dict[str, list[int]] = {}
    for ep in dataset.episodes:
        idx = int(ep["episode_index"])
        task = dataset.tasks[int(dataset.episode_frames(idx, ["task_index"])["task_index"][0])]
        by_task.setdefault(task, []).append(idx)
    chosen = []
    for i, (task, eps) in enumerate(sorted(by_task.items())):
        if len(eps) < n:
            raise ValueError(f"subset: task {task!r} has {len(eps)} episodes, fewer than {n}")
        perm = np.random.default_rng([seed, i]).permutation(len(eps))
        chosen += [eps[j] for j in perm[:n]]
    return sorted(chosen)


def run_subset(sd: Path, params: dict, deps: dict, device: str, threads: int | None, **_options) -> dict:
    """A new dataset of the chosen episodes (frames as lossless PNG: the decoded pixels the
    trainers would read from the full dataset), with the source's phrasings; the full size
    reuses the collected dataset."""
    from ..data import LeRobotDataset, LeRobotDatasetWriter
    from ..data.lerobot.reader import PHRASINGS_META
    from ..envs.collect import COLLECTION_META
    from ..data.lerobot.schema import DEFAULT_FEATURES

    src_path = _output(sd.parent, deps["data"], "dataset")
    src = LeRobotDataset(src_path)
    chosen = subset_episodes(src, params["episodes"], params["seed"])
    if len(chosen) == src.num_episodes:
        return {"dataset": src_path, "episodes": chosen}
    features = {k: dict(ft) for k, ft in src.features.items() if k not in DEFAULT_FEATURES}
    keys = list(features)
    with atomic_directory(sd / "dataset") as tmp:
        w = LeRobotDatasetWriter.create(tmp, fps=src.fps, features=features, robot_type=src.robot_type,
                                        use_videos=False)
        for idx in chosen:
            frames = src.episode_frames(idx, keys + ["task_index"])
            task = src.tasks[int(frames.pop("task_index")[0])]
            w.add_episode(frames, task=task)
        phrasings = src.read_extra(PHRASINGS_META)
        if phrasings is not None:
            w.write_extra(PHRASINGS_META, phrasings)
        collection = src.read_extra(COLLECTION_META)
        if collection is not None:  # the seeds collection used, which evaluation must not reuse
            w.write_extra(COLLECTION_META, collection)
        w.close()
    return {"dataset": sd / "dataset", "episodes": chosen}


def _train_config(cls, params: dict, dataset: Path, out: Path, device: str, threads: int | None, **extra):
    return cls(dataset=str(dataset), out=str(out), device=device, threads=threads, **params["train"], **extra)


def run_train_generalist(sd: Path, params: dict, deps: dict, device: str, threads: int | None, **_options) -> dict:
    from ..training.config import GeneralistTrainConfig
    from ..training.train_generalist import train_generalist

    run = sd / "run"
    # fine-tuning a pretrained generalist ("init": its pretraining step)
    extra = {"init_from": str(_output(sd.parent, deps["init"], "policy"))} if "init" in deps else {}
    tc = _train_config(GeneralistTrainConfig, params, _output(sd.parent, deps["data"], "dataset"), run, device,
                       threads, **extra)
    final = train_generalist(tc, resume=(run / "train_config.json").is_file(), progress=False)
    return {"run": run, "policy": final}


def run_cache(sd: Path, params: dict, deps: dict, device: str, threads: int | None, **_options) -> dict:
    from ..generalist.fingerprint import generalist_fingerprint
    from ..policies.generalist_policy import GeneralistPolicy
    from ..training.cache_generalist import cache_generalist

    gdir = _output(sd.parent, deps["generalist"], "policy")
    generalist = GeneralistPolicy.from_pretrained(gdir, device=_torch_device(device, threads)).generalist
    summary = cache_generalist(generalist, generalist_fingerprint(gdir), _output(sd.parent, deps["data"], "dataset"),
                               sd / "cache", batch_size=params["batch_size"], progress=False, resume=True,
                               phrasings=params.get("phrasings", "all"))
    return {"cache": sd / "cache", "summary": summary}


def run_train_specialist(sd: Path, params: dict, deps: dict, device: str, threads: int | None, **_options) -> dict:
    from ..training.config import SpecialistTrainConfig
    from ..training.train_specialist import train_specialist

    run, extra = sd / "run", {}
    if "generalist" in deps:
        extra = {"generalist": str(_output(sd.parent, deps["generalist"], "run")),
                 "cache": str(_output(sd.parent, deps["cache"], "cache"))}
    tc = _train_config(SpecialistTrainConfig, params, _output(sd.parent, deps["data"], "dataset"), run, device,
                       threads, **extra)
    final = train_specialist(tc, resume=(run / "train_config.json").is_file(), progress=False)
    return {"run": run, "policy": final}


def run_eval(sd: Path, params: dict, deps: dict, device: str, threads: int | None, num_envs: int = 1,
             **_options) -> dict:
    from ..evaluation.config import EvalConfig, run_eval as eval_policy

    out = sd / "eval"
    shutil.rmtree(out, ignore_errors=True)  # a killed evaluation starts again
    p = dict(params)
    if "instructions_file" in p:
        atomic_write_json(p.pop("instructions_file"), sd / "instructions.json")
        p["instructions"] = str(sd / "instructions.json")
    cfg = EvalConfig(policy=str(_output(sd.parent, deps["policy"], "policy")), out=str(out),
                     device=_torch_device(device, threads), threads=threads, num_envs=num_envs, **p)
    info = eval_policy(cfg)
    return {"eval_info": out / "eval_info.json", "overall": info["overall"]}


def run_bench(sd: Path, params: dict, deps: dict, device: str, threads: int | None, **_options) -> dict:
    from ..evaluation.bench_dual import bench_dual

    generalist = str(_output(sd.parent, deps["generalist"], "policy")) if "generalist" in deps else None
    res = bench_dual(generalist=generalist, specialist_preset=params["preset"], seconds=params["seconds"],
                     generalist_threads=params["generalist_threads"], specialist_threads=params["specialist_threads"],
                     threads_alone=params.get("threads_alone"), generalist_only_steps=params["generalist_only_steps"])
    atomic_write_json(res, sd / "bench.json")
    return {"bench": sd / "bench.json", "control_hz": res["control_hz"], "ratio": res["ratio"]}


RUNNERS = {"collect": run_collect, "subset": run_subset, "train_generalist": run_train_generalist,
           "cache": run_cache, "train_specialist": run_train_specialist, "eval": run_eval, "bench": run_bench}


def _cpu_s() -> float:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def run_step(step_dir: str | Path, device: str = "auto", threads: int | None = None, *, num_envs: int = 1) -> dict:
    """Run the step in `step_dir` (its step.json) unless it is done; returns its done.json.
    num_envs: environments an evaluation steps together (how it runs, not what it measures)."""
    sd = Path(step_dir)
    done = read_done(sd)
    if done is not None:
        return done
    spec = json.loads((sd / STEP_FILE).read_text())
    t0, c0 = time.perf_counter(), _cpu_s()
    outputs = RUNNERS[spec["kind"]](sd, spec["params"], spec["deps"], device, threads, num_envs=num_envs)
    marker = {
        "kind": spec["kind"], "hash": spec["hash"], "title": spec["title"],
        "outputs": {k: _rel(sd.parent, v) for k, v in outputs.items() if isinstance(v, Path)},
        "info": {k: v for k, v in outputs.items() if not isinstance(v, Path)},
        "elapsed_s": round(time.perf_counter() - t0, 3), "cpu_s": round(_cpu_s() - c0, 3),
        "device": device, "threads": threads,
        **({"num_envs": num_envs} if spec["kind"] == "eval" else {}), "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    atomic_write_json(marker, sd / DONE_MARKER)
    return marker


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m robodual.experiment.steps", description="run one experiment step")
    ap.add_argument("step_dir")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--num-envs", type=int, default=1)
    a = ap.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    run_step(a.step_dir, a.device, a.threads, num_envs=a.num_envs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
