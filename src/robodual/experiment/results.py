"""`results.json`: what an experiment measured, gathered from its finished steps, and the paper's
four claims computed from it (section 4 of the RoboDual paper):

- C1: the dual system beats both specialist-only and generalist-only (largest data size);
- C2: with few demonstrations it keeps most of its success while specialist-only collapses
  (success at the smallest size as a fraction of success at the largest);
- C3: it controls at least 3.8x faster than the generalist alone (`bench dual`'s ratio);
- C4: each conditioning source matters, the discretized actions most: the drops of the dual
  ablations that switch a source off (`use_generalist_actions`, `use_latents`, `use_proprio`,
  `use_sensors` false in train.overrides). Other ablations (guidance scale, latency
  augmentation, DDIM spacing, ...) are listed beside them but are not sources.

Every number is read from eval_info.json / bench.json; a claim whose inputs were not measured
says so (`"measured": false`) instead of guessing. "separated" is true when the two Wilson 95%
intervals do not overlap. Where two policies ran the same episodes (the same tasks and seeds, as
every evaluation of one experiment does), `paired` adds the exact McNemar test on them: the
episodes only one of the two solved, and the two-sided binomial p-value of that split, far more
sensitive than overlapping intervals when most episodes agree. It is shown beside the verdicts,
which stay on the intervals.
"""

from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path

from .plan import read_done

PAPER_SPEEDUP = 3.8
#: Model-config switches that each remove one conditioning source of the specialist (C4).
CONDITION_SWITCHES = {"use_generalist_actions": "discretized actions", "use_latents": "latents",
                      "use_proprio": "proprio", "use_sensors": "sensors"}


def conditioning_source(policy: dict) -> str | None:
    """The conditioning source(s) an ablation policy switches off (its train.overrides), or None."""
    overrides = (policy.get("train") or {}).get("overrides") or {}
    off = [name for key, name in CONDITION_SWITCHES.items() if overrides.get(key) is False]
    return ", ".join(off) if off else None


def _load_json(p: Path) -> dict:
    return json.loads(Path(p).read_text())


def gather(root: Path) -> dict:
    """results.json's content for the experiment directory `root` (finished steps only)."""
    from ..evaluation.bench import _cpu_name

    root = Path(root)
    plan = _load_json(root / "plan.json")
    config = _load_json(root / "config.json")
    steps_root = root / "steps"
    kinds = {p["name"]: p["kind"] for p in config["policies"]}
    ablates = {p["name"]: p["ablates"] for p in config["policies"]}
    success, opposite, steps, bench, missing, episodes, scenes = [], [], [], None, [], [], []
    for s in plan["steps"]:
        done = read_done(steps_root / s["dir"])
        if done is None:
            if s["kind"] in ("eval", "bench"):  # a result; training steps are done only where needed
                missing.append(s["dir"])
            continue
        steps.append({"dir": s["dir"], "kind": s["kind"], "title": s["title"], "elapsed_s": done["elapsed_s"],
                      "cpu_s": done["cpu_s"], "device": done.get("device"), "threads": done.get("threads"),
                      "from_store": bool(done.get("from_store"))})
        if s["kind"] == "eval":
            info_path = steps_root / done["outputs"]["eval_info"]
            info = _load_json(info_path)
            outcomes = [[e["task"], int(e["seed"]), bool(e["success"])] for e in info.get("per_episode", [])]
            for label in s["labels"]:
                if "scene" in label:  # a scene variation: its own table, paired with the primary scene
                    o = info["overall"]
                    scenes.append({"policy": label["policy"], "kind": kinds[label["policy"]], "size": label["size"],
                                   "scene": label["scene"], "n": o["n_episodes"], "successes": o["successes"],
                                   "pc_success": o["pc_success"], "ci95": o["ci95"], "outcomes": outcomes})
                    continue
                if outcomes:
                    episodes.append({"policy": label["policy"], "size": label["size"],
                                     "instructions": label["instructions"], "outcomes": outcomes})
                rows = [("overall", info["overall"], None)] + [
                    (t, v, (v.get("video_paths") or [None])[0]) for t, v in info["per_task"].items()]
                for task, v, video in rows:
                    success.append({
                        "policy": label["policy"], "kind": kinds[label["policy"]], "ablates": ablates[label["policy"]],
                        "size": label["size"], "instructions": label["instructions"], "task": task,
                        "n": v["n_episodes"], "successes": v["successes"], "pc_success": v["pc_success"],
                        "ci95": v["ci95"],
                        "video": str((info_path.parent / video).relative_to(root)) if video else None,
                    })
                if info.get("opposite"):  # shared scenes told the opposite task (eval.opposite)
                    o = info["opposite"]
                    for scene, v in [*o["per_scene"].items(), ("overall", o["overall"])]:
                        opposite.append({
                            "policy": label["policy"], "kind": kinds[label["policy"]], "size": label["size"],
                            "instructions": label["instructions"], "scene": scene,
                            "instructed_task": v.get("instructed_task"), "n": v["n"], "opposite": v["opposite"],
                            "pc_opposite": v["pc_opposite"], "ci95": v["ci95"],
                        })
        elif s["kind"] == "bench":
            bench = _load_json(steps_root / done["outputs"]["bench"])
    import torch

    machine = {"cpu": _cpu_name(), "cpu_count": os.cpu_count(), "torch": torch.__version__,
               "torch_threads": torch.get_num_threads(), "python": sys.version.split()[0],
               "platform": platform.platform(),
               "step_threads": sorted({s["threads"] for s in steps if s["threads"]}) or None,
               "step_devices": sorted({s["device"] for s in steps if s["device"]})}
    res = {
        "name": config["run"]["name"], "config": config, "machine": machine,
        "steps": steps, "missing_steps": missing, "only": plan.get("only"),
        "cpu_time_s": round(sum(s["cpu_s"] for s in steps), 1),
        "wall_time_s": round(sum(s["elapsed_s"] for s in steps), 1),
        "sizes": config["data"]["sizes"], "tasks": _task_order(success),
        "instructions": config["eval"]["instructions"], "success": success, "opposite": opposite, "bench": bench,
        "episodes": episodes,
        "scenes": scenes, "scene_names": config["eval"].get("scenes", ["clean"]),
        "restored_steps": [s["dir"] for s in steps if s.get("from_store")],
        "stale_results": _load_json(root / "stale_results.json")["stale"] if (root / "stale_results.json").is_file() else [],
    }
    res["claims"] = claims(res)
    return res


