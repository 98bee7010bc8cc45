"""What `robodual eval` runs: one documented, self-validating config, and the function that runs it."""

from __future__ import annotations

import math
from dataclasses import dataclass

from .rollout import DEFAULT_EVAL_SEED_START


@dataclass
class EvalConfig:
    """Roll a policy out in simulation on seeds collection never used.

    Args:
        policy: a training run or policy directory.
        tasks: comma list of task names (with or without -v3), or mt10 / mt50.
        out: directory for eval_info.json and the videos.
        env: the simulator (metaworld, aloha).
        episodes: episodes per task.
        seeds: "A-B" or "A,B,C" (default: the seeds from 100000 on, which collection never uses).
        instructions: "train" (each task's training instruction), "heldout" (its held-out
            paraphrases), "phrasings" (its training phrasings), or a JSON file {task:
            [instruction, ...]} ("./heldout" for a file of that name); episode i gets instruction
            i mod their number, and eval_info.json reports success per instruction.
        opposite: also run each shared-scene task's scene (drawer, door, window open/close) with
            its opposite task's instructions (from --instructions) and report in eval_info.json
            "opposite" how often the policy did the scene's task instead of what it was told.
        variations: comma list of scene variations to evaluate under (position, distractors,
            background, object-appearance, lighting, camera; ALOHA: distractors, background,
            lighting), each drawn from the episode's seed (see docs/generalization.md);
            eval_info.json records them ("variations", "variation_ranges") and each episode's
            drawn "variation_params". Not with --opposite.
        max_steps: steps per episode (default: the env's).
        videos: episodes per task to record (the first ones), as videos/<task>_ep<i>_seed<seed>.mp4.
        video_size: side in pixels of the videos' viewing camera; the policy's own view, upscaled to
            the same height, is shown beside it (frames video_size x 2 video_size).
        video_camera: the simulator camera the videos show (default: the env's overall view,
            Meta-World corner2, ALOHA angle); rendered by a renderer of its own, so what the
            policy sees is unchanged.
        num_envs: environments stepped together, the policy batched across them (1: one episode
            after the other). Every episode's scene and sampling noise come from its seed alone,
            so any num_envs gives the same episodes as 1, up to float rounding of the batch.
        guidance_scale: override the policy's classifier-free guidance scale.
        guidance_interval: override the noise levels guidance applies to, "low,high" as
            t / (T - 1) of a denoising step's timestep (e.g. 0,1: every step, the paper's;
            0.8,1: the first of 5 steps, the default of new checkpoints).
        timestep_spacing: override which training steps DDIM sampling visits ("linspace", the
            default of new checkpoints; "trailing"; "leading", diffusers' default).
        inference: how the specialist samples: "auto" (default: the ONNX graph on a CPU with
            onnxruntime, else the fast path), "ort", "fast" or "eager" (see
            `specialist.diffusion.sample`); eval_info.json records it.
        replan_every: generalist-only: actions executed of each chunk (1 = re-plan every step).
        runtime: dual policies: "simulated" (default: the generalist asynchronous on simulated time,
            its outputs arriving after their measured latency) or "sync" (the paper's blocking loop).
        control_hz: dual policies: control rate of simulated time.
        generalist_latency: dual, simulated: a fixed generalist latency in seconds instead of the
            measured one (e.g. a 7B VLA's).
        staleness_limit: dual: ticks after which a stale generalist makes the robot hold (default: the
            checkpoint's latency_max, the oldest output training covered).
        generalist_every: dual, sync: ticks between generalist calls.
        device: torch device of the policy.
        threads: torch CPU threads.
    """

    policy: str
    tasks: str
    out: str
    env: str = "metaworld"
    episodes: int = 10
    seeds: str | None = None
    instructions: str = "train"
    opposite: bool = False
    variations: str | None = None
    max_steps: int | None = None
    videos: int = 1
    video_size: int = 256
    video_camera: str | None = None
    num_envs: int = 1
    guidance_scale: float | None = None
    guidance_interval: tuple[float, float] | None = None
    timestep_spacing: str | None = None
    inference: str = "auto"
    replan_every: int | None = None
    runtime: str | None = None
    control_hz: float = 20.0
    generalist_latency: float | None = None
    staleness_limit: int | None = None
    generalist_every: int | None = None
    device: str = "cpu"
    threads: int | None = None

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, expected: str) -> None:
            if not ok:
                raise ValueError(f"eval config: {name} must be {expected}, got {getattr(self, name)!r}")

        need(self.episodes > 0, "episodes", "> 0")
        need(self.videos >= 0, "videos", ">= 0")
        need(isinstance(self.video_size, int) and 16 <= self.video_size <= 2048, "video_size", "16 to 2048 pixels")
        need(self.video_camera is None or (isinstance(self.video_camera, str) and self.video_camera.strip() != ""),
             "video_camera", "a camera name of the env")
        need(isinstance(self.num_envs, int) and self.num_envs >= 1, "num_envs", ">= 1")
        need(self.max_steps is None or self.max_steps > 0, "max_steps", "> 0")
        need(self.guidance_scale is None or (math.isfinite(self.guidance_scale) and self.guidance_scale >= 0),
             "guidance_scale", "a finite number >= 0")
        if isinstance(self.guidance_interval, list):  # as JSON stores it
            self.guidance_interval = tuple(self.guidance_interval)
        from ..specialist.configuration import TIMESTEP_SPACINGS, valid_guidance_interval

        need(self.guidance_interval is None or valid_guidance_interval(self.guidance_interval),
             "guidance_interval", "two numbers low,high with 0 <= low <= high <= 1")
        from ..specialist.diffusion import INFERENCE_MODES

        need(self.timestep_spacing is None or self.timestep_spacing in TIMESTEP_SPACINGS, "timestep_spacing",
             " or ".join(repr(m) for m in TIMESTEP_SPACINGS))

        need(self.inference in INFERENCE_MODES, "inference", " or ".join(repr(m) for m in INFERENCE_MODES))
        need(self.runtime in (None, "simulated", "sync"), "runtime",
             "'simulated' or 'sync' ('process' is for robots: robodual serve, and bench dual)")
        need(math.isfinite(self.control_hz) and self.control_hz > 0, "control_hz", "> 0")
        need(self.generalist_latency is None or self.generalist_latency >= 0, "generalist_latency", ">= 0 seconds")
        need(self.staleness_limit is None or self.staleness_limit > 0, "staleness_limit", "> 0 ticks")
        need(self.generalist_every is None or self.generalist_every > 0, "generalist_every", "> 0 ticks")
        need(self.threads is None or self.threads > 0, "threads", "> 0")
        if self.instructions is None:  # configs written before the instruction sets
            self.instructions = "train"
        need(isinstance(self.instructions, str) and self.instructions.strip() != "", "instructions",
             "train, heldout, phrasings or a JSON file")
        if isinstance(self.variations, (list, tuple)):
            self.variations = ",".join(str(v) for v in self.variations)
        if self.variations is not None:
            from ..envs.variations import check_supported, parse_variations

            try:
                names = parse_variations(self.variations)
                check_supported(self.env, names)
            except ValueError as e:
                raise ValueError(f"eval config: variations: {e}") from None
            self.variations = ",".join(names) or None  # canonical: the same variations, the same value
            if self.variations and self.opposite:
                raise ValueError("eval config: --opposite runs its opposite-task scenes without scene variations; "
                                 "evaluate --variations and --opposite in separate runs")

    @property
    def sampling(self):
        """The specialist's sampling options this evaluation sets (None fields: the checkpoint's)."""
        from ..specialist.sampling import SamplingOptions

        return SamplingOptions(guidance_scale=self.guidance_scale, guidance_interval=self.guidance_interval,
                               timestep_spacing=self.timestep_spacing, inference=self.inference)

    @property
    def dual_flags(self) -> dict:
        return {"runtime": self.runtime, "generalist_latency": self.generalist_latency,
                "staleness_limit": self.staleness_limit, "generalist_every": self.generalist_every}


