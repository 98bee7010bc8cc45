"""Latency of one specialist control step on this machine.

One control step is what `SpecialistPolicy.predict_chunk` does after `build_condition`: uint8
camera images -> float, the sensor encoders (ViT) + perceiver resamplers, the condition tokens and
cross-attention keys/values for both guidance branches, then the DDIM steps (5 in the paper) with
classifier-free guidance run as one 2B batch, and un-normalisation. `bench_specialist` times the
whole step and, separately, its two halves (observation encoding vs. denoising loop), all in one
process and interleaved, so the numbers are comparable with each other even on a busy machine.
It also counts the step's FLOPs and sets them against a matmul peak measured in the same run.
"""

from __future__ import annotations

import copy
import platform
import statistics
import time
from typing import Any, Callable

import numpy as np
import torch

from ..data.stats import NormStats
from ..policies.specialist_policy import SpecialistPolicy, SpecialistPolicyConfig
from ..records import SpecialistCondition
from ..specialist import diffusion as _diffusion
from ..specialist import inference as _inference
from ..specialist.configuration import preset as make_preset

ACTION_DIM = 7
PROPRIO_DIM = 8
LATENT_DIM = 384
LATENT_TOKENS = 16
# "bfloat16": the whole model and the condition in bf16; "bfloat16-sensors": only the sensor
# encoders + resamplers (the bulk of the FLOPs at batch 1) in bf16, the DiT in float32.
DTYPES = ("float32", "bfloat16", "bfloat16-sensors")


def _cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def build_policy(preset: str, *, image_size: int | None = None, cameras: int = 1, seed: int = 0,
                 overrides: dict | None = None) -> SpecialistPolicy:
    """A randomly initialised policy for the preset (action_dim 7, proprio_dim 8, latent_dim 384);
    overrides: further SpecialistConfig fields (e.g. chunk_size)."""
    if cameras < 1:
        raise ValueError(f"cameras must be >= 1, got {cameras}")
    names = ["observation.images.rgb"] if cameras == 1 else [f"observation.images.cam{i}" for i in range(cameras)]
    cfg = make_preset(preset, sensor_names=names, action_dim=ACTION_DIM, proprio_dim=PROPRIO_DIM, latent_dim=LATENT_DIM,
                      **(overrides or {}))
    if image_size is not None:
        for s in cfg.sensors:
            s.image_size = image_size
        cfg.validate()
    torch.manual_seed(seed)
    stats = {"action": NormStats.identity(ACTION_DIM), "observation.state": NormStats.identity(PROPRIO_DIM)}
    return SpecialistPolicy(SpecialistPolicyConfig(specialist=cfg), stats).eval()


def _timeit(fn: Callable[[], Any]) -> float:
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1e3


