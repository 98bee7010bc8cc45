"""`robodual pretrain generalist`: the recipe of a shipped generalist (`generalist.shipped`).

A generalist trained from scratch on a few target demonstrations knows nothing its specialist
does not. This recipe pretrains one on scripted demonstrations of many Meta-World tasks, so that
a user's own (held-out) task borrows what it learned elsewhere, as the paper's OpenVLA does
from its ~970k pretraining episodes:

1. **survey**: the scripted expert's success on every Meta-World task (`survey_experts`); a task
   whose expert succeeds on fewer than `min_expert_success` of the survey seeds is left out;
2. **collect**: `episodes` successful demonstrations of every kept task that is not held out,
   from several cameras (`cameras`) at `image_size`, seeds from `seed_start`;
3. **train**: the tiny generalist with one *view slot* fed by a camera drawn per sample from all
   of `cameras` (`GeneralistTrainConfig.camera_pool`), so no one camera is the one it knows;
4. **evaluate**: the generalist alone on `eval_episodes` unseen seeds per task, on
   `eval_tasks` of the pretraining tasks, and write the model card.

Every stage resumes where a killed run stopped (the survey and evaluation from their JSON, the
collection from its bookkeeping, the training from its last checkpoint).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from .paths import user_cache_dir

#: Where the recipe runs by default: outside any work tree, so that it outlives a checkout.
DEFAULT_ROOT = user_cache_dir("pretrain")
#: In the repository: one resumable checkpoint per recipe (`export_resume_state`), overwritten.
RESUME_ROOT = Path(__file__).resolve().parents[2] / "pretraining"

#: The target tasks of the claims experiments and the quickstart: held out of pretraining, as
#: Meta-World's ML45 split holds out its test tasks, so that fine-tuning on them measures transfer.
HELD_OUT_TASKS = ["drawer-open", "drawer-close", "button-press-topdown", "handle-press",
                  "door-open", "door-close", "window-open", "window-close"]


@dataclass
class PretrainPlan:
    """What `run_pretrain` does. The defaults are the recipe of the shipped `tiny-mt50`.

    Args:
        name: the generalist's shipped name.
        held_out: tasks never collected for pretraining.
        survey_tasks: the tasks surveyed (None: every Meta-World task).
        survey_seeds: seeds of the expert survey (apart from collection and evaluation seeds).
        survey_start: the first survey seed.
        min_expert_success: a task whose expert succeeds on fewer of the survey seeds is left out.
        cameras: Meta-World cameras recorded; each sample's view is drawn from them.
        train_cameras: the recorded cameras training draws the view from (None: all of `cameras`).
        image_size: rendered image side in pixels (the generalist's input).
        episodes: successful demonstrations per pretraining task.
        seed_start: first collection seed (apart from the target tasks' 0... and evaluation's 100000...).
        steps, batch_size, lr, save_every: the generalist's training.
        color_jitter: train-time colour jitter of the generalist's images (`TrainConfig.color_jitter`;
            0: off, as `tiny-mt50` was trained).
        overrides: `TinyGeneralistConfig` fields (the model's size).
        eval_tasks: pretraining tasks the card evaluates the generalist alone on.
        eval_episodes: episodes per evaluated task, seeds from `eval_seed_start`.
        eval_max_steps: step limit of an evaluation episode.
        eval_num_envs: environments the evaluation steps together (the same episodes at any number).
    """

    name: str = "tiny-mt50"
    held_out: list[str] = field(default_factory=lambda: list(HELD_OUT_TASKS))
    survey_tasks: list[str] | None = None
    survey_seeds: int = 10
    survey_start: int = 900_000
    min_expert_success: float = 0.8
    cameras: list[str] = field(default_factory=lambda: ["topview", "corner2", "corner"])
    train_cameras: list[str] | None = None
    image_size: int = 64
    episodes: int = 10
    seed_start: int = 50_000
    steps: int = 6_000
    batch_size: int = 64
    lr: float = 1e-3
    save_every: int = 500
    color_jitter: float = 0.0
    overrides: dict = field(default_factory=dict)
    eval_tasks: list[str] = field(default_factory=lambda: [
        "button-press", "coffee-button", "plate-slide", "reach", "faucet-open", "faucet-close",
        "door-lock", "door-unlock", "lever-pull", "dial-turn", "handle-pull", "handle-press-side"])
    eval_episodes: int = 10
    eval_seed_start: int = 100_000
    eval_max_steps: int = 300
    eval_num_envs: int = 4  # how the evaluation runs (the same episodes at any number)

    def __post_init__(self) -> None:
        if self.train_cameras is not None and (not self.train_cameras or set(self.train_cameras) - set(self.cameras)):
            raise ValueError(f"pretrain plan: train_cameras {self.train_cameras} must be a non-empty subset of the "
                             f"recorded cameras {self.cameras}")


#: The named recipes of `robodual pretrain generalist --recipe NAME`, each into its own directory.
#: `tiny-mt50` was the first; it never reads its images: on its own pretraining frames it decodes
#: the same chunks from another frame's images as from its own (docs/experiments.md, "Does the
#: generalist read its images?"), and so did every variant tried without the auxiliary head
#: (a pool of topview and corner2 at 1000 steps; colour jitter with twice the steps at 2000).
#: `tiny-mt50-aux` regresses the arm's state from the prompt in training (`aux_state_dim`), which
#: only the image shows, and reads its images from its first checkpoint on. It draws its view from
#: topview and corner2 only (the blind pool it was measured against; `corner`, recorded too, was not
#: tried) and trains half of `tiny-mt50`'s steps, what one session's CPU held.
DEFAULT_RECIPE = "tiny-mt50"
RECIPES: dict[str, PretrainPlan] = {
    DEFAULT_RECIPE: PretrainPlan(),
    "tiny-mt50-aux": PretrainPlan(name="tiny-mt50-aux", train_cameras=["topview", "corner2"], steps=3000,
                                  overrides={"aux_state_dim": 4}),
}


def survey_experts(tasks: list[str], seeds: list[int], max_episode_steps: int = 500) -> dict:
    """The scripted expert's success on each task and seed (rendered at 8 px: the expert reads
    the simulator's state, not the image). Returns {task: {"successes": n, "episodes": n,
    "failed_seeds": [...], "mean_steps": float}}."""
    from .envs.collect import rollout_expert
    from .envs.metaworld import MetaWorldEnv

    out = {}
    for task in tasks:
        env = MetaWorldEnv(task, cameras=["topview"], image_size=8, max_episode_steps=max_episode_steps,
                           terminate_after_success=0)
        ok, failed, steps = 0, [], []
        try:
            for s in seeds:
                success, frames = rollout_expert(env, s)
                ok += success
                steps.append(len(frames["action"]))
                if not success:
                    failed.append(int(s))
        finally:
            env.close()
        out[task] = {"successes": ok, "episodes": len(seeds), "failed_seeds": failed,
                     "mean_steps": round(float(sum(steps)) / max(1, len(steps)), 1)}
    return out


def pretraining_tasks(plan: PretrainPlan, survey: dict) -> tuple[list[str], dict[str, str]]:
    """The tasks pretraining collects, and each left-out task with its reason."""
    kept, left = [], {}
    for task, r in survey.items():
        rate = r["successes"] / max(1, r["episodes"])
        if task in plan.held_out:
            left[task] = "held out (a target task)"
        elif rate < plan.min_expert_success:
            left[task] = f"expert succeeds on {r['successes']}/{r['episodes']} survey seeds"
        else:
            kept.append(task)
    return kept, left


def _json(path: Path, compute):
    if path.is_file():
        return json.loads(path.read_text())
    value = compute()
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(value, indent=2))
    tmp.replace(path)
    return value


def export_resume_state(out: str | Path, to: str | Path) -> Path:
    """Copy what a new machine needs to resume the recipe in `out` into `to` (replaced): the
    survey, the summary, the training run's config and its newest training state (weights,
    optimiser, scheduler, step; the dataset is collected again from the same seeds)."""
    from .atomic import atomic_directory
    from .training.checkpoint import STATE_NAME, latest_checkpoint

    out = Path(out)
    ckpt = latest_checkpoint(out / "generalist")
    if ckpt is None:
        raise FileNotFoundError(f"{out / 'generalist'} holds no checkpoint to export")
    with atomic_directory(Path(to)) as tmp:
        for name in ("expert_survey.json", "pretrain.json"):
            if (out / name).is_file():
                shutil.copy2(out / name, tmp / name)
        shutil.copy2(out / "generalist" / "train_config.json", tmp / "train_config.json")
        (tmp / ckpt.name).mkdir()
        shutil.copy2(ckpt / STATE_NAME, tmp / ckpt.name / STATE_NAME)
    return Path(to)


def import_resume_state(src: str | Path, out: str | Path) -> bool:
    """Seed `out` from an exported resume state `src` where `out` has not got as far; returns
    whether it did. The survey is kept; the training resumes from the exported step."""
    from .atomic import atomic_write_text
    from .training.checkpoint import STATE_NAME, latest_checkpoint, step_of

    src, out = Path(src), Path(out)
    steps = sorted(p for p in src.glob("step-*") if (p / STATE_NAME).is_file())
    if not steps:
        return False
    run = out / "generalist"
    have = latest_checkpoint(run) if (run / "checkpoints").is_dir() else None
    if have is not None and step_of(have) >= step_of(steps[-1]):
        return False
    out.mkdir(parents=True, exist_ok=True)
    if (src / "expert_survey.json").is_file() and not (out / "expert_survey.json").is_file():
        shutil.copy2(src / "expert_survey.json", out / "expert_survey.json")
    dest = run / "checkpoints" / steps[-1].name
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copy2(steps[-1] / STATE_NAME, dest / STATE_NAME)
    shutil.copy2(src / "train_config.json", run / "train_config.json")
    atomic_write_text(run / "checkpoints" / "last", steps[-1].name)
    return True


def run_pretrain(out: str | Path, plan: PretrainPlan | None = None, threads: int | None = None,
                 stages: tuple[str, ...] = ("survey", "collect", "train", "evaluate", "ship"),
                 resume_from: str | Path | None = None, ship_root: str | Path | None = None) -> dict:
    """Run the recipe into `out` (resumable; `resume_from`: an exported resume state that seeds a
    fresh `out`); returns the summary written to `out/pretrain.json`."""
    import torch

    from .envs.collect import collect
    from .envs.metaworld import TASKS
    from .training.config import GeneralistTrainConfig
    from .training.train_generalist import train_generalist

    plan = plan or PretrainPlan()
    if threads:
        torch.set_num_threads(threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if resume_from is not None and import_resume_state(resume_from, out):
        print(f"resuming from the exported state in {resume_from}", flush=True)
    summary_path = out / "pretrain.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    summary["plan"] = asdict(plan)
    times = summary.setdefault("times_s", {})

    def save() -> None:
        tmp = summary_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(summary, indent=2))
        tmp.replace(summary_path)

    t = time.perf_counter()
    seeds = list(range(plan.survey_start, plan.survey_start + plan.survey_seeds))
    survey = _json(out / "expert_survey.json", lambda: survey_experts(list(plan.survey_tasks or TASKS), seeds))
    times.setdefault("survey_s", round(time.perf_counter() - t, 1))
    kept, left = pretraining_tasks(plan, survey)
    summary.update(tasks=kept, left_out=left)
    save()
    print(f"pretraining tasks: {len(kept)}; left out: {left}", flush=True)
    if "collect" not in stages:
        return summary

    data = out / "dataset"
    t = time.perf_counter()
    collect("metaworld", kept, plan.episodes, image_size=plan.image_size, cameras=plan.cameras, out=data,
            seed_start=plan.seed_start, resume=data.exists())
    times["collect_s"] = times.get("collect_s", 0) + round(time.perf_counter() - t, 1)
    save()
    if "train" not in stages:
        return summary

    run = out / "generalist"
    t = time.perf_counter()
    tc = GeneralistTrainConfig(dataset=str(data), out=str(run), backend="tiny", steps=plan.steps,
                               batch_size=plan.batch_size, lr=plan.lr, save_every=plan.save_every,
                               keep_checkpoints=1, camera_pool=True, threads=threads, color_jitter=plan.color_jitter,
                               overrides=dict(plan.overrides), cameras=plan.train_cameras)
    final = run / "checkpoints" / f"step-{plan.steps:07d}" / "pretrained_model"
    finished = run / "train_summary.json"
    if final.is_dir() and finished.is_file() and json.loads(finished.read_text()).get("steps") == plan.steps:
        policy_dir = final  # trained: resuming would overwrite its summary with an empty run's
    else:
        policy_dir = train_generalist(tc, resume=(run / "train_config.json").is_file())
        times["train_s"] = times.get("train_s", 0) + round(time.perf_counter() - t, 1)
    summary["policy"] = str(policy_dir)
    save()
    if "evaluate" not in stages:
        return summary

    from .evaluation.config import EvalConfig, run_eval

    t = time.perf_counter()
    tasks = [x for x in plan.eval_tasks if x in kept]
    seeds = f"{plan.eval_seed_start}-{plan.eval_seed_start + plan.eval_episodes - 1}"
    info = run_eval(EvalConfig(policy=str(policy_dir), tasks=",".join(tasks), out=str(out / "eval"),
                               episodes=plan.eval_episodes, seeds=seeds, max_steps=plan.eval_max_steps,
                               threads=threads, videos=0, num_envs=plan.eval_num_envs))
    times["eval_s"] = round(time.perf_counter() - t, 1)
    summary["eval"] = {"per_task_pc_success": {k: v["pc_success"] for k, v in info["per_task"].items()},
                       "per_task_successes": {k: [v["successes"], v["n_episodes"]] for k, v in info["per_task"].items()},
                       "overall_pc_success": info["overall"]["pc_success"],
                       "overall_ci95": [round(float(x), 1) for x in info["overall"].get("ci95") or []],
                       "seeds": f"{plan.eval_seed_start}-{plan.eval_seed_start + plan.eval_episodes - 1}"}
    save()
    if "ship" in stages:
        from .policies.shipped import write_shipped

        card = model_card(plan, summary, out)
        summary["shipped"] = str(write_shipped(policy_dir, plan.name, card, card_markdown(card),
                                               root=None if ship_root is None else Path(ship_root)))
        save()
    return summary


def model_card(plan: PretrainPlan, summary: dict, out: Path) -> dict:
    """The facts of a pretrained generalist's card, as data."""
    import platform

    import torch

    from .evaluation.bench import _cpu_name

    train = json.loads((out / "generalist" / "train_summary.json").read_text())
    gcfg = json.loads((Path(summary["policy"]) / "config.json").read_text())["generalist"]
    meta = json.loads((out / "dataset" / "meta" / "robodual_collection.json").read_text())
    per_task = meta["per_task"]
    return {
        "name": plan.name,
        "backend": "tiny",
        "k_g_bins": [gcfg["chunk_size"], gcfg["n_bins"]],
        "data": {
            "env": "metaworld (v3)", "tasks": summary["tasks"], "held_out_tasks": plan.held_out,
            "left_out": summary["left_out"], "episodes_per_task": plan.episodes,
            "episodes": sum(len(e["seeds"]) for e in per_task.values()),
            "frames": sum(sum(e["lengths"]) for e in per_task.values()),
            "seeds": f"from {plan.seed_start} per task (failed attempts skipped)",
            "cameras": plan.cameras, "train_cameras": plan.train_cameras or plan.cameras,
            "image_size": plan.image_size,
            "expert_survey": f"{plan.survey_seeds} seeds per task from {plan.survey_start}; a task is kept at "
                             f">= {plan.min_expert_success:.0%} expert success",
        },
        "training": {
            "steps": train["steps"], "batch_size": plan.batch_size, "lr": plan.lr,
            "camera_pool": True, "color_jitter": plan.color_jitter, "model": train.get("params"),
            "final_loss": train.get("final_loss"), "final_token_accuracy": train.get("final_token_accuracy"),
            "samples_per_s": train.get("samples_per_s"),
            "wall_s": summary.get("times_s", {}).get("train_s"),
        },
        "machine": {"cpu": _cpu_name(), "threads": json.loads((out / "generalist" / "train_config.json").read_text())
                    .get("threads") or torch.get_num_threads(), "accelerator": "none",
                    "torch": torch.__version__, "platform": platform.platform()},
        "generalist_only": summary.get("eval"),
        "eval_view": f"{plan.cameras[0]} {plan.image_size} px, at most {plan.eval_max_steps} steps, a new chunk every "
                     f"{gcfg['chunk_size']} steps",
        "reproduce": "robodual pretrain generalist --threads 1"
                     + ("" if plan.name == DEFAULT_RECIPE else f" --recipe {plan.name}"),
    }


