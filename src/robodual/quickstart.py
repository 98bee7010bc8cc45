"""`robodual quickstart`: the whole specialist pipeline on an embedded default, on a CPU.

Collects scripted Meta-World demonstrations, trains the `cpu` preset specialist on them and
evaluates it on seeds the demonstrations never used. Chosen to finish in well under 30 minutes
on two CPU cores; the README states what it reaches.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path


@dataclass
class QuickstartPlan:
    # Tasks whose goal is an object the camera sees clearly (no few-pixel goal markers).
    tasks: list[str] = field(
        default_factory=lambda: ["drawer-open", "drawer-close", "button-press-topdown", "handle-press"]
    )
    # topview moves ~0.55 px per cm of object displacement at 64 px, the most of Meta-World's cameras
    cameras: list[str] = field(default_factory=lambda: ["topview"])
    image_size: int = 64
    episodes: int = 30
    steps: int = 3000
    batch_size: int = 64
    lr: float = 3e-4  # the paper's 1e-4 is for long GPU runs; a short CPU run learns faster at 3e-4
    # Measured on this plan (3000 steps, 10 unseen seeds per task): scale 1 (no guidance) 82.5%,
    # the paper's scale 3 on every denoising step 60%. Scale 3 on the first step only (the
    # default guidance_interval) is level with scale 1 (README); the figure is scale 1's.
    guidance_scale: float = 1.0
    eval_episodes: int = 10
    eval_max_steps: int = 300


FAST = QuickstartPlan(tasks=["handle-press"], episodes=2, steps=20, batch_size=8, eval_episodes=1, eval_max_steps=30)


def run_quickstart(out: str | Path, threads: int | None = None, fast: bool = False) -> dict:
    import torch

    from .envs.collect import collect
    from .evaluation.rollout import evaluate
    from .policies import from_pretrained
    from .training.config import SpecialistTrainConfig
    from .training.train_specialist import train_specialist

    if threads:
        torch.set_num_threads(threads)
    plan = FAST if fast else QuickstartPlan()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    t0 = time.perf_counter()

    data = out / "dataset"
    print(f"[1/3] collecting {plan.episodes} expert episodes of {plan.tasks} -> {data}")
    collect("metaworld", plan.tasks, plan.episodes, image_size=plan.image_size, cameras=plan.cameras,
            out=data, resume=data.exists())
    times["collect_s"] = time.perf_counter() - t0

    run = out / "specialist"
    print(f"[2/3] training the cpu-preset specialist for {plan.steps} steps -> {run}")
    t1 = time.perf_counter()
    tc = SpecialistTrainConfig(dataset=str(data), out=str(run), preset="cpu", steps=plan.steps, batch_size=plan.batch_size,
                                lr=plan.lr, save_every=max(1, plan.steps // 6),
                                overrides={"guidance_scale": plan.guidance_scale},
                                # the measured configuration (README): one instruction per task and
                                # the text encoder's token states (the trainer's defaults, augmentation
                                # and the sentence embedding, did no better on these tasks: README)
                                instruction_augmentation=False, text_pooling="tokens")
    train_specialist(tc, resume=(run / "train_config.json").exists())
    times["train_s"] = time.perf_counter() - t1

    print(f"[3/3] evaluating on {plan.eval_episodes} unseen seeds per task")
    t2 = time.perf_counter()
    policy = from_pretrained(run)
    info = evaluate(policy, env_name="metaworld", tasks=plan.tasks, episodes=plan.eval_episodes,
                    out=out / "eval", max_steps=plan.eval_max_steps)
    times["eval_s"] = time.perf_counter() - t2
    times["total_s"] = time.perf_counter() - t0

    summary = {
        "per_task_pc_success": {t: v["pc_success"] for t, v in info["per_task"].items()},
        "per_task_ci95": {t: v["ci95"] for t, v in info["per_task"].items()},
        "overall_pc_success": info["overall"]["pc_success"],
        "times_s": {k: round(v, 1) for k, v in times.items()},
        "plan": asdict(plan),
        "eval_info": str(out / "eval" / "eval_info.json"),
        "policy": str(run),
    }
    (out / "quickstart_summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return summary