def _p(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


def bench_specialist(
    preset: str,
    *,
    image_size: int | None = None,
    cameras: int = 1,
    threads: int | None = None,
    repeats: int = 50,
    warmup: int = 5,
    dtype: str = "float32",
    baseline: bool = False,
    inference: str = "auto",
    flops: bool = True,
    overrides: dict | None = None,
) -> dict:
    """Median latency (ms) of one specialist control step at batch 1, and where it goes.

    preset: "paper" (Table 5) or "cpu". image_size overrides every sensor's resolution; cameras
    is the number of RGB views (each with its own encoder). threads sets torch's intra-op threads
    for the run (restored afterwards). dtype "bfloat16" converts the model and the condition to
    bf16, "bfloat16-sensors" only the sensor encoders + resamplers (neither is the paper's
    precision: `precision_check` reports the deviation of sampled chunks from float32). baseline=True also times the plain
    module code (`sample(..., inference="eager")`: no inference fast paths, the scheduler's own
    `step`) in the same process; "inference" says which path the timed step took. inference
    ("auto" | "fast" | "eager" | "ort") is the policy's `inference` for the timed step; when the
    step runs the ONNX graph ("ort", auto's choice on a CPU with onnxruntime) the fast path's step
    is timed beside it (fast_step_ms, speedup_vs_fast) and the parts are the fast path's. flops=True counts
    the step's FLOPs (`step_flops`) and measures this machine's matmul peak at the step's dtype
    (`peak`) in the same run: `peak_fraction` is step_flops / step time / peak. overrides: further
    SpecialistConfig fields of the preset (e.g. {"chunk_size": 16}).

    Returned keys: step_ms (median) / step_ms_p90 of the whole control step; encode_ms (uint8 ->
    float, sensor encoders + resamplers, condition tokens and cross-attention K/V of both
    branches) of which sensor_ms is the image part; denoise_ms (the DDIM loop with guidance),
    both on `parts_inference`; "inference" is the path the step took;
    plus the configuration, parameter counts and environment.
    """
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {DTYPES}, got {dtype!r}")
    if inference not in _diffusion.INFERENCE_MODES:
        raise ValueError(f"inference must be one of {_diffusion.INFERENCE_MODES}, got {inference!r}")
    if repeats < 1 or warmup < 0:
        raise ValueError("need repeats >= 1 and warmup >= 0")
    old_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        return _bench(preset, image_size, cameras, repeats, warmup, dtype, baseline, inference, flops, overrides)
    finally:
        torch.set_num_threads(old_threads)


def _bench(preset, image_size, cameras, repeats, warmup, dtype, baseline, inference="auto", flops=True,
           overrides=None) -> dict:
    policy = build_policy(preset, image_size=image_size, cameras=cameras, overrides=overrides)
    policy.inference = inference
    model, cfg = policy.model, policy.config.specialist
    parts = model.parameter_breakdown()
    precision = _precision_check(policy, dtype) if dtype != "float32" else None
    _convert(model, dtype)
    cond_dtype = torch.bfloat16 if dtype == "bfloat16" else torch.float32
    sizes = [s.image_size for s in cfg.sensors]
    g = torch.Generator().manual_seed(0)
    images = {
        s.name: torch.randint(0, 256, (1, s.image_size, s.image_size, s.channels), dtype=torch.uint8, generator=g)
        for s in cfg.sensors
    }
    state = torch.randn(1, PROPRIO_DIM, generator=g)
    latents = torch.randn(1, LATENT_TOKENS, LATENT_DIM, generator=g)
    latents_mask = torch.ones(1, LATENT_TOKENS, dtype=torch.bool)
    noise_gen = torch.Generator().manual_seed(1)

    def condition():
        cond = policy.build_condition(state, images)  # uint8 -> float images, normalised proprio
        cond.latents, cond.latents_mask = latents, latents_mask
        return cond.to("cpu", cond_dtype) if cond_dtype != torch.float32 else cond

    def step():  # == SpecialistPolicy.predict_chunk(build_condition(...))
        return policy.predict_chunk(condition(), generator=noise_gen)

    # the path predict_chunk takes (the policy's `inference`, "auto" by default). The parts are
    # timed on the module-level path under it ("fast" under the "ort" graph, which has no parts).
    step_path = _diffusion.resolve_inference(model, policy.scheduler, getattr(policy, "inference", "auto"), condition())
    fast = step_path in ("fast", "ort")
    path = "fast" if fast else "eager"

    def fast_step():  # the same step through specialist/inference.py, beside the graph
        with torch.inference_mode():
            return _diffusion.sample(model, policy.scheduler, condition(), noise_gen, inference="fast")

    def encode():
        with torch.inference_mode():
            return _diffusion.encode_for_sampling(model, condition(), inference=path)

    def sensors():
        with torch.inference_mode():
            images = condition().images
            return _inference.encode_sensors(model, images) if fast else model.encode_sensors(images)

    with torch.inference_mode():
        enc, use_cfg = encode()
        x0 = torch.randn(1, cfg.chunk_size, cfg.action_dim, generator=g).to(enc.cond_vec.dtype)

    def denoise():
        with torch.inference_mode():
            return _diffusion.denoise_loop(model, policy.scheduler, enc, x0, use_cfg=use_cfg, inference=path)

    def reference_step():  # the plain module code and the scheduler's own step
        x = _diffusion.sample(model, policy.scheduler, condition(), noise_gen, inference="eager")
        return policy.stats["action"].unnormalize(x.float())

    fns = {"step": step, "encode": encode, "sensor": sensors, "denoise": denoise}
    if step_path == "ort":
        fns["fast_step"] = fast_step
    if baseline:
        fns["baseline_step"] = reference_step
    for _ in range(warmup):
        for f in fns.values():
            f()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):  # interleaved, so that load from other processes hits all parts alike
        for k, f in fns.items():
            times[k].append(_timeit(f))

    out: dict[str, Any] = {
        "preset": preset,
        "trainable_params": int(parts["trainable"]),
        "params_breakdown": {k: int(v) for k, v in parts.items()},
        "step_ms": statistics.median(times["step"]),
        "step_ms_p90": _p(times["step"], 90),
        "step_ms_min": min(times["step"]),
        "encode_ms": statistics.median(times["encode"]),
        "sensor_ms": statistics.median(times["sensor"]),
        "denoise_ms": statistics.median(times["denoise"]),
        "denoise_ms_per_step": statistics.median(times["denoise"]) / cfg.num_inference_steps,
        "denoise_steps": cfg.num_inference_steps,
        "guidance": {
            "scale": cfg.guidance_scale,
            "conditions": list(cfg.guided_conditions),
            "batched_branches": 2 if use_cfg else 1,
        },
        "image_size": sizes[0] if len(set(sizes)) == 1 else sizes,
        "cameras": len(cfg.sensors),
        "chunk_size": cfg.chunk_size,
        "threads": torch.get_num_threads(),
        "dtype": dtype,
        "inference": step_path,
        "parts_inference": path,
        "repeats": repeats,
        "warmup": warmup,
        "torch_version": torch.__version__,
        "device": "cpu",
        "cpu": _cpu_name(),
    }
    if precision is not None:
        out["precision_check"] = precision
    if flops:
        def eager_step():  # reference_step outside inference mode (FlopCounterMode tracks modules by autograd)
            cond = condition()
            enc, guide = _diffusion.encode_branches(model, cond, None, False)
            x = torch.randn(1, cfg.chunk_size, cfg.action_dim, generator=noise_gen, dtype=enc.cond_vec.dtype)
            return _diffusion._denoise(model, policy.scheduler, enc, x, guide, None, None, noise_gen, False)

        n = count_flops(eager_step)
        peak = matmul_peak(torch.bfloat16 if dtype == "bfloat16" else torch.float32)
        achieved = n / (out["step_ms"] * 1e-3) / 1e9
        out["step_flops"] = n
        out["step_gflops_per_s"] = achieved
        out["peak"] = peak
        out["peak_fraction"] = achieved / peak["gflops_per_s"]
    if step_path == "ort":
        out["fast_step_ms"] = statistics.median(times["fast_step"])
        out["speedup_vs_fast"] = out["fast_step_ms"] / out["step_ms"]
    if baseline:
        b = statistics.median(times["baseline_step"])
        out["baseline_step_ms"] = b
        out["speedup_vs_baseline"] = b / out["step_ms"]
    return out