def card_markdown(card: dict) -> str:
    """The model card a person reads (README.md of the shipped directory)."""
    d, t, m, ev = card["data"], card["training"], card["machine"], card.get("generalist_only") or {}
    acc = t["final_token_accuracy"]
    rows = "\n".join(f"| {task} | {k}/{n} |" for task, (k, n) in (ev.get("per_task_successes") or {}).items())
    left = "\n".join(f"- `{task}`: {why}" for task, why in d["left_out"].items())
    wall = f"{t['wall_s'] / 3600:.1f} h" if t.get("wall_s") else "not recorded"
    jitter = f", colour jitter {t['color_jitter']:g} on its images" if t.get("color_jitter") else ""
    if (t.get("model") or {}).get("aux_state_head"):
        jitter += (", plus the squared error of an auxiliary head that regresses the arm's state from the prompt "
                   "(`aux_state_dim`; training only: the state is not an input, so only the images show it)")
    return f"""# {card['name']}: a tiny VLA generalist pretrained on {len(d['tasks'])} Meta-World tasks

A `tiny`-backend generalist (a small ViT per view slot, a frozen all-MiniLM-L6-v2 instruction
encoder, a {t['model']['decoder'] if t.get('model') else '?'}-parameter causal decoder; {t['model']['total'] if t.get('model') else '?'} parameters in all)
that decodes {card['k_g_bins'][1]}-bin action tokens, k_g = {card['k_g_bins'][0]} per chunk. Load it by name wherever a generalist is
accepted (`--generalist {card['name']}`, `init_from = "{card['name']}"`); fine-tune it on your task with
`robodual train generalist --init-from {card['name']} ...`, which maps your dataset's camera onto its
view slot and resizes your images to its {d['image_size']} px input.

## Data
- {d['episodes']} scripted-expert demonstrations ({d['frames']} frames), {d['episodes_per_task']} per task, {d['seeds']}.
- Cameras: {', '.join(d['cameras'])} recorded at {d['image_size']} px; each training sample's view slot shows one of
  {', '.join(d.get('train_cameras') or d['cameras'])}, drawn uniformly (so no one camera is the only one it knows).
- Tasks ({len(d['tasks'])}): {', '.join(d['tasks'])}.
- Expert survey: {d['expert_survey']}.
- Held out (never collected, the targets of robodual's claims experiments and quickstart, as
  Meta-World's ML45 split holds out its test tasks): {', '.join(d['held_out_tasks'])}.

Left out, and why:
{left}

## Training
{t['steps']} steps of batch {t['batch_size']}, AdamW lr {t['lr']} (cosine), next-token loss on the action tokens{jitter};
final training-batch loss {t['final_loss']:.3f}, token accuracy {acc:.3f}; {t['samples_per_s']} samples/s.
Wall time {wall} on {m['cpu']}, {m['threads']} torch thread(s) for training, no accelerator (torch {m['torch']}).

## Generalist alone, on unseen seeds
{ev.get('overall_pc_success', float('nan')):.1f}% overall, Wilson 95% {ev.get('overall_ci95')}, seeds {ev.get('seeds')} (collection used
{d['seeds']}), {card['eval_view']}:

| task | successes |
|---|---|
{rows}

## Reproduce
`{card['reproduce']}` (every stage resumes; `--until` stops after one). The shipped files are
checked against the sha256 in `card.json` when loaded.
"""