def _task_order(success: list[dict]) -> list[str]:
    return [t for t in dict.fromkeys(r["task"] for r in success) if t != "overall"]


def cell(res: dict, policy: str, size: int, task: str = "overall", instructions: str | None = None) -> dict | None:
    """The success row of (policy, size, task, instruction set; default the primary set)."""
    instructions = instructions or res["instructions"][0]
    for r in res["success"]:
        if (r["policy"], r["size"], r["task"], r["instructions"]) == (policy, size, task, instructions):
            return r
    return None


def paired(res: dict, a: str, b: str, size: int, instructions: str | None = None,
           instructions_b: str | None = None) -> dict | None:
    """The exact McNemar test of policy `a` against `b` on the episodes both ran (matched by task
    and seed; at `size`, the primary instruction set by default), or None where either has no
    per-episode outcomes or they share no episode. `instructions_b`: `b`'s instruction set where
    it differs from `a`'s (one policy, training instructions against held-out paraphrases: the
    same scenes and noise, other words). `only_a` / `only_b`: the shared episodes only that side
    solved; `p_value`: two-sided exact binomial test of that split at 1/2."""
    instructions = instructions or res["instructions"][0]
    instructions_b = instructions_b or instructions

    def outcomes(policy, which):
        for e in res.get("episodes", []):
            if (e["policy"], e["size"], e["instructions"]) == (policy, size, which):
                return {(t, seed): ok for t, seed, ok in e["outcomes"]}
        return None

    return mcnemar(outcomes(a, instructions), outcomes(b, instructions_b))


def mcnemar(oa: dict | None, ob: dict | None) -> dict | None:
    """The exact McNemar test of two outcome maps {(task, seed): success} on their shared
    episodes (None where either is missing or they share none)."""
    from scipy.stats import binomtest

    if not oa or not ob:
        return None
    shared = sorted(set(oa) & set(ob))
    if not shared:
        return None
    only_a = sum(oa[k] and not ob[k] for k in shared)
    only_b = sum(ob[k] and not oa[k] for k in shared)
    p = binomtest(only_a, only_a + only_b).pvalue if only_a + only_b else 1.0
    return {"n": len(shared), "only_a": only_a, "only_b": only_b, "p_value": float(f"{p:.3g}")}


def scene_paired(res: dict, policy: str, scene: str) -> dict | None:
    """The exact McNemar test of `policy` on the primary scene against `scene`, at the largest
    size with the first instruction set, on the episodes (task, seed) both ran."""
    size, spec = max(res["sizes"]), res["instructions"][0]
    base = next((e for e in res.get("episodes", []) if (e["policy"], e["size"], e["instructions"]) == (policy, size, spec)),
                None)
    row = next((r for r in res.get("scenes", []) if (r["policy"], r["size"], r["scene"]) == (policy, size, scene)), None)
    if base is None or row is None:
        return None
    return mcnemar({(t, seed): ok for t, seed, ok in base["outcomes"]},
                   {(t, seed): ok for t, seed, ok in row["outcomes"]})


def _separated(a: dict, b: dict) -> bool:
    return a["ci95"][0] > b["ci95"][1] or b["ci95"][0] > a["ci95"][1]


def _verdict(right_way: bool, separated: bool) -> str:
    """A claim's verdict: "holds" (the right way and the intervals separated), "does not hold"
    (the wrong way and separated), otherwise "within noise"."""
    if separated:
        return "holds" if right_way else "does not hold"
    return "within noise"


