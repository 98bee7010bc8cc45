"""Latency of one control step of the exported artefact (`robodual export`, onnxruntime) next to
the eager policy's, at batch 1, in one process.

    python benchmarks/bench_export.py                         # cpu and paper presets, 1 and 2 threads
    python benchmarks/bench_export.py --preset cpu --threads 1 --repeats 20

One control step is `select_action(obs, instruction)` from uint8 camera images and a raw state to
the action: for the eager policy `SpecialistPolicy.select_action` with inference "eager" (the
plain module code) and "fast" (specialist/inference.py); for the artefact
`robodual_client.exported.ExportedPolicy.select_action` (numpy pre/post-processing + the ONNX
graph of the guided DDIM loop). Policies are randomly initialised (specialist-only, one camera,
action_dim 7, proprio_dim 8, text latents of one instruction); the adaLN gates are opened so the
function is not trivially constant. The variants are timed interleaved, so load from other
processes hits all alike; on a shared machine compare numbers from one run only. Parity is the
max |exported - eager| of the chunk from the same noise on a few observations.

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from robodual_client.exported import ExportedPolicy

from robodual.evaluation.bench import _cpu_name, build_policy
from robodual.policies.export import export_policy
from robodual.specialist.diffusion import sample

INSTRUCTION = "push the block to the goal"


def _obs(policy, rng: np.random.Generator) -> dict:
    s = policy.image_size
    obs = {k: rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for k in policy.image_keys}
    obs[policy.state_key] = rng.uniform(-1, 1, policy.proprio_dim).astype(np.float32)
    return obs


def _parity(policy, runner: ExportedPolicy, rng: np.random.Generator, n: int = 3) -> dict:
    worst = worst_raw = 0.0
    k, A = policy.config.specialist.chunk_size, policy.action_dim
    for _ in range(n):
        obs, noise = _obs(policy, rng), rng.standard_normal((k, A)).astype(np.float32)
        cond = policy.build_condition(torch.as_tensor(obs[policy.state_key])[None],
                                      {key: obs[key][None] for key in policy.image_keys}, [INSTRUCTION])
        ref = sample(policy.model, policy.scheduler, cond, noise=torch.as_tensor(noise)[None], inference="eager")[0]
        got = runner.predict_chunk(obs, INSTRUCTION, noise=noise, normalized=True)
        worst = max(worst, float(np.abs(got - ref.numpy()).max()))
        raw = policy.stats[policy.config.action_key].unnormalize(ref).numpy()
        worst_raw = max(worst_raw, float(np.abs(runner.predict_chunk(obs, INSTRUCTION, noise=noise) - raw).max()))
    return {"max_abs_diff_normalised": worst, "max_abs_diff_raw": worst_raw, "observations": n}


def bench_preset(preset: str, threads: list[int], repeats: int, warmup: int, exporter: str, workdir: Path) -> dict:
    policy = build_policy(preset)
    with torch.no_grad():  # a non-trivial function: open the zero-initialised adaLN gates and output layer
        g = torch.Generator().manual_seed(1)
        for p in policy.model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.02)
    t0 = time.perf_counter()
    out = export_policy(policy, workdir / preset, instructions=[INSTRUCTION], exporter=exporter)
    export_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    obs = _obs(policy, rng)
    parity = _parity(policy, ExportedPolicy(out, threads=1), rng)

    fns = {}
    for n in threads:
        runner = ExportedPolicy(out, threads=n, seed=0)
        fns[f"onnxruntime_{n}t"] = (n, lambda r=runner: r.select_action(obs, INSTRUCTION))
        for mode in ("eager", "fast"):
            def step(mode=mode):
                policy.inference = mode
                return policy.select_action(obs, INSTRUCTION)
            fns[f"torch_{mode}_{n}t"] = (n, step)
    times: dict[str, list[float]] = {k: [] for k in fns}
    old = torch.get_num_threads()
    try:
        for r in range(warmup + repeats):
            for name, (n, fn) in fns.items():  # interleaved
                torch.set_num_threads(n)
                t = time.perf_counter()
                fn()
                if r >= warmup:
                    times[name].append((time.perf_counter() - t) * 1e3)
    finally:
        torch.set_num_threads(old)
    median = {k: round(statistics.median(v), 2) for k, v in times.items()}
    return {
        "preset": preset,
        "params": int(policy.model.parameter_breakdown()["total"]),
        "image_size": policy.image_size,
        "step_ms_median": median,
        "speedup_vs_eager": {f"{n}t": round(median[f"torch_eager_{n}t"] / median[f"onnxruntime_{n}t"], 2)
                             for n in threads},
        "speedup_vs_fast": {f"{n}t": round(median[f"torch_fast_{n}t"] / median[f"onnxruntime_{n}t"], 2)
                            for n in threads},
        "parity": parity,
        "export_seconds": round(export_s, 1),
        "model_mb": round((out / "model.onnx").stat().st_size / 2**20, 1),
        "repeats": repeats,
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=["paper", "cpu", "both"], default="both")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts (onnxruntime and torch)")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--exporter", choices=["dynamo", "torchscript"], default="dynamo")
    args = ap.parse_args(argv)
    import onnxruntime

    presets = ["cpu", "paper"] if args.preset == "both" else [args.preset]
    with tempfile.TemporaryDirectory() as tmp:
        results = [bench_preset(p, args.threads, args.repeats, args.warmup, args.exporter, Path(tmp)) for p in presets]
    print(json.dumps({"results": results, "batch": 1, "exporter": args.exporter, "cpu": _cpu_name(),
                      "torch_version": torch.__version__, "onnxruntime_version": onnxruntime.__version__,
                      "note": "one process, interleaved; on a shared machine compare within one run"}, indent=2))


if __name__ == "__main__":
    main()