def training_datasets(policy) -> list[str]:
    """The dataset directories a policy's checkpoints record they trained on (its own, and a dual
    policy's specialist's)."""
    out = []
    for p in (policy, getattr(policy, "specialist", None)):
        extra = getattr(p, "extra", None)
        if extra is None:
            extra = getattr(getattr(p, "config", None), "extra", None) or {}
        d = extra.get("dataset") if isinstance(extra, dict) else None
        if d and d not in out:
            out.append(d)
    return out


def _ranges(seeds: list[int]) -> str:
    seeds = sorted(set(seeds))
    parts, start = [], None
    for i, s in enumerate(seeds):
        if start is None:
            start = s
        if i + 1 == len(seeds) or seeds[i + 1] != s + 1:
            parts.append(str(start) if start == s else f"{start}-{s}")
            start = None
    return ",".join(parts)


def check_unseen_seeds(policy, tasks: list[str], seeds: list[int]) -> None:
    """Refuse evaluation seeds that collected a demonstration the policy trained on (a task's
    tried seeds, successful or not, in its dataset's meta/robodual_collection.json), naming both
    ranges. A dataset that is no longer there, or was not written by `collect`, is not checked."""
    from pathlib import Path

    from ..data.lerobot.layout import read_extra
    from ..envs.collect import COLLECTION_META

    for d in training_datasets(policy):
        if not Path(d).is_dir():
            continue
        meta = read_extra(Path(d), COLLECTION_META) or {}
        for task in tasks:
            entry = (meta.get("per_task") or {}).get(task)
            if not entry:
                continue
            used = set(entry.get("seeds", [])) | set(entry.get("failed_seeds", []))
            clash = used & set(seeds)
            if clash:
                raise ValueError(
                    f"eval config: seeds {_ranges(seeds)} overlap the seeds {_ranges(list(used))} that collected "
                    f"the {task!r} demonstrations of {d} (which the policy trained on) in {_ranges(list(clash))}; "
                    "evaluate on seeds collection never used (the default starts at "
                    f"{DEFAULT_EVAL_SEED_START})")


