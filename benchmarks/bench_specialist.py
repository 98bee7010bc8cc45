"""Latency of one specialist control step (observation encoding + 5 guided DDIM steps) at batch 1.

    python benchmarks/bench_specialist.py                      # both presets, summary lines
    python benchmarks/bench_specialist.py --preset paper --threads 2 --json
    python benchmarks/bench_specialist.py --baseline           # also time inference="eager" (plain module code)
    python benchmarks/bench_specialist.py --inference eager    # time the plain module code as the step

Every result also has the step's FLOPs (FlopCounterMode over one eager step: matmuls, convolutions
and attention) and the fraction of this machine's matmul peak at the step's dtype that the timed
step reaches, the peak measured in the same run (`--no-flops` skips both).

Timings on a shared machine are noisy: compare numbers from one run (the baseline is timed in
the same process, interleaved), and prefer --threads 1 when other processes use the cores. With
2+ threads on busy cores, OpenMP's default spin-waiting can make a step 10-100x slower (seconds);
OMP_WAIT_POLICY=PASSIVE (set before Python starts) avoids that at a small cost when idle.
"""

from __future__ import annotations

import argparse
import json

from robodual.evaluation.bench import DTYPES, bench_specialist


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=["paper", "cpu", "both"], default="both")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--image-size", type=int, default=None, help="override every sensor's resolution")
    ap.add_argument("--cameras", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--dtype", choices=DTYPES, default="float32")
    ap.add_argument("--baseline", action="store_true", help='also time inference="eager" (the plain module code)')
    ap.add_argument("--inference", choices=["auto", "fast", "eager", "ort"], default="auto",
                    help="the policy's inference path for the timed step")
    ap.add_argument("--no-flops", action="store_true", help="skip the FLOP count and the matmul peak")
    ap.add_argument("--json", action="store_true", help="print the full result as JSON")
    args = ap.parse_args(argv)

    presets = ["paper", "cpu"] if args.preset == "both" else [args.preset]
    results = [
        bench_specialist(
            p, image_size=args.image_size, cameras=args.cameras, threads=args.threads, repeats=args.repeats,
            warmup=args.warmup, dtype=args.dtype, baseline=args.baseline,
            inference=args.inference, flops=not args.no_flops,
        )
        for p in presets
    ]
    if args.json:
        print(json.dumps(results[0] if len(results) == 1 else results, indent=2))
        return
    for r in results:
        line = (
            f"{r['preset']:>5} {r['image_size']}px x{r['cameras']} {r['dtype']} threads={r['threads']}: "
            f"step {r['step_ms']:.1f} ms (p90 {r['step_ms_p90']:.1f}) = encode {r['encode_ms']:.1f} "
            f"(sensors {r['sensor_ms']:.1f}) + denoise {r['denoise_ms']:.1f} ({r['denoise_steps']} steps, "
            f"{r['guidance']['batched_branches']} branches); {r['trainable_params'] / 1e6:.2f}M params"
        )
        if "baseline_step_ms" in r:
            line += f"; baseline {r['baseline_step_ms']:.1f} ms ({r['speedup_vs_baseline']:.2f}x)"
        if "step_flops" in r:
            line += (f"; {r['step_flops'] / 1e9:.2f} GFLOP/step = {r['step_gflops_per_s']:.0f} GFLOP/s, "
                     f"{100 * r['peak_fraction']:.0f}% of the measured {r['peak']['dtype']} matmul peak "
                     f"({r['peak']['gflops_per_s']:.0f} GFLOP/s)")
        if "precision_check" in r:
            line += f"; max |err| vs fp32 {r['precision_check']['max_abs_err']:.3g}"
        print(line)


if __name__ == "__main__":
    main()
