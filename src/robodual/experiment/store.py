"""The result store: finished evaluation and benchmark steps of an experiment, kept small enough to
commit (`experiments/results/<config>/` beside the shipped configs), so that results outlive the
machine that measured them.

One directory per step, named as the step (`<kind>-<hash12>`)::

    result.json        the step's hash, kind, title, labels, parameters and resolved values,
                       its dependencies' hashes, its done.json marker, and the training
                       summaries (train_summary.json) of the training steps it read
    eval_info.json     (evaluations) the per-episode records and the aggregates
    bench.json         (benchmarks)

No checkpoints and no videos. `robodual experiment run` imports a stored result whose hash is
the plan's (the step is then done, and a training step all of whose evaluations are stored is
not run); `robodual experiment report` rebuilds the report from the store alone. A stored result
whose recorded values no longer give its hash, or whose labels now belong to a step of another
hash (the config or a default changed), is stale: it is never imported, the report lists it,
and storing the new result removes it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from ..atomic import atomic_directory, atomic_write_json
from .plan import DONE_MARKER, STEP_FILE, Plan, Step, read_done, step_hash

RESULT = "result.json"
#: In an experiment directory: the store's results its plan does not use, with the reason.
STALE_FILE = "stale_results.json"
STORED_KINDS = ("eval", "bench")
OUTPUT_FILES = {"eval": ("eval_info", "eval_info.json"), "bench": ("bench", "bench.json")}


def default_store(source: str | None) -> Path | None:
    """`<config dir>/results/<config stem>` for a config read from a file (None otherwise)."""
    if not source:
        return None
    p = Path(source)
    return p.parent / "results" / p.stem


def recorded_hash(entry: dict) -> str:
    """The hash a stored result's recorded values give (`Step.hash`'s recipe)."""
    return step_hash(entry["kind"], entry.get("resolved") or entry["params"], entry["deps"])


def _training_summaries(step: Step, root: Path) -> dict:
    out, todo, seen = {}, list(step.deps.values()), set()
    while todo:
        d = todo.pop()
        if d.name in seen:
            continue
        seen.add(d.name)
        todo.extend(d.deps.values())
        p = d.directory(root) / "run" / "train_summary.json"
        if d.kind.startswith("train") and p.is_file():
            out[d.name] = json.loads(p.read_text())
    return out


class ResultStore:
    """The committed results of one experiment config, in `root`."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def entries(self) -> dict[str, dict]:
        """Step name -> its result.json, for every stored result."""
        out = {}
        if self.root.is_dir():
            for d in sorted(self.root.iterdir()):
                if (d / RESULT).is_file():
                    try:
                        out[d.name] = json.loads((d / RESULT).read_text())
                    except json.JSONDecodeError:
                        continue
        return out

    def stale(self, plan: Plan) -> list[dict]:
        """The stored results the plan will not use: recorded values that no longer give their hash,
        or a hash no step of the plan has any more; each with a reason."""
        current = {s.hash for s in plan.steps}
        out = []
        for name, e in self.entries().items():
            if recorded_hash(e) != e.get("hash"):
                out.append({"dir": name, "title": e.get("title"), "reason": "its recorded values no longer give its hash"})
            elif e["hash"] not in current:
                out.append({"dir": name, "title": e.get("title"), "reason": "the config or a default changed since"})
        return out

    def save(self, step: Step, root: Path) -> Path | None:
        """Store the finished `step` of the experiment directory `root` (an eval or bench step);
        stored results with the same labels and another hash (superseded) are removed."""
        if step.kind not in STORED_KINDS:
            return None
        sd = step.directory(root)
        done = read_done(sd)
        if done is None:
            return None
        key, fname = OUTPUT_FILES[step.kind]
        spec = step.spec()
        entry = {**spec, "deps": {r: d.hash for r, d in step.deps.items()}, "dep_dirs": spec["deps"],
                 "labels": step.labels, "done": done, "training": _training_summaries(step, root)}
        with atomic_directory(self.root / step.name) as tmp:
            shutil.copy2(sd.parent / done["outputs"][key], tmp / fname)
            atomic_write_json(entry, tmp / RESULT)
        for name, e in self.entries().items():
            if name != step.name and e.get("hash") != step.hash and any(lab in step.labels for lab in e.get("labels", [])):
                shutil.rmtree(self.root / name, ignore_errors=True)
        return self.root / step.name

    def save_finished(self, plan: Plan, root: Path) -> list[str]:
        """Store every eval/bench step of `plan` that is done in `root` but not stored under its
        hash (it ran with no store, or for another config that shares the directory); returns
        their names. So the store holds every finished result of its config, whoever ran it."""
        entries = self.entries()
        saved = []
        for s in plan.steps:
            if s.kind in STORED_KINDS and (entries.get(s.name) or {}).get("hash") != s.hash \
                    and read_done(s.directory(root)) is not None and self.save(s, root) is not None:
                saved.append(s.name)
        return saved

    def restore(self, plan: Plan, root: Path) -> list[str]:
        """Mark done, in the experiment directory `root`, every eval/bench step of `plan` whose
        result is stored with the same hash (and recorded values that still give it); returns
        their names. A step already done in `root` is left as it is."""
        entries = self.entries()
        restored = []
        for s in plan.steps:
            e = entries.get(s.name)
            if s.kind not in STORED_KINDS or e is None or e.get("hash") != s.hash or recorded_hash(e) != s.hash:
                continue
            sd = s.directory(root)
            if read_done(sd) is not None:
                continue
            key, fname = OUTPUT_FILES[s.kind]
            rel = Path(e["done"]["outputs"][key])
            dest = sd.parent / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(self.root / s.name / fname, dest)
            atomic_write_json(s.spec(), sd / STEP_FILE)
            atomic_write_json({**e["done"], "from_store": str(self.root / s.name)}, sd / DONE_MARKER)
            restored.append(s.name)
        return restored


def needed_steps(plan: Plan, root: Path) -> list[Step]:
    """The steps a run must do: every unfinished eval/bench step (the results), and the
    unfinished steps they read from, transitively. A training step whose evaluations are all
    done (or restored from the store) is not among them."""
    keep: set[str] = set()
    todo = [s for s in plan.steps if s.kind in STORED_KINDS and not s.is_done(root)]
    while todo:
        s = todo.pop()
        if s.hash in keep or s.is_done(root):
            continue
        keep.add(s.hash)
        todo.extend(s.deps.values())
    # a plan without results (only training steps) runs what it has
    if not any(s.kind in STORED_KINDS for s in plan.steps):
        return [s for s in plan.steps if not s.is_done(root)]
    return [s for s in plan.steps if s.hash in keep]
