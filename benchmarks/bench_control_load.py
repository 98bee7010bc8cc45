"""Control-tick latency with and without a competing CPU load, in one run.

A robot computer shares its CPU with drivers. This runs the control step of a policy server's
specialist (the cpu preset at 96 px, random weights: latency does not depend on them) for a number
of ticks in a fresh process per setting, once on a quiet machine and once beside `--load` busy
processes, and prints JSON with p50/p99/max tick times per setting:

    python benchmarks/bench_control_load.py --ticks 300 --load 2

Settings: torch threads (1, 2), OpenMP's wait policy (the default spin-waiting, or PASSIVE), and
the control process's priority (nice 0, or -10 where the process may raise it).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import time

SETTINGS = {
    "threads1": {"threads": 1},
    "threads2": {"threads": 2},
    "threads2_passive": {"threads": 2, "env": {"OMP_WAIT_POLICY": "PASSIVE"}},
    "threads1_nice-10": {"threads": 1, "nice": -10},
}

CHILD = r"""
import json, os, sys, time
import numpy as np
cfg = json.loads(sys.argv[1])
if cfg.get("nice"):
    try:
        os.nice(cfg["nice"])
    except PermissionError:
        print(json.dumps({"error": "may not raise priority"})); sys.exit(0)
import torch
torch.set_num_threads(cfg["threads"])
from robodual.evaluation.bench import build_policy
p = build_policy("cpu", image_size=96)
rng = np.random.default_rng(0)
obs = {k: rng.integers(0, 256, (96, 96, 3), dtype=np.uint8) for k in p.image_keys}
obs["observation.state"] = np.zeros(p.proprio_dim, np.float32)
for _ in range(10):
    p.select_action(obs, "open the drawer")
ts = []
for _ in range(cfg["ticks"]):
    t0 = time.perf_counter(); p.select_action(obs, "open the drawer"); ts.append((time.perf_counter() - t0) * 1e3)
ts = np.array(ts)
print(json.dumps({"p50_ms": round(float(np.percentile(ts, 50)), 2), "p99_ms": round(float(np.percentile(ts, 99)), 2),
                  "max_ms": round(float(ts.max()), 2), "mean_ms": round(float(ts.mean()), 2)}))
"""


def _hog(stop) -> None:
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


def run_setting(name: str, ticks: int) -> dict:
    s = SETTINGS[name]
    env = dict(os.environ, **s.get("env", {}))
    env.pop("OMP_NUM_THREADS", None)
    cfg = {"threads": s["threads"], "nice": s.get("nice", 0), "ticks": ticks}
    out = subprocess.run([sys.executable, "-c", CHILD, json.dumps(cfg)], env=env, capture_output=True, text=True,
                         timeout=1800)
    if out.returncode != 0:
        return {"error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"exit {out.returncode}"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=300)
    ap.add_argument("--load", type=int, default=2, help="busy processes for the loaded runs (default: one per core)")
    ap.add_argument("--settings", default=",".join(SETTINGS))
    a = ap.parse_args()
    names = [n for n in a.settings.split(",") if n]
    res: dict = {"cpus": os.cpu_count(), "ticks": a.ticks, "load_processes": a.load, "quiet": {}, "loaded": {}}
    for n in names:
        res["quiet"][n] = run_setting(n, a.ticks)
    stop = mp.Event()
    hogs = [mp.Process(target=_hog, args=(stop,), daemon=True) for _ in range(a.load)]
    for h in hogs:
        h.start()
    time.sleep(1.0)
    try:
        for n in names:
            res["loaded"][n] = run_setting(n, a.ticks)
    finally:
        stop.set()
        for h in hogs:
            h.join(5)
    for n in names:
        q, ld = res["quiet"][n], res["loaded"][n]
        if "p50_ms" in ld:
            ld["p99_over_p50"] = round(ld["p99_ms"] / ld["p50_ms"], 2)
            ld["p50_vs_quiet"] = round(ld["p50_ms"] / q["p50_ms"], 2) if "p50_ms" in q else None
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
