"""Per-tick timing records of the runtime and their summary."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class TickRecord:
    tick: int
    specialist_ms: float  # wall time of this tick's specialist step (condition + sampling + aggregation)
    age: int | None  # age in ticks of the generalist output used (None: none was used)
    generalist_tick: int | None  # tick of the observation that output was computed from
    generalist_ms: float | None  # latency of the newest generalist call completed by this tick
    window: int  # generalist actions left in the shifted window (0: continued without them)
    missed_deadline: bool = False  # the tick's work overran the control period
    tick_ms: float | None = None  # the tick's whole work (observation in -> action out)
    episode: int = 0  # ticks restart at 0 each episode


@dataclass
class WorkerEvent:
    """Something the generalist worker did that the caller should know about."""

    kind: str  # started | ready | crashed | hung | error | restarted
    tick: int
    detail: str = ""


def percentiles(values, qs=(50, 90, 99)) -> dict[str, float]:
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    if v.size == 0:
        return {}
    out = {f"p{q}": round(float(np.percentile(v, q)), 3) for q in qs}
    out["mean"] = round(float(v.mean()), 3)
    out["max"] = round(float(v.max()), 3)
    return out


def summarize(records: list[TickRecord], events: list[WorkerEvent] | None = None) -> dict:
    """Latency percentiles (ms), conditioning age (ticks), missed deadlines and worker events."""
    ages = [r.age for r in records if r.age is not None]
    out = {
        "ticks": len(records),
        "specialist_ms": percentiles(r.specialist_ms for r in records),
        "tick_ms": percentiles(r.tick_ms for r in records),
        # one entry per generalist call (many ticks use the same output)
        "generalist_ms": percentiles(
            {(r.episode, r.generalist_tick): r.generalist_ms for r in records if r.generalist_ms is not None}.values()
        ),
        "age_ticks": percentiles(ages),
        "ticks_without_generalist_actions": int(sum(r.window == 0 for r in records)),
        "missed_deadlines": int(sum(r.missed_deadline for r in records)),
    }
    if events is not None:
        kinds: dict[str, int] = {}
        for e in events:
            kinds[e.kind] = kinds.get(e.kind, 0) + 1
        out["worker_events"] = kinds
    return out

