"""Success of one checkpoint under DDIM samplers that differ only in where each update lands:
diffusers' "linspace" (each step lands at ``t - T // steps``, diffusers issue #11347: the labels
of steps 2-5 disagree with their inputs), the corrected "linspace" (each step lands on the next
listed timestep, `specialist.schedulers.DDIMScheduler`, the default) and "trailing", each at the
guidance scales asked for.

    python benchmarks/ab_ddim_spacing.py --policy runs/quickstart/specialist/checkpoints/last/pretrained_model \\
        --tasks drawer-open,drawer-close,button-press-topdown,handle-press --episodes 20 --guidance 1,3 \\
        --generalist-latency 0.1 --out runs/ab-spacing

Every variant runs the same seeds (paired), one after the other in this process. A dual policy
is evaluated in the simulated runtime; give `--generalist-latency` (seconds) so that a busy
machine does not change what the runtime delivers between variants. The diffusers variant is
robodual's scheduler with the step target put back to diffusers' rule, so every other part of
sampling (fast path or graph, guidance) is the same. Prints JSON: per variant the overall and
per-task success with Wilson intervals, and the exact McNemar test against the first variant.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

VARIANTS = ("linspace", "diffusers-linspace", "trailing")


def legacy_scheduler_class():
    """robodual's DDIM scheduler stepping from t to t - T // steps, as diffusers' does."""
    from robodual.specialist.schedulers import DDIMScheduler

    class DiffusersStepDDIM(DDIMScheduler):
        def previous_timestep(self, timestep) -> int:
            super().previous_timestep(timestep)  # the same checks
            return int(timestep) - self.config.num_train_timesteps // self.num_inference_steps

    return DiffusersStepDDIM


def _spacing_cfg(spacing: str):
    from robodual.specialist.configuration import SpecialistConfig

    return SpecialistConfig(timestep_spacing=spacing)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True)
    ap.add_argument("--tasks", required=True)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seeds", default=None)
    ap.add_argument("--guidance", default="1,3", help="guidance scales, comma-separated")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"of {VARIANTS}; the first is the reference")
    ap.add_argument("--generalist-latency", type=float, default=None)
    ap.add_argument("--num-envs", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=300)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)

    from robodual.evaluation.config import EvalConfig, run_eval
    from robodual.experiment.results import mcnemar
    from robodual.policies import specialist_policy
    from robodual.specialist.diffusion import make_scheduler

    variants = [v.strip() for v in a.variants.split(",") if v.strip()]
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        ap.error(f"--variants: {bad} not among {VARIANTS}")
    scales = [float(g) for g in a.guidance.split(",")]
    legacy = legacy_scheduler_class()

    def legacy_make_scheduler(cfg):
        s = make_scheduler(cfg)
        return legacy.from_config(s.config) if type(s).__name__ == "DDIMScheduler" else s

    out = Path(a.out)
    report: dict = {"policy": a.policy, "tasks": a.tasks, "episodes": a.episodes, "runs": {}}
    for g in scales:
        outcomes = {}
        for v in variants:
            name = f"{v}-g{g:g}"
            specialist_policy.make_scheduler = legacy_make_scheduler if v == "diffusers-linspace" else make_scheduler
            try:
                info = run_eval(EvalConfig(
                    policy=a.policy, tasks=a.tasks, out=str(out / name), episodes=a.episodes, seeds=a.seeds,
                    max_steps=a.max_steps, videos=0, num_envs=a.num_envs, guidance_scale=g,
                    timestep_spacing="trailing" if v == "trailing" else "linspace",
                    generalist_latency=a.generalist_latency, threads=a.threads))
            finally:
                specialist_policy.make_scheduler = make_scheduler
            outcomes[v] = {(e["task"], e["seed"]): bool(e["success"]) for e in info["per_episode"]}
            sched = (legacy_make_scheduler if v == "diffusers-linspace" else make_scheduler)(
                _spacing_cfg("trailing" if v == "trailing" else "linspace"))
            sched.set_timesteps(5)
            steps = [int(t) for t in sched.timesteps]
            report["runs"][name] = {
                "variant": v, "guidance_scale": g, "sampling": info.get("sampling"),
                "steps_and_targets": [[t, sched.previous_timestep(t)] for t in steps],
                "overall": {k: info["overall"][k] for k in ("pc_success", "successes", "n_episodes", "ci95")},
                "per_task": {t: r["pc_success"] for t, r in info["per_task"].items()},
                "against_first": mcnemar(outcomes[variants[0]], outcomes[v]) if v != variants[0] else None,
            }
            print(json.dumps({name: report["runs"][name]["overall"]}), flush=True)
    (out / "ab_ddim_spacing.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