def run_eval(cfg: EvalConfig) -> dict:
    """Load the policy, wrap a dual one in its runtime, evaluate; returns eval_info."""
    from ..envs import resolve_tasks
    from ..policies import from_pretrained
    from .rollout import INSTRUCTION_SETS, evaluate, load_instructions, parse_seeds, write_eval_info

    if cfg.threads:
        import torch

        torch.set_num_threads(cfg.threads)
    tasks = resolve_tasks(cfg.env, cfg.tasks)
    texts = load_instructions(cfg.instructions, tasks, cfg.env)
    seeds = parse_seeds(cfg.seeds, cfg.episodes)
    if cfg.opposite:
        from .robustness import opposite_task, opposite_task_rate

        scenes = [t for t in tasks if opposite_task(cfg.env, t) is not None]
        if not scenes:
            raise ValueError(f"--opposite: none of {tasks} shares its scene with an opposite task "
                             "(drawer, door, window open/close)")
    from ..specialist.sampling import SamplingOptions

    policy = from_pretrained(cfg.policy, device=cfg.device)
    check_unseen_seeds(policy, tasks, seeds)
    if hasattr(policy, "sampling"):  # a specialist or dual policy
        policy.set_sampling(cfg.sampling)
    elif cfg.sampling != SamplingOptions():
        set_flags = [f"--{k.replace('_', '-')}" for k, v in cfg.sampling.to_dict().items()
                     if v is not None and v != "auto"]
        raise ValueError(f"{', '.join(set_flags)}: a {policy.kind} policy has no specialist to sample")
    if cfg.replan_every is not None:
        if policy.kind != "generalist":
            raise ValueError("--replan-every applies to generalist-only policies")
        policy.replan_every = cfg.replan_every
    set_dual = [k for k, v in cfg.dual_flags.items() if v is not None]
    if policy.kind != "dual":
        if set_dual:
            raise ValueError(f"--{', --'.join(k.replace('_', '-') for k in set_dual)}: only for dual policies")
    else:
        from ..runtime import RuntimePolicy, make_runtime

        mode = cfg.runtime or "simulated"
        dual = policy

        def factory():
            return make_runtime(dual, mode, control_hz=cfg.control_hz, staleness_limit=cfg.staleness_limit,
                                generalist_every=cfg.generalist_every, generalist_latency_s=cfg.generalist_latency)

        policy = RuntimePolicy(dual, factory(), mode, factory=factory)
    extra = {"instructions": cfg.instructions, "inference": cfg.inference}
    if hasattr(policy, "sampling"):  # what it sampled with, every setting resolved
        spec = getattr(policy, "specialist", policy)
        extra["sampling"] = spec.sampling.resolved(spec.config.specialist).to_dict()
    if cfg.timestep_spacing is not None:
        extra["timestep_spacing"] = cfg.timestep_spacing
    if cfg.guidance_interval is not None:
        extra["guidance_interval"] = list(cfg.guidance_interval)
    info = evaluate(
        policy, env_name=cfg.env, tasks=tasks, episodes=cfg.episodes, out=cfg.out,
        seeds=seeds, instructions=texts, max_steps=cfg.max_steps, videos=cfg.videos,
        num_envs=cfg.num_envs, video_size=cfg.video_size, video_camera=cfg.video_camera, extra=extra,
        variations=cfg.variations,
    )
    if cfg.opposite:
        # a file: its entries for the opposite tasks (those not in it: their training instruction)
        spec = cfg.instructions if cfg.instructions in INSTRUCTION_SETS else texts
        info["opposite"] = opposite_task_rate(
            policy, env_name=cfg.env, tasks=scenes, episodes=cfg.episodes, seeds=seeds, instructions=spec,
            max_steps=cfg.max_steps, num_envs=cfg.num_envs, progress=True,
        )
        write_eval_info(cfg.out, info)
    return info


__all__ = ["DEFAULT_EVAL_SEED_START", "EvalConfig", "run_eval"]