def count_flops(fn: Callable[[], Any]) -> int:
    """FLOPs of one call of `fn` (matmuls, convolutions and attention, as torch's FlopCounterMode
    counts them: 2 per multiply-add; element-wise ops are not counted)."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:  # grad mode on: its module tracking hooks into autograd
        fn()
    return int(counter.get_total_flops())


def matmul_peak(dtype: torch.dtype = torch.float32, n: int = 1024, repeats: int = 10) -> dict:
    """This machine's measured matmul throughput (best of `repeats` n x n x n products) at the
    current torch thread count: the reference for a step's `peak_fraction`."""
    g = torch.Generator().manual_seed(0)
    a, b = (torch.randn(n, n, generator=g).to(dtype) for _ in range(2))
    a @ b  # warm-up (oneDNN / BLAS kernel selection)
    best = min(_timeit(lambda: a @ b) for _ in range(repeats))
    return {"gflops_per_s": 2 * n**3 / (best * 1e-3) / 1e9, "dtype": str(dtype).replace("torch.", ""),
            "matmul": n, "threads": torch.get_num_threads()}


def _convert(model: torch.nn.Module, dtype: str) -> None:
    if dtype == "bfloat16":
        model.to(torch.bfloat16)
    elif dtype == "bfloat16-sensors":
        model.sensors.to(torch.bfloat16)


