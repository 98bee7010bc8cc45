"""`robodual quickstart`: the whole dual-system pipeline on an embedded default, on a CPU.

Collects scripted Meta-World demonstrations, trains the tiny VLA generalist on them (or, with
`generalist="tiny-mt50-aux"`, fine-tunes a shipped pretrained one, whose 41 pretraining tasks
exclude the quickstart's), caches its outputs on every training frame, trains the `cpu` preset
specialist conditioned on them (latency-aware), and evaluates the dual policy, the generalist
running asynchronously on simulated time, on seeds the demonstrations never used.
`specialist_only` (`--specialist-only`) skips the generalist and its cache. The README states
what each reaches and takes.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from .specialist.sampling import SamplingOptions


@dataclass
class QuickstartPlan:
    """What the quickstart runs. Each stage resumes where a killed run stopped."""

    # Tasks whose goal is an object the camera sees clearly (no few-pixel goal markers).
    tasks: list[str] = field(
        default_factory=lambda: ["drawer-open", "drawer-close", "button-press-topdown", "handle-press"]
    )
    # topview moves ~0.55 px per cm of object displacement at 64 px, the most of Meta-World's cameras
    cameras: list[str] = field(default_factory=lambda: ["topview"])
    image_size: int = 64
    episodes: int = 30
    # the dual system (the generalist, its cache, a specialist conditioned on it) or the specialist alone
    dual: bool = True
    # the tiny VLA generalist: None trains it from scratch; a shipped name (e.g. "tiny-mt50") or a
    # generalist directory is fine-tuned from (its camera slot takes the quickstart's camera)
    pretrained_generalist: str | None = None
    generalist_steps: int = 3000
    generalist_batch_size: int = 64
    generalist_lr: float = 1e-3
    cache_batch_size: int = 32
    # the specialist
    steps: int = 3000
    batch_size: int = 64
    lr: float = 3e-4  # the paper's 1e-4 is for long GPU runs; a short CPU run learns faster at 3e-4
    # how the specialist samples, written into its checkpoint as what it was measured with
    # (unset fields: the config's defaults, the paper's scale 3 on the first denoising step only)
    sampling: SamplingOptions = field(default_factory=SamplingOptions)
    # specialist only: one instruction string per task and the text encoder's token states, the
    # settings its figure was measured with (the trainer's defaults did no better: README). The dual
    # specialist trains with the defaults (instruction augmentation; its latents are the generalist's).
    instruction_augmentation: bool = True
    text_pooling: str | None = None
    eval_episodes: int = 20
    eval_max_steps: int = 300
    eval_num_envs: int = 4  # how the evaluation runs, not what it measures


DUAL = QuickstartPlan()
# The dual quickstart on a pretrained generalist (`--generalist NAME|DIR`): a short fine-tune, with
# the recipe the C2 experiments measured (1000 steps at lr 3e-4, a tenth of them warm-up; with it
# tiny-mt50-aux's fine-tune solves 31-54% of their episodes alone, docs/experiments.md).
FINE_TUNED = QuickstartPlan(pretrained_generalist="tiny-mt50-aux", generalist_steps=1000, generalist_lr=3e-4)
# Measured on this plan with guidance 1 (README); scale 3 on every step, the paper's, did worse.
SPECIALIST_ONLY = QuickstartPlan(dual=False, sampling=SamplingOptions(guidance_scale=1.0),
                                 instruction_augmentation=False, text_pooling="tokens")


def _fast(plan: QuickstartPlan) -> QuickstartPlan:
    """A tiny smoke-test version of `plan` (minutes, no learning expected)."""
    return replace(plan, tasks=["handle-press"], episodes=2, generalist_steps=20, generalist_batch_size=8,
                   cache_batch_size=8, steps=20, batch_size=8, eval_episodes=1, eval_max_steps=30, eval_num_envs=1)


def _refuse_other_mode(out: Path, dual: bool) -> None:
    """A quickstart directory resumes its own pipeline only: the specialist run of the other mode
    would be resumed as it was trained (dual or not) and reported under the wrong kind."""
    saved = out / "specialist" / "train_config.json"
    if not saved.is_file():
        return
    try:
        was_dual = json.loads(saved.read_text()).get("generalist") is not None
    except (ValueError, AttributeError):
        raise ValueError(f"quickstart: {saved} is not a readable train config; choose another --out") from None
    if was_dual != dual:
        held = "the dual" if was_dual else "the specialist-only"
        flag = "without --specialist-only" if was_dual else "with --specialist-only"
        raise ValueError(f"quickstart: {out} holds {held} quickstart; run it {flag} to continue it, "
                         "or choose another --out")


def _refuse_other_generalist(out: Path, pretrained: str | None) -> None:
    """A quickstart directory resumes the generalist it began with: from scratch, or fine-tuned."""
    saved = out / "generalist" / "train_config.json"
    if not saved.is_file():
        return
    began = json.loads(saved.read_text()).get("init_from")

    def same(a: str | None, b: str | None) -> bool:
        if a is None or b is None:
            return a is b
        return a == b or (Path(a).exists() and Path(b).exists() and Path(a).resolve() == Path(b).resolve())

    if not same(began, pretrained):
        held = f"a generalist fine-tuned from {began}" if began else "a generalist trained from scratch"
        raise ValueError(f"quickstart: {out} holds {held}; run it with --generalist {began or 'scratch'} "
                         "to continue it, or choose another --out")


def run_quickstart(out: str | Path, threads: int | None = None, fast: bool = False,
                   specialist_only: bool = False, generalist: str | None = None,
                   generalist_steps: int | None = None) -> dict:
    """Run the quickstart into `out`. generalist: a pretrained generalist to fine-tune (a shipped
    name or a directory) instead of training one from scratch ("scratch", the default);
    generalist_steps: its steps (default 1000 fine-tuning, 3000 from scratch)."""
    import torch

    from .envs.collect import collect
    from .evaluation.config import EvalConfig, run_eval
    from .generalist.fingerprint import generalist_fingerprint
    from .policies.generalist_policy import GeneralistPolicy
    from .training.cache_generalist import cache_generalist
    from .training.config import GeneralistTrainConfig, SpecialistTrainConfig
    from .training.train_generalist import train_generalist
    from .training.train_specialist import train_specialist

    if threads:
        torch.set_num_threads(threads)
    if specialist_only and (generalist is not None or generalist_steps is not None):
        raise ValueError("quickstart: --generalist and --generalist-steps need the dual quickstart "
                         "(without --specialist-only)")
    plan = SPECIALIST_ONLY if specialist_only else DUAL
    if generalist not in (None, "scratch"):
        plan = replace(FINE_TUNED, pretrained_generalist=generalist)
    if generalist_steps is not None:
        if generalist_steps < 1:
            raise ValueError(f"quickstart: --generalist-steps must be >= 1, got {generalist_steps}")
        plan = replace(plan, generalist_steps=generalist_steps)
    if fast:
        plan = _fast(plan)
    out = Path(out)
    _refuse_other_mode(out, plan.dual)
    _refuse_other_generalist(out, plan.pretrained_generalist)
    out.mkdir(parents=True, exist_ok=True)
    stages = 5 if plan.dual else 3
    stage = iter(range(1, stages + 1))
    times: dict[str, float] = {}
    t0 = time.perf_counter()

    def timed(name: str, t: float) -> None:
        times[name] = time.perf_counter() - t

    data = out / "dataset"
    print(f"[{next(stage)}/{stages}] collecting {plan.episodes} expert episodes of {plan.tasks} -> {data}")
    collect("metaworld", plan.tasks, plan.episodes, image_size=plan.image_size, cameras=plan.cameras,
            out=data, resume=data.exists())
    timed("collect_s", t0)

    extra: dict = {}
    if plan.dual:
        grun = out / "generalist"
        what = (f"fine-tuning the pretrained generalist {plan.pretrained_generalist}" if plan.pretrained_generalist
                else "training the tiny VLA generalist")
        print(f"[{next(stage)}/{stages}] {what} for {plan.generalist_steps} steps -> {grun}")
        t = time.perf_counter()
        start = ({"init_from": plan.pretrained_generalist} if plan.pretrained_generalist
                 else {"backend": "tiny"})
        gtc = GeneralistTrainConfig(dataset=str(data), out=str(grun), steps=plan.generalist_steps,
                                    batch_size=plan.generalist_batch_size, lr=plan.generalist_lr,
                                    save_every=max(1, plan.generalist_steps // 6), **start)
        gpolicy = train_generalist(gtc, resume=(grun / "train_config.json").is_file())
        timed("train_generalist_s", t)

        cache = out / "cache"
        print(f"[{next(stage)}/{stages}] caching the generalist's outputs on every training frame -> {cache}")
        t = time.perf_counter()
        generalist = GeneralistPolicy.from_pretrained(gpolicy).generalist
        cache_generalist(generalist, generalist_fingerprint(gpolicy), data, cache, batch_size=plan.cache_batch_size,
                         resume=True)
        del generalist
        timed("cache_s", t)
        extra = {"generalist": str(grun), "cache": str(cache)}

    run = out / "specialist"
    what = "dual specialist, conditioned on the generalist," if plan.dual else "specialist"
    print(f"[{next(stage)}/{stages}] training the cpu-preset {what} for {plan.steps} steps -> {run}")
    t = time.perf_counter()
    overrides = plan.sampling.overrides()
    tc = SpecialistTrainConfig(dataset=str(data), out=str(run), preset="cpu", steps=plan.steps,
                               batch_size=plan.batch_size, lr=plan.lr, save_every=max(1, plan.steps // 6),
                               overrides=overrides, instruction_augmentation=plan.instruction_augmentation,
                               text_pooling=plan.text_pooling, **extra)
    policy_dir = train_specialist(tc, resume=(run / "train_config.json").exists())
    timed("train_specialist_s", t)

    kind = "the dual policy (simulated asynchronous runtime)" if plan.dual else "the specialist"
    print(f"[{next(stage)}/{stages}] evaluating {kind} on {plan.eval_episodes} unseen seeds per task")
    t = time.perf_counter()
    info = run_eval(EvalConfig(policy=str(policy_dir), tasks=",".join(plan.tasks), out=str(out / "eval"),
                               episodes=plan.eval_episodes, max_steps=plan.eval_max_steps,
                               num_envs=plan.eval_num_envs, threads=threads))
    timed("eval_s", t)
    timed("total_s", t0)

    summary = {
        "policy_kind": "dual" if plan.dual else "specialist",
        "per_task_pc_success": {t: v["pc_success"] for t, v in info["per_task"].items()},
        "per_task_ci95": {t: v["ci95"] for t, v in info["per_task"].items()},
        "overall_pc_success": info["overall"]["pc_success"],
        "overall_ci95": info["overall"].get("ci95"),
        "times_s": {k: round(v, 1) for k, v in times.items()},
        "plan": asdict(plan),
        "eval_info": str(out / "eval" / "eval_info.json"),
        "policy": str(policy_dir),
    }
    (out / "quickstart_summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return summary
