"""What guidance on some denoising steps only saves: a specialist control step (observation
encoding + 5 DDIM steps) at guidance 3 on the first step only (the default guidance_interval
(0.8, 1)), against guidance 3 on every step (the paper's, (0, 1)) and guidance 1 (no
unconditional branch), on one randomly initialised policy per setting.

A step outside the guidance interval runs the conditional rows alone, so the first-step setting
runs 6 row-passes of the denoiser per control step (2 + 4 x 1) against 10 on every step. Before
that change every step of a guided control step ran both branches whatever the interval, the
cost of guidance on every step: `ratio_first_vs_every` is what the change saves.

    python benchmarks/bench_guidance_steps.py                      # both presets, fast and ort paths
    python benchmarks/bench_guidance_steps.py --preset paper --inference ort --threads 2 --batch 4

Timings are interleaved (one control step of each setting in turn) in one process, so the ratios
compare like with like; prefer --threads 1 when other processes use the cores. Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from robodual.evaluation.bench import LATENT_DIM, LATENT_TOKENS, PROPRIO_DIM, build_policy

SETTINGS = {  # name: (guidance_scale, guidance_interval)
    "first_step": (3.0, (0.8, 1.0)),
    "every_step": (3.0, (0.0, 1.0)),
    "unguided": (1.0, (0.8, 1.0)),
}


def bench(preset: str, inference: str, batch: int, repeats: int, warmup: int) -> dict:
    policies = {}
    for name, (scale, interval) in SETTINGS.items():
        p = build_policy(preset, overrides={"guidance_scale": scale, "guidance_interval": interval})
        p.inference = inference
        policies[name] = p
    cfg = next(iter(policies.values())).config.specialist
    g = torch.Generator().manual_seed(0)
    images = {s.name: torch.randint(0, 256, (batch, s.image_size, s.image_size, s.channels), dtype=torch.uint8,
                                    generator=g) for s in cfg.sensors}
    state = torch.randn(batch, PROPRIO_DIM, generator=g)
    latents = torch.randn(batch, LATENT_TOKENS, LATENT_DIM, generator=g)
    mask = torch.ones(batch, LATENT_TOKENS, dtype=torch.bool)

    def step(policy):
        cond = policy.build_condition(state, images)
        cond.latents, cond.latents_mask = latents, mask
        return policy.predict_chunk(cond, generator=torch.Generator().manual_seed(1))

    times: dict[str, list[float]] = {n: [] for n in policies}
    for r in range(warmup + repeats):
        for name, policy in policies.items():
            t = time.perf_counter()
            step(policy)
            if r >= warmup:
                times[name].append(time.perf_counter() - t)
    ms = {n: 1000 * statistics.median(v) for n, v in times.items()}
    steps = cfg.num_inference_steps
    return {
        "preset": preset, "inference": inference, "batch": batch, "threads": torch.get_num_threads(),
        "denoise_steps": steps, "repeats": repeats,
        "step_ms": {n: round(v, 3) for n, v in ms.items()},
        "row_passes_per_control_step": {"first_step": 2 + (steps - 1), "every_step": 2 * steps, "unguided": steps},
        "ratio_first_vs_every": round(ms["first_step"] / ms["every_step"], 3),
        "ratio_first_vs_unguided": round(ms["first_step"] / ms["unguided"], 3),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=["paper", "cpu", "both"], default="both")
    ap.add_argument("--inference", choices=["fast", "ort", "eager", "both"], default="both",
                    help="the sampling path (both: fast and ort)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    presets = ["cpu", "paper"] if a.preset == "both" else [a.preset]
    paths = ["fast", "ort"] if a.inference == "both" else [a.inference]
    print(json.dumps([bench(p, i, a.batch, a.repeats, a.warmup) for p in presets for i in paths], indent=2))


if __name__ == "__main__":
    main()
