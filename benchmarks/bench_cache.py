"""Speed of a dual-training step with the generalist-output cache vs. running the generalist on the fly.

    python benchmarks/bench_cache.py --generalist RUN --dataset DIR --cache CACHE [--steps 20] [--threads 2]

Both variants run in this process, interleaved, on the same random batches: a specialist (cpu
preset, conditioned on the generalist's latents and discretized actions) takes one optimizer
step; its condition comes either from `GeneralistCache.get` (memory-mapped shards) or from
`generalist.generate` on the batch's images and instructions. Prints JSON with the median
milliseconds per step of each and their ratio.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from robodual.data.generalist_cache import GeneralistCache
from robodual.data import LeRobotDataset
from robodual.data.sampler import ChunkSampler
from robodual.policies.base import resolve_policy_dir
from robodual.policies.conditioning import shifted_window
from robodual.policies.generalist_policy import GeneralistPolicy
from robodual.policies.specialist_policy import images_to_tensor
from robodual.records import SpecialistCondition
from robodual.specialist.configuration import cpu
from robodual.specialist.diffusion import make_scheduler, training_loss
from robodual.specialist.modeling import SpecialistModel
from robodual.training.cache_generalist import generalist_fingerprint


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--generalist", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--cache", required=True)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--threads", type=int, default=None)
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)

    gdir = resolve_policy_dir(a.generalist)
    gen = GeneralistPolicy.from_pretrained(gdir).generalist.eval()
    ds = LeRobotDataset(a.dataset)
    cache = GeneralistCache(a.cache)
    cache.check(generalist_fingerprint(gdir), ds)
    keys = gen.config.image_keys
    sampler = ChunkSampler(ds.load_columns([*keys, "observation.state", "action", "episode_index", "task_index"]),
                           image_keys=keys, chunk_size=8)
    spec_cfg = cpu(keys, image_size=gen.config.image_size, action_dim=gen.config.action_dim,
                   proprio_dim=int(ds.features["observation.state"]["shape"][0]), latent_dim=gen.latent_dim)
    model = SpecialistModel(spec_cfg)
    sched = make_scheduler(spec_cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def step(b, out) -> None:
        acts, mask = shifted_window(out.actions, 0, spec_cfg.chunk_size)
        cond = SpecialistCondition(
            proprio=torch.as_tensor(b["observation.state"] if "observation.state" in b else b["state"]),
            images={k: images_to_tensor(b[k], spec_cfg.sensors[0].image_size, torch.device("cpu")) for k in keys},
            latents=out.latents.float(), latents_mask=out.latents_mask,
            generalist_actions=acts, generalist_actions_mask=mask,
        )
        loss = training_loss(model, spec_cfg, sched, torch.as_tensor(b["actions"]).clamp(-1, 1), cond)
        opt.zero_grad()
        loss.backward()
        opt.step()

    times = {"cache": [], "on_the_fly": []}
    rng = np.random.default_rng(0)
    for i in range(a.steps + 2):
        b = sampler.sample(a.batch_size, rng)
        for mode in ("cache", "on_the_fly"):
            t0 = time.perf_counter()
            if mode == "cache":
                out = cache.get(b["frame"])
            else:
                with torch.inference_mode():
                    out = gen.generate({k: torch.as_tensor(b[k]) for k in keys},
                                       [ds.tasks[t] for t in b["task_index"]])
                out.latents, out.actions = out.latents.clone(), out.actions.clone()
            step(b, out)
            if i >= 2:  # warm-up
                times[mode].append((time.perf_counter() - t0) * 1e3)
    c, f = statistics.median(times["cache"]), statistics.median(times["on_the_fly"])
    print(json.dumps({"step_ms_cache": round(c, 1), "step_ms_on_the_fly": round(f, 1),
                      "speedup": round(f / c, 2), "batch_size": a.batch_size, "steps": a.steps,
                      "threads": torch.get_num_threads(), "generalist_params": gen.parameter_breakdown()["total"]}))


if __name__ == "__main__":
    main()
