"""Control rate of the dual system against the generalist alone, with the targets checked.

    python benchmarks/bench_dual.py                  # ~300M-parameter timing generalist, cpu specialist
    python benchmarks/bench_dual.py --preset paper   # the paper-size specialist
    python benchmarks/bench_dual.py --generalist runs/gen

Targets on this project's 2-core CPU: control_hz >= 20 with the generalist running beside it,
and at least 10x the rate of the same generalist driving control alone (re-planning every step).
Run it on a quiet machine: both phases use every core.
"""

from __future__ import annotations

import argparse
import json

from robodual.evaluation.bench_dual import bench_dual

TARGETS = {"control_hz": 20.0, "ratio": 10.0}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--generalist", default=None)
    ap.add_argument("--preset", choices=["paper", "cpu"], default="cpu")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--generalist-threads", type=int, default=1)
    ap.add_argument("--specialist-threads", type=int, default=1)
    args = ap.parse_args(argv)
    res = bench_dual(generalist=args.generalist, specialist_preset=args.preset, seconds=args.seconds,
                     generalist_threads=args.generalist_threads, specialist_threads=args.specialist_threads)
    res["targets"] = {k: {"target": v, "value": res[k], "met": res[k] >= v} for k, v in TARGETS.items()}
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
