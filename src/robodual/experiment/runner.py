"""`robodual experiment run`: plan the steps, show the plan, run what is not done (dependencies
first, through an executor), then write the report.

Progress: a table of every step (done / pending, its budget and estimated duration) at the start;
then a bar over the steps with the running one's elapsed time and ETA, and a line per finished
step. Durations are estimated from each step's budget (episodes, optimiser steps, frames,
seconds) at the rate measured on finished steps of the same kind in this experiment directory.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from pathlib import Path

from tqdm.auto import tqdm

from .config import ExperimentConfig
from .executor import Executor, InlineExecutor, Job, StepFailed
from .plan import Plan, Step, read_done
from .store import STALE_FILE, ResultStore, default_store, needed_steps


def validate(cfg: ExperimentConfig) -> None:
    """What can be checked before anything runs: the task names and the instruction sets."""
    from ..envs import resolve_tasks
    from ..evaluation.rollout import load_instructions

    tasks = resolve_tasks(cfg.data.env, ",".join(cfg.data.tasks))
    for spec in cfg.eval.instructions:
        path = cfg.instruction_file(spec)
        load_instructions(str(path) if path else spec, tasks, cfg.data.env)


def _fmt_s(s: float | None) -> str:
    if s is None:
        return "?"
    s = max(0.0, s)
    if s < 90:
        return f"{s:.0f}s"
    if s < 5400:
        return f"{s / 60:.1f}min"
    return f"{s / 3600:.1f}h"


class Rates:
    """Seconds per budget unit of each step kind, from the finished steps of this plan."""

    def __init__(self, plan: Plan, root: Path):
        self.per_kind: dict[str, list[tuple[float, float]]] = {}
        for s in plan.steps:
            done = read_done(s.directory(root))
            if done is not None:
                self.add(s, done)

    def add(self, step: Step, done: dict) -> None:
        self.per_kind.setdefault(step.kind, []).append((float(step.units), float(done["elapsed_s"])))

    def estimate(self, step: Step) -> float | None:
        seen = self.per_kind.get(step.kind)
        if not seen:
            return None
        units, secs = sum(u for u, _ in seen), sum(t for _, t in seen)
        return secs / max(units, 1e-9) * step.units


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _sigterm_as_interrupt():
    """Make SIGTERM interrupt the run as Ctrl-C does, so that a killed runner cancels its steps'
    processes instead of leaving them training on (a step process is not in the runner's signal's
    way: `kill PID` reaches the runner only). Returns the previous handler (None off the main
    thread, where signals cannot be handled)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, _interrupt)


