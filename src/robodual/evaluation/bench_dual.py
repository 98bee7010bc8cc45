"""`bench dual`: control rate of the dual system with its generalist running concurrently, against
the same generalist driving control alone (re-planning every step, as OpenVLA does).

Three phases, all in one invocation on the same machine:
1. specialist alone: its step latency with the whole CPU (`threads_alone` threads), no generalist;
2. dual: the generalist in a worker process (`generalist_threads`) decoding continuously on the
   newest observation, the control loop (`specialist_threads`) free-running: every tick takes the
   newest generalist output, sets the shifted window by its measured age and runs the specialist.
   `control_hz` = ticks / wall time;
3. generalist only: the worker is gone; the same generalist architecture with all threads runs one
   call per control step. `generalist_only_hz` decodes a single action per call (what OpenVLA
   does, and the fastest way to re-plan every step); `generalist_only_chunk_hz` decodes the whole
   k_g chunk per call, as the dual system's generalist does.

The default generalist is a timing configuration of realistic size (evaluation/timing_generalist.py:
TIMING_CONFIG, ~300M parameters, random weights: decoding time does not depend on them).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from ..envs.base import STATE_KEY
from ..policies.specialist_policy import SpecialistPolicy, SpecialistPolicyConfig
from ..runtime.dual_runtime import DualRuntime
from .timing_generalist import TIMING_CONFIG, timing_generalist
from ..runtime.timing import percentiles
from ..runtime.worker import ProcessWorker, WorkerSpec
from ..specialist.configuration import preset as make_preset
from ..data.stats import NormStats
from .bench import _cpu_name

IMAGE_KEY = "observation.images.rgb"
PROPRIO_DIM = 8


def _specialist(preset: str, action_dim: int, latent_dim: int, image_key: str, seed: int = 0) -> SpecialistPolicy:
    cfg = make_preset(preset, sensor_names=[image_key], action_dim=action_dim, proprio_dim=PROPRIO_DIM,
                      latent_dim=latent_dim)
    torch.manual_seed(seed)
    stats = {"action": NormStats.identity(action_dim), STATE_KEY: NormStats.identity(PROPRIO_DIM)}
    return SpecialistPolicy(SpecialistPolicyConfig(specialist=cfg), stats).eval()


def _params(module) -> int:
    return int(sum(p.numel() for p in module.parameters()))


def _generalist_source(generalist: str | None, threads: int):
    """The worker's spec and a builder of the same generalist in this process (`chunk_size`
    overrides decode fewer steps of the same weights)."""
    if generalist:
        from ..policies.generalist_policy import load_generalist
        from ..policies.pretrained import resolve_policy_dir

        gpath = str(resolve_policy_dir(generalist))
        spec = WorkerSpec("robodual.policies.generalist_policy:load_generalist", {"path": gpath}, threads=threads)

        def build(**overrides):
            g = load_generalist(gpath)
            if overrides:
                g.config.chunk_size = overrides["chunk_size"]
            return g
    else:
        spec = WorkerSpec("robodual.evaluation.timing_generalist:timing_generalist", {"image_key": IMAGE_KEY},
                          threads=threads)

        def build(**overrides):
            return timing_generalist(image_key=IMAGE_KEY, **overrides)
    return spec, build


def _specialist_alone(specialist, worker: ProcessWorker, obs: dict, instruction: str, k_g: int) -> list[float]:
    """Milliseconds per control step of the specialist alone (all threads), conditioned on a real
    generalist-shaped output (the first call also warms the worker up)."""
    worker.wait_ready(900)
    first = worker.wait(obs, instruction, 0, 900)
    alone = []
    for i in range(25):
        t0 = time.perf_counter()
        specialist.select_action(obs, instruction, generalist=first.output, age=i % k_g)
        alone.append((time.perf_counter() - t0) * 1e3)
    return alone[5:]


def _free_running(specialist, worker: ProcessWorker, obs: dict, instruction: str, k_g: int, image_key: str,
                  seconds: float) -> tuple[list, dict, float]:
    """The dual system free-running for `seconds`, the generalist decoding beside it: the tick
    records, the runtime's summary and the seconds it ran."""
    runtime = DualRuntime(specialist, worker, k_g=k_g, image_keys=[image_key], staleness_limit=10**9)
    runtime.step(obs, instruction)  # tick 0 waits for a fresh output
    runtime.records.clear()
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        runtime.step(obs, instruction)
    return runtime.records, runtime.summary(), time.perf_counter() - t0


