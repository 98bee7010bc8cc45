"""Cost tables of the specialist: control-step latency against the number of sensors and against
the chunk size k_s, and training throughput against the batch size.

    python benchmarks/bench_cost.py                                # all three tables, cpu preset
    python benchmarks/bench_cost.py --tables sensors --preset paper --threads 2
    python benchmarks/bench_cost.py --tables train --batch-sizes 8,32,64,128 --train-steps 3

A control step is `robodual.evaluation.bench.bench_specialist`'s (batch 1, uint8 images -> the
un-normalised chunk, 5 guided DDIM steps), timed with the policy's default inference path; every
row also has the step's FLOPs (FlopCounterMode over one eager step). A training step is the
specialist's denoising loss (`SpecialistPolicy.compute_loss` on random images, states, actions and
latents), backward and one AdamW step, at the cpu preset's image size; samples/s = batch / median
step time. Randomly initialised models (timing does not depend on the weights). Prints one JSON
object, then the same numbers as markdown tables. Compare rows of one run only: on a shared
machine absolute numbers move with the load.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from robodual.evaluation.bench import ACTION_DIM, LATENT_DIM, LATENT_TOKENS, PROPRIO_DIM, bench_specialist, build_policy
from robodual.specialist.diffusion import training_loss

TABLES = ("sensors", "chunk", "train")


def _ints(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected integers >= 1, got {text!r}")
    return values


def _step_row(r: dict, key: str, value: int) -> dict:
    return {key: value, "step_ms": round(r["step_ms"], 2), "encode_ms": round(r["encode_ms"], 2),
            "denoise_ms": round(r["denoise_ms"], 2), "gflop": round(r["step_flops"] / 1e9, 3),
            "inference": r["inference"]}


def train_throughput(preset: str, batch: int, steps: int, warmup: int = 1, seed: int = 0) -> dict:
    """Median time of one training step (loss, backward, AdamW) at `batch`, and samples/s."""
    policy = build_policy(preset, seed=seed).train()
    cfg = policy.config.specialist
    opt = torch.optim.AdamW(policy.model.parameters(), lr=1e-4)
    g = torch.Generator().manual_seed(seed)
    data = {
        "state": torch.randn(batch, PROPRIO_DIM, generator=g),
        "actions": torch.rand(batch, cfg.chunk_size, ACTION_DIM, generator=g) * 2 - 1,
        "images": {s.name: torch.rand(batch, s.channels, s.image_size, s.image_size, generator=g) for s in cfg.sensors},
    }
    latents = torch.randn(batch, LATENT_TOKENS, LATENT_DIM, generator=g)
    mask = torch.ones(batch, LATENT_TOKENS, dtype=torch.bool)
    times = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        cond = policy.build_condition(data["state"], data["images"])
        cond.latents, cond.latents_mask = latents, mask
        actions = policy.stats["action"].normalize(data["actions"])
        loss = training_loss(policy.model, cfg, policy.scheduler, actions, cond, None, g)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i >= warmup:
            times.append((time.perf_counter() - t0) * 1e3)
    ms = statistics.median(times)
    return {"batch": batch, "step_ms": round(ms, 1), "samples_per_s": round(batch / (ms * 1e-3), 1), "steps": steps}


def _markdown(title: str, rows: list[dict]) -> str:
    cols = list(rows[0])
    lines = [f"**{title}**", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(str(r[c]) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=["cpu", "paper"], default="cpu", help="preset of the control-step tables")
    ap.add_argument("--tables", default=",".join(TABLES), help=f"comma-separated subset of {TABLES}")
    ap.add_argument("--sensors", type=_ints, default=[1, 2, 4], help="numbers of RGB sensors")
    ap.add_argument("--chunk-sizes", type=_ints, default=[8, 16, 32], help="k_s values")
    ap.add_argument("--batch-sizes", type=_ints, default=[8, 32, 64, 128], help="training batch sizes (cpu preset)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--train-steps", type=int, default=3)
    args = ap.parse_args(argv)
    tables = [t for t in args.tables.split(",") if t]
    unknown = sorted(set(tables) - set(TABLES))
    if unknown:
        ap.error(f"unknown tables {unknown}; choose from {list(TABLES)}")
    if args.threads < 1 or args.repeats < 1 or args.warmup < 0 or args.train_steps < 1:
        ap.error("need --threads >= 1, --repeats >= 1, --warmup >= 0, --train-steps >= 1")

    torch.set_num_threads(args.threads)
    out: dict = {"preset": args.preset, "threads": args.threads, "torch_version": torch.__version__}
    kw = dict(threads=args.threads, repeats=args.repeats, warmup=args.warmup)
    if "sensors" in tables:
        out["sensors"] = [_step_row(bench_specialist(args.preset, cameras=n, **kw), "sensors", n) for n in args.sensors]
    if "chunk" in tables:
        out["chunk"] = [_step_row(bench_specialist(args.preset, overrides={"chunk_size": k}, **kw), "k_s", k)
                        for k in args.chunk_sizes]
    if "train" in tables:
        out["train"] = [train_throughput("cpu", b, args.train_steps) for b in args.batch_sizes]
    print(json.dumps(out, indent=2))
    titles = {"sensors": f"control step vs sensors ({args.preset}, batch 1, {args.threads} threads)",
              "chunk": f"control step vs k_s ({args.preset}, batch 1, {args.threads} threads)",
              "train": f"training throughput vs batch (cpu, {args.threads} threads)"}
    for t in tables:
        print()
        print(_markdown(titles[t], out[t]))


if __name__ == "__main__":
    main()