def _main_policies(res: dict, kind: str) -> list[str]:
    return [p["name"] for p in res["config"]["policies"] if p["kind"] == kind and not p["ablates"]]


def claims(res: dict) -> dict:
    sizes = res["sizes"]
    big, small = max(sizes), min(sizes)
    out: dict[str, dict] = {}

    def best(kind: str, size: int):
        rows = [c for p in _main_policies(res, kind) if (c := cell(res, p, size))]
        return max(rows, key=lambda r: r["pc_success"]) if rows else None

    dual, spec, gen = best("dual", big), best("specialist", big), best("generalist", big)
    c1 = {"claim": "the dual system beats both specialist-only and generalist-only", "size": big,
          "measured": bool(dual and spec and gen)}
    if c1["measured"]:
        c1.update(dual=dual["policy"], dual_pc=dual["pc_success"], specialist=spec["policy"],
                  specialist_pc=spec["pc_success"], generalist=gen["policy"], generalist_pc=gen["pc_success"],
                  holds=dual["pc_success"] > max(spec["pc_success"], gen["pc_success"]),
                  separated=_separated(dual, spec) and _separated(dual, gen),
                  paired_specialist=paired(res, dual["policy"], spec["policy"], big),
                  paired_generalist=paired(res, dual["policy"], gen["policy"], big))
        worse = [o for o in (spec, gen) if o["pc_success"] >= dual["pc_success"] and _separated(dual, o)]
        c1["verdict"] = "does not hold" if worse else _verdict(c1["holds"], c1["separated"])
    out["C1"] = c1

    c2 = {"claim": "with few demonstrations the dual system keeps most of its success, specialist-only collapses",
          "small": small, "large": big, "measured": len(sizes) > 1 and bool(best("dual", small) and best("specialist", small))}
    if c2["measured"]:
        kept = {}
        for kind in ("dual", "specialist", "generalist"):
            for p in _main_policies(res, kind):
                lo, hi = cell(res, p, small), cell(res, p, big)
                if lo and hi:
                    kept[p] = {"kind": kind, "small_pc": lo["pc_success"], "large_pc": hi["pc_success"],
                               "retained": round(lo["pc_success"] / hi["pc_success"], 3) if hi["pc_success"] else None}
        c2["retention"] = kept
        d = [v["retained"] for v in kept.values() if v["kind"] == "dual" and v["retained"] is not None]
        s = [v["retained"] for v in kept.values() if v["kind"] == "specialist" and v["retained"] is not None]
        c2["holds"] = bool(d and s and max(d) > max(s) and max(d) >= 0.5)
        # noise: the success at the small size of the best dual against the best specialist-only
        ds, ss = best("dual", small), best("specialist", small)
        c2["separated"] = bool(ds and ss and _separated(ds, ss))
        c2["verdict"] = _verdict(c2["holds"], c2["separated"])
    out["C2"] = c2

    b = res["bench"]
    c3 = {"claim": f"the dual system controls >= {PAPER_SPEEDUP}x faster than the generalist alone",
          "measured": b is not None}
    if b is not None:
        c3.update(control_hz=b["control_hz"], generalist_only_hz=b["generalist_only_hz"], ratio=b["ratio"],
                  holds=b["ratio"] >= PAPER_SPEEDUP)
        c3["verdict"] = "holds" if c3["holds"] else "does not hold"  # a rate: no sampling noise
    out["C3"] = c3

    rows = []
    for p in res["config"]["policies"]:
        if p["ablates"]:
            a, base = cell(res, p["name"], big), cell(res, p["ablates"], big)
            if a and base:
                source = conditioning_source(p) if p["kind"] == "dual" else None
                rows.append({"policy": p["name"], "label": p["label"] or p["name"], "ablates": p["ablates"],
                             "source": source, "pc": a["pc_success"], "ci95": a["ci95"],
                             "base_pc": base["pc_success"], "drop": round(base["pc_success"] - a["pc_success"], 2),
                             "separated": _separated(a, base), "paired": paired(res, p["name"], p["ablates"], big)})
    sources = [r for r in rows if r["source"]]
    c4 = {"claim": "each conditioning source matters, the discretized actions most", "size": big,
          "measured": bool(sources), "ablations": rows}
    if sources:
        top = max(sources, key=lambda r: r["drop"])
        c4.update(largest_drop=top["policy"], largest_drop_source=top["source"],
                  every_drop_positive=all(r["drop"] > 0 for r in sources))
        # "the discretized actions most" is checkable only when they were ablated
        ablated_actions = any("discretized actions" in r["source"] for r in sources)
        c4["actions_most"] = top["source"] == "discretized actions" if ablated_actions else None
        c4["holds"] = c4["every_drop_positive"] and c4["actions_most"] is not False
        c4["separated"] = all(r["separated"] for r in sources)
        if any(r["separated"] and r["drop"] < 0 for r in sources):
            c4["verdict"] = "does not hold"  # an ablation measurably better than the full policy
        else:
            c4["verdict"] = _verdict(c4["holds"], c4["separated"])
    out["C4"] = c4
    return out