def _generalist_alone_hz(build, obs: dict, image_key: str, instruction: str, steps: int) -> dict:
    """The same generalist alone, one call per control step: decoding one action, and a chunk."""
    images = {image_key: torch.as_tensor(obs[image_key])[None]}

    def steps_per_s(g) -> tuple[float, list[float]]:
        g.generate(images, [instruction])  # warm-up
        times = []
        for _ in range(steps):
            t = time.perf_counter()
            g.generate(images, [instruction])
            times.append(time.perf_counter() - t)
        return 1.0 / float(np.mean(times)), [round(x * 1e3, 1) for x in times]

    out = {}
    with torch.inference_mode():
        for name, overrides in (("one", {"chunk_size": 1}), ("chunk", {})):
            g = build(**overrides)
            g.eval()
            g.warmup()
            out[name] = steps_per_s(g)
            del g
    return out


def bench_dual(
    *,
    generalist: str | None = None,
    specialist_preset: str = "cpu",
    seconds: float = 20.0,
    generalist_threads: int = 1,
    specialist_threads: int = 1,
    threads_alone: int | None = None,
    generalist_only_steps: int = 3,
    instruction: str = "open the drawer",
) -> dict:
    threads_alone = threads_alone or generalist_threads + specialist_threads
    old_threads = torch.get_num_threads()
    spec, build = _generalist_source(generalist, generalist_threads)
    worker = ProcessWorker(spec, hang_timeout_s=600)
    try:
        # The generalist's config: read it from a copy built here (cheap next to the worker's start).
        torch.set_num_threads(threads_alone)
        gen_main = build()
        gcfg = gen_main.config
        gen_params = _params(gen_main)
        latent_dim, action_dim, k_g, gsize = gen_main.latent_dim, gcfg.action_dim, gcfg.chunk_size, gcfg.image_size
        del gen_main
        image_key = gcfg.image_keys[0]
        rng = np.random.default_rng(0)
        obs = {image_key: rng.integers(0, 256, (gsize, gsize, 3), dtype=np.uint8),
               STATE_KEY: rng.normal(size=PROPRIO_DIM).astype(np.float32)}
        specialist = _specialist(specialist_preset, action_dim, latent_dim, image_key)
        alone = _specialist_alone(specialist, worker, obs, instruction, k_g)  # 1. all threads
        torch.set_num_threads(specialist_threads)  # 2. the dual system
        recs, summary, dual_s = _free_running(specialist, worker, obs, instruction, k_g, image_key, seconds)
        outputs_used = len({r.generalist_tick for r in recs})
    finally:
        worker.close()
    torch.set_num_threads(threads_alone)  # 3. the generalist alone
    hz = _generalist_alone_hz(build, obs, image_key, instruction, generalist_only_steps)
    (one_hz, one_ms), (chunk_hz, chunk_ms) = hz["one"], hz["chunk"]
    torch.set_num_threads(old_threads)

    control_hz = len(recs) / dual_s
    return {
        "control_hz": round(control_hz, 2),
        "generalist_only_hz": round(one_hz, 3),
        "ratio": round(control_hz / one_hz, 1),
        "generalist_only_chunk_hz": round(chunk_hz, 3),
        "ratio_vs_chunk": round(control_hz / chunk_hz, 1),
        "latency_ms": {
            "dual_tick": summary["tick_ms"],
            "dual_specialist": summary["specialist_ms"],
            "specialist_alone": percentiles(alone),
            "generalist_call_in_dual": summary["generalist_ms"],
            "generalist_only_one_action": one_ms,
            "generalist_only_chunk": chunk_ms,
        },
        "thread_split_cost": round(summary["specialist_ms"]["p50"] / percentiles(alone)["p50"], 2),
        "age_ticks": summary["age_ticks"],
        "ticks": len(recs),
        "tick_ms_per_tick": [round(r.tick_ms, 3) for r in recs if r.tick_ms is not None],  # for a histogram
        "generalist_outputs_used": outputs_used,
        "ticks_without_generalist_actions": summary["ticks_without_generalist_actions"],
        "generalist": {
            "source": generalist or "timing config (random weights)",
            "params": gen_params,
            "config": {k: getattr(gcfg, k) for k in TIMING_CONFIG} if not generalist else None,
            "k_g": k_g,
            "image_size": gsize,
        },
        "specialist": {"preset": specialist_preset, "params": _params(specialist.model)},
        "threads": {"generalist": generalist_threads, "specialist": specialist_threads, "alone": threads_alone},
        "seconds": round(dual_s, 1),
        "cpu": _cpu_name(),
        "torch": torch.__version__,
    }