def plan_table(plan: Plan, root: Path, rates: Rates) -> str:
    """The plan as a text table: one row per step."""
    rows = [("#", "step", "status", "budget", "estimate", "directory")]
    for i, s in enumerate(plan.steps, 1):
        done = read_done(s.directory(root))
        status = "done" if done else ("partial" if s.directory(root).exists() and any(
            p.name not in ("step.json",) for p in s.directory(root).iterdir()) else "pending")
        est = _fmt_s(done["elapsed_s"]) if done else _fmt_s(rates.estimate(s))
        rows.append((str(i), s.title, status, f"{s.units:g}", est, s.name))
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
    lines = ["  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def run_plan(plan: Plan, root: Path, executor: Executor | None = None, *, device: str = "auto",
             threads: int | None = None, progress: bool = True, poll_s: float = 0.5, num_envs: int = 1,
             store: ResultStore | None = None) -> dict:
    """Run the steps of `plan` that some unfinished result needs (`store.needed_steps`); returns
    {"ran": [names], "skipped": [names], "restored": [names]}.

    With a result store, stored results of the plan's hashes are restored first (those steps are
    done), results finished in `root` but missing from the store are stored, and each evaluation
    or benchmark is stored as it finishes. Steps run as soon as their
    dependencies are done, at most `executor.max_parallel` at once. A failed step stops the run
    (steps already running finish) with StepFailed."""
    root = Path(root)
    executor = executor or InlineExecutor()
    plan.write(root)
    restored = store.restore(plan, root) if store is not None else []
    if store is not None:
        store.save_finished(plan, root)  # results finished here before, with no store or for another config
    rates = Rates(plan, root)
    out = sys.stderr
    if progress:
        print(plan_table(plan, root, rates), file=out, flush=True)
        if restored:
            print(f"{len(restored)} result(s) restored from the result store {store.root}", file=out, flush=True)
    pending = needed_steps(plan, root)
    skipped = [s.name for s in plan.steps if s not in pending]
    ran: list[str] = []
    running: dict[str, tuple[Step, Job, float]] = {}
    bar = tqdm(total=len(plan.steps), initial=len(skipped), desc="steps", unit="step", file=out,
               disable=not progress, dynamic_ncols=True)
    failure: str | None = None
    previous = _sigterm_as_interrupt()
    try:
        while pending or running:
            if failure is None:
                for s in list(pending):
                    if len(running) >= executor.max_parallel:
                        break
                    if all(d.is_done(root) for d in s.deps.values()):
                        pending.remove(s)
                        bar.write(f"running  {s.title}  [{s.name}]  estimate {_fmt_s(rates.estimate(s))}")
                        running[s.name] = (s, executor.submit(s.directory(root), device, threads, num_envs=num_envs),
                                           time.time())
            elif not running:
                break
            if not running:
                if pending:
                    failure = failure or f"steps {[s.name for s in pending]} wait on steps that cannot run"
                break
            for name, (s, job, t0) in list(running.items()):
                if not job.done():
                    continue
                del running[name]
                try:
                    done = job.result()
                except Exception as e:
                    failure = failure or (str(e) if isinstance(e, StepFailed) else f"step {name} ({s.title}): {e}")
                    bar.write(f"failed   {s.title}: {failure}")
                    continue
                rates.add(s, done)
                ran.append(name)
                if store is not None:
                    store.save(s, root)
                bar.update(1)
                bar.write(f"done     {s.title}  in {_fmt_s(done['elapsed_s'])} (CPU {_fmt_s(done['cpu_s'])})")
            if running:
                now = time.time()
                parts = []
                for s, _, t0 in running.values():
                    est = rates.estimate(s)
                    parts.append(f"{s.title}: {_fmt_s(now - t0)} elapsed, ETA {_fmt_s(None if est is None else est - (now - t0))}")
                bar.set_postfix_str("; ".join(parts), refresh=True)
                time.sleep(poll_s)
    except KeyboardInterrupt:  # Ctrl-C, or SIGTERM (`kill`): the running steps' processes stop too
        for _, job, _ in running.values():
            job.cancel()
        raise
    finally:
        bar.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    if failure:
        raise StepFailed(failure)
    return {"ran": ran, "skipped": skipped, "restored": restored}


def run_experiment(cfg: ExperimentConfig, out: str | Path, executor: Executor | None = None, *,
                   device: str | None = None, threads: int | None = None, progress: bool = True,
                   report: bool = True, num_envs: int | None = None, only: list[str] | None = None,
                   results: str | Path | None = "default") -> dict:
    """Validate, plan, run, and (by default) write results.json and report.html. `only`: run just
    what these policies need (`Plan.select`; None: the whole plan). `results`: the result store
    ("default": `store.default_store`, beside the config file; None: none)."""
    validate(cfg)
    plan = Plan(cfg)
    if only is not None:
        plan.select(only)
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    store_root = default_store(cfg.source) if results == "default" else results
    store = ResultStore(store_root) if store_root is not None else None
    try:
        res = run_plan(plan, root, executor, device=device or cfg.run.device,
                       threads=threads if threads is not None else cfg.run.threads, progress=progress,
                       num_envs=num_envs if num_envs is not None else cfg.run.num_envs, store=store)
    finally:
        full = Plan(cfg)
        if only is not None:  # the report covers the whole config, also after a failed or killed run
            full.only = plan.only
            full.write(root)
        if store is not None:
            note_stale(store, full, root)
    if report:
        from .report import write_report

        res["report"] = str(write_report(root))
    return res


def note_stale(store: ResultStore, plan: Plan, root: Path) -> list[dict]:
    """Write DIR/stale_results.json: the store's results the plan does not use (the report lists them)."""
    from ..atomic import atomic_write_json

    stale = store.stale(plan)
    atomic_write_json({"store": str(store.root), "stale": stale}, Path(root) / STALE_FILE)
    return stale
