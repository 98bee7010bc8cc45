"""Speed of a dual-training step with the generalist-output cache vs. running the generalist on the fly.

    python benchmarks/bench_cache.py --generalist tiny timing [--threads 2]
    python benchmarks/bench_cache.py --generalist RUN --dataset DIR --cache CACHE [--steps 20]

Generalists: ``tiny`` (the tiny backend at its default size, 64 px, 1.4M parameters) and
``timing`` (the benchmarks' timing generalist, evaluation/timing_generalist.py: the tiny backend's
code at 330M parameters, 224 px), both with random weights (decoding cost does not depend on them),
on a synthetic dataset of exactly the benchmark's frames, cached by ``cache_generalist`` in this
run (that pass also warms the generalist up); or a trained generalist RUN with its dataset and
cache (the benchmark's frames are then random frames of the dataset).

Both variants run in this process, interleaved, on the same batches: a specialist (cpu preset at
the dataset's image size, conditioned on the generalist's latents and discretized actions) takes
one optimizer step; its condition comes either from `GeneralistCache.get` (memory-mapped shards)
or from `generalist.generate` on the batch's images and instructions. Prints one JSON object with,
per generalist, the median milliseconds per step of each and their ratio (two warm-up steps with
the cache are not counted).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from robodual.data import LeRobotDataset, LeRobotDatasetWriter
from robodual.data.generalist_cache import GeneralistCache
from robodual.data.sampler import ChunkSampler
from robodual.policies.base import resolve_policy_dir
from robodual.policies.conditioning import shifted_window
from robodual.policies.generalist_policy import GeneralistPolicy
from robodual.policies.specialist_policy import images_to_tensor
from robodual.records import SpecialistCondition
from robodual.specialist.configuration import cpu
from robodual.specialist.diffusion import make_scheduler, training_loss
from robodual.specialist.modeling import SpecialistModel
from robodual.training.cache_generalist import cache_generalist, generalist_fingerprint

CAM = "observation.images.rgb"
DEFAULTS = {"tiny": (32, 10), "timing": (2, 3), "run": (32, 20)}  # batch size, timed steps


def random_generalist(kind: str):
    """(generalist, fingerprint) of a named random-weight generalist."""
    from robodual.evaluation.timing_generalist import TIMING_CONFIG, timing_generalist
    from robodual.generalist.configuration import TinyGeneralistConfig
    from robodual.generalist.tiny import TinyGeneralist

    torch.manual_seed(0)
    if kind == "timing":
        gen, cfg = timing_generalist(image_key=CAM), TIMING_CONFIG
    else:
        cfg = {"image_size": 64, "action_dim": 7}
        gen = TinyGeneralist(TinyGeneralistConfig(image_keys=[CAM], **cfg)).eval()
    fp = "random:" + hashlib.sha256(json.dumps({"kind": kind, **cfg}, sort_keys=True).encode()).hexdigest()[:16]
    return gen, fp


def synthetic_dataset(root: Path, frames: int, size: int, action_dim: int) -> Path:
    """One episode of ``frames`` random frames (the benchmark's frames)."""
    rng = np.random.default_rng(0)
    features = {
        CAM: {"dtype": "image", "shape": [size, size, 3], "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": [action_dim], "names": None},
        "action": {"dtype": "float32", "shape": [action_dim], "names": None},
    }
    w = LeRobotDatasetWriter.create(root, fps=10, features=features, robot_type="bench", use_videos=False)
    w.add_episode({
        CAM: rng.integers(0, 256, size=(frames, size, size, 3), dtype=np.uint8),
        "observation.state": rng.normal(size=(frames, action_dim)).astype(np.float32),
        "action": rng.uniform(-1, 1, size=(frames, action_dim)).astype(np.float32),
    }, task="push the block")
    w.close()
    return root


def bench_one(gen, cache: GeneralistCache, ds: LeRobotDataset, batches: list[np.ndarray]) -> dict:
    keys = list(gen.config.image_keys)
    sampler = ChunkSampler(ds.load_columns([*keys, "observation.state", "action", "episode_index", "task_index"]),
                           image_keys=keys, chunk_size=8)
    spec_cfg = cpu(keys, image_size=int(ds.features[keys[0]]["shape"][0]), action_dim=gen.config.action_dim,
                   proprio_dim=int(ds.features["observation.state"]["shape"][0]), latent_dim=gen.latent_dim)
    torch.manual_seed(0)
    model = SpecialistModel(spec_cfg)
    sched = make_scheduler(spec_cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def step(b, out) -> None:
        acts, mask = shifted_window(out.actions, 0, spec_cfg.chunk_size)
        cond = SpecialistCondition(
            proprio=torch.as_tensor(b["state"]),
            images={k: images_to_tensor(b[k], spec_cfg.sensors[0].image_size, torch.device("cpu")) for k in keys},
            latents=out.latents.float(), latents_mask=out.latents_mask,
            generalist_actions=acts, generalist_actions_mask=mask,
        )
        loss = training_loss(model, spec_cfg, sched, torch.as_tensor(b["actions"]).clamp(-1, 1), cond)
        opt.zero_grad()
        loss.backward()
        opt.step()

    for _ in range(2):  # warm-up (allocations, optimizer state)
        b = sampler.gather(batches[0])
        step(b, cache.get(b["frame"], trim=True))
    times = {"cache": [], "on_the_fly": []}
    for frames in batches:
        b = sampler.gather(frames)
        for mode in ("cache", "on_the_fly"):
            t0 = time.perf_counter()
            if mode == "cache":
                out = cache.get(b["frame"], trim=True)
            else:
                with torch.inference_mode():
                    out = gen.generate({k: torch.as_tensor(b[k]) for k in keys},
                                       [ds.tasks[t] for t in b["task_index"]])
                out.latents, out.actions = out.latents.clone(), out.actions.clone()
            step(b, out)
            times[mode].append((time.perf_counter() - t0) * 1e3)
    c, f = statistics.median(times["cache"]), statistics.median(times["on_the_fly"])
    return {"step_ms_cache": round(c, 1), "step_ms_on_the_fly": round(f, 1), "speedup": round(f / c, 2),
            "batch_size": len(batches[0]), "steps": len(batches), "image_size": spec_cfg.sensors[0].image_size,
            "latent_tokens": int(cache.max_latents), "latent_dim": int(gen.latent_dim),
            "generalist_params": sum(p.numel() for p in gen.parameters())}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--generalist", nargs="+", required=True, help="tiny, timing, or a generalist run")
    ap.add_argument("--dataset", help="a run's dataset")
    ap.add_argument("--cache", help="a run's generalist cache")
    ap.add_argument("--steps", type=int, default=None, help="timed steps (default: tiny 10, timing 3)")
    ap.add_argument("--batch-size", type=int, default=None, help="default: tiny 32, timing 2")
    ap.add_argument("--threads", type=int, default=None)
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    results = {}
    for name in a.generalist:
        kind = name if name in ("tiny", "timing") else "run"
        bs, steps = a.batch_size or DEFAULTS[kind][0], a.steps or DEFAULTS[kind][1]
        t0 = time.perf_counter()
        if kind == "run":
            if not (a.dataset and a.cache):
                sys.exit("bench_cache: a generalist run needs --dataset and --cache")
            gdir = resolve_policy_dir(name)
            gen = GeneralistPolicy.from_pretrained(gdir).generalist.eval()
            ds, cache = LeRobotDataset(a.dataset), GeneralistCache(a.cache)
            cache.check(generalist_fingerprint(gdir), ds)
            rng = np.random.default_rng(0)
            batches = [rng.integers(0, ds.num_frames, size=bs) for _ in range(steps)]
            res = bench_one(gen, cache, ds, batches)
        else:
            gen, fp = random_generalist(kind)
            with tempfile.TemporaryDirectory() as tmp:
                ds_root = synthetic_dataset(Path(tmp) / "ds", bs * steps, gen.config.image_size, gen.config.action_dim)
                c0 = time.perf_counter()
                summary = cache_generalist(gen, fp, ds_root, Path(tmp) / "cache", batch_size=bs, progress=False,
                                           phrasings="task")
                cache_s = time.perf_counter() - c0
                ds, cache = LeRobotDataset(ds_root), GeneralistCache(Path(tmp) / "cache")
                cache.check(fp, ds)
                res = bench_one(gen, cache, ds, [np.arange(i * bs, (i + 1) * bs) for i in range(steps)])
                res["cache_build_s"] = round(cache_s, 1)
                res["cache_bytes_per_record"] = summary["bytes"] // summary["total_records"]
                cache.close()
        res["total_s"] = round(time.perf_counter() - t0, 1)
        results[name] = res
    print(json.dumps({"threads": torch.get_num_threads(), "results": results}))


if __name__ == "__main__":
    main()
