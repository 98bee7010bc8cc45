"""Fault drill: what a crashing, hanging, failing or slow generalist does to a dual policy's
control loop. Each fault is injected into a fresh worker (at its `--at-call`-th call) while a
fixed-rate loop keeps ticking; prints one JSON line per fault: worker events (kind, tick), the
largest conditioning age, ticks without generalist actions, stale-generalist faults raised
(the robot would hold), missed deadlines.

    python benchmarks/fault_drill.py --policy runs/dual --hz 20 --seconds 15
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

import numpy as np
import torch

from robodual.policies.base import from_pretrained
from robodual.runtime import ControlClock, StaleGeneralistError, WorkerSpec, make_runtime


def drill(policy, fault: str, slow_s: float, hz: float, seconds: float, at_call: int, hang_timeout_s: float,
          standby: bool = False) -> dict:
    rng = np.random.default_rng(0)
    s = policy.image_size
    obs = {k: rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for k in policy.image_keys}
    obs["observation.state"] = np.zeros(policy.proprio_dim or 0, np.float32)
    spec = WorkerSpec("robodual.runtime.faults:faulty_generalist", dict(
        inner="robodual.policies.generalist_policy:load_generalist", inner_kwargs={"path": policy.generalist_path},
        fault=fault, at_call=at_call, slow_s=slow_s, once_file=tempfile.mktemp(prefix="robodual-fault-")), threads=1)
    rt = make_runtime(policy, "process", control_hz=hz, hang_timeout_s=hang_timeout_s, worker_spec=spec,
                      standby=standby)
    try:
        rt.channel.wait_ready(600)
        while standby and not (rt.channel._spare and rt.channel._spare[2]):  # let the standby load
            rt.channel.poll(0)
            time.sleep(0.05)
        clock, stale, t0 = ControlClock(hz), 0, time.monotonic()
        while time.monotonic() - t0 < seconds:
            try:
                rt.step(obs, "do the task")
            except StaleGeneralistError:
                stale += 1
            clock.wait()
        recs = [r for r in rt.records if r.age is not None]
        return {
            "fault": fault if fault != "none" else f"slow {slow_s} s per call",
            "events": [(e.kind, e.tick) for e in rt.events], "ticks": len(rt.records),
            "max_age": max(r.age for r in recs), "staleness_limit": rt.staleness_limit,
            "ticks_without_generalist_actions": sum(r.window == 0 for r in recs),
            "stale_faults_raised": stale, "missed_deadlines": clock.missed,
        }
    finally:
        rt.close()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", required=True, help="a dual policy (train specialist --generalist)")
    ap.add_argument("--hz", type=float, default=20.0)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--at-call", type=int, default=20)
    ap.add_argument("--hang-timeout", type=float, default=2.0)
    ap.add_argument("--slow", type=float, default=1.0, help="seconds added to every call in the slow drill")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the control loop")
    ap.add_argument("--standby", action="store_true", help="with a standby worker")
    ap.add_argument("--faults", default="crash,hang,raise,slow")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    policy = from_pretrained(args.policy)
    for name in args.faults.split(","):
        fault, slow = ("none", args.slow) if name == "slow" else (name, 0.0)
        res = drill(policy, fault, slow, args.hz, args.seconds, args.at_call, args.hang_timeout, args.standby)
        print(json.dumps({"standby": args.standby, **res}), flush=True)


if __name__ == "__main__":
    main()