def _precision_check(policy: SpecialistPolicy, dtype: str, seed: int = 0) -> dict:
    """Max |difference| of sampled (normalised, in [-1, 1]) action chunks between float32 and
    `dtype`, with the same noise, on a copy of the model whose weights are perturbed so that every
    adaLN-Zero branch is open (a fresh model's output does not depend on its input at all)."""
    ref = copy.deepcopy(policy.model)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in ref.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.02)
    low = copy.deepcopy(ref)
    _convert(low, dtype)
    cfg = ref.cfg
    cond = SpecialistCondition(
        proprio=torch.randn(4, PROPRIO_DIM, generator=g),
        images={s.name: torch.rand(4, s.channels, s.image_size, s.image_size, generator=g) for s in cfg.sensors},
        latents=torch.randn(4, LATENT_TOKENS, LATENT_DIM, generator=g),
        latents_mask=torch.ones(4, LATENT_TOKENS, dtype=torch.bool),
    )
    noise = torch.randn(4, cfg.chunk_size, cfg.action_dim, generator=g)
    a = _diffusion.sample(ref, policy.scheduler, cond, noise=noise)
    lc = cond.to("cpu", torch.bfloat16) if dtype == "bfloat16" else cond
    b = _diffusion.sample(low, policy.scheduler, lc, noise=noise.to(lc.proprio.dtype))
    err = (a.float() - b.float()).abs()
    return {"max_abs_err": float(err.max()), "mean_abs_err": float(err.mean()), "samples": 4}


def bench_generalist(path: str | None = None, *, threads: int | None = None, repeats: int = 20, warmup: int = 3,
                     instruction: str = "open the drawer") -> dict:
    """Median time to decode one action chunk at batch 1 (greedy, with the backend's KV cache).

    path: a trained generalist (run or policy directory); default: a randomly initialised tiny
    generalist of the size the project trains for Meta-World (timing does not depend on weights).
    """
    from ..generalist.configuration import TinyGeneralistConfig
    from ..generalist.tiny import TinyGeneralist
    from ..policies.generalist_policy import GeneralistPolicy

    old_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        if path:
            gen = GeneralistPolicy.from_pretrained(path).generalist
        else:
            cfg = TinyGeneralistConfig(action_dim=4, image_keys=["observation.images.topview"], image_size=64)
            gen = TinyGeneralist(cfg)
        gen.eval()
        cfg = gen.config
        rng = np.random.default_rng(0)
        images = {k: torch.as_tensor(rng.integers(0, 256, (1, cfg.image_size, cfg.image_size, 3), dtype=np.uint8))
                  for k in cfg.image_keys}
        times = []
        with torch.inference_mode():
            for i in range(warmup + repeats):
                t0 = time.perf_counter()
                gen.generate(images, [instruction])
                if i >= warmup:
                    times.append((time.perf_counter() - t0) * 1e3)
        parts = gen.parameter_breakdown()
        return {
            "backend": cfg.backend,
            "params": int(parts["total"]),
            "trainable_params": int(parts.get("trainable", parts["total"])),
            "chunk_ms": float(np.median(times)),
            "chunk_ms_p90": float(np.percentile(times, 90)),
            "chunk_size": cfg.chunk_size,
            "action_dim": cfg.action_dim,
            "image_size": cfg.image_size,
            "threads": torch.get_num_threads(),
            "torch_version": torch.__version__,
            "weights": path or "random",
        }
    finally:
        torch.set_num_threads(old_threads)
