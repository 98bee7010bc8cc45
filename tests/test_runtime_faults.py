"""The generalist in a worker process: real asynchrony, and control that survives the worker
crashing, hanging, failing or slowing down (each fault injected)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from helpers import CAM

from robodual.policies.base import from_pretrained
from robodual.runtime import ControlClock, ProcessWorker, StaleGeneralistError, WorkerSpec, make_runtime


def obs(seed=0):
    rng = np.random.default_rng(seed)
    return {CAM: rng.integers(0, 256, (16, 16, 3), dtype=np.uint8), "observation.state": rng.normal(size=4).astype(np.float32)}


def faulty(dual, fault, at_call=2, slow_s=0.0, once_file=None):
    return WorkerSpec("robodual.runtime.faults:faulty_generalist", dict(
        inner="robodual.policies.generalist_policy:load_generalist", inner_kwargs={"path": str(dual["generalist"])},
        fault=fault, at_call=at_call, slow_s=slow_s, once_file=once_file,
    ), threads=1)


def process_runtime(dual, spec, staleness_limit=10_000, **kw):
    """The tiny dual policy at 50 Hz with its generalist in a worker built from `spec`, ready.

    The specialist samples on the fast path: these tests drive control for fixed wall-clock
    windows, and the default graph path's one-time export on the first tick (seconds; `robodual
    serve` does it in its warm-up) would take most of a window."""
    policy = from_pretrained(dual["dual"])
    policy.specialist.inference = "fast"
    rt = make_runtime(policy, "process", control_hz=50, first_output_timeout_s=120,
                      staleness_limit=staleness_limit, worker_spec=spec, **kw)
    rt.channel.wait_ready(120)
    return rt


def run_ticks(rt, seconds, hz=50.0):
    """Drive the runtime on a fixed-rate clock for `seconds`; returns the actions (control must never stop)."""
    clock, actions, t_end = ControlClock(hz), [], time.monotonic() + seconds
    while time.monotonic() < t_end:
        actions.append(rt.step(obs(len(actions)), "push the block"))
        clock.wait()
    return actions


@pytest.mark.slow
def test_worker_runs_beside_control_and_ages_are_measured(dual):
    rt = process_runtime(dual, faulty(dual, "none", slow_s=0.1))
    try:
        actions = run_ticks(rt, 3.0)
        assert all(a.shape == (4,) and np.isfinite(a).all() for a in actions)
        recs = rt.records
        used = sorted({r.generalist_tick for r in recs})
        assert len(used) >= 3  # several generalist outputs arrived while control kept ticking
        # each output is >= 0.1 s old when it arrives: at 50 Hz, never used at age 0 after the first
        assert all(r.age >= 1 for r in recs if r.generalist_tick != 0)
        assert all(r.age == r.tick - r.generalist_tick for r in recs)
        assert {e.kind for e in rt.events} == {"started", "ready"}
    finally:
        rt.close()


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["crash", "hang", "raise"])
def test_control_survives_a_faulty_worker_and_the_worker_is_restarted(dual, tmp_path, fault):
    rt = process_runtime(dual, faulty(dual, fault, at_call=2, once_file=str(tmp_path / "once")), hang_timeout_s=3.0)
    try:
        actions = run_ticks(rt, 2.0)
        deadline = time.monotonic() + 180  # wait for the replacement's first output, still ticking
        while rt.channel.restarts == 0 or not any(
                r.generalist_tick is not None and r.generalist_tick > 0 and r.tick > r.generalist_tick
                for r in rt.records[-5:]):
            actions += run_ticks(rt, 0.5)
            assert time.monotonic() < deadline, [e.kind for e in rt.events]
        kinds = [e.kind for e in rt.events]
        expected = {"crash": "crashed", "hang": "hung", "raise": "error"}[fault]
        # the injected fault is the first thing that went wrong, and it was answered by a restart
        assert kinds[:4] == ["started", "ready", expected, "restarted"], kinds
        assert rt.channel.restarts >= 1
        assert all(np.isfinite(a).all() for a in actions)
        # while the worker was down the ticks went on with ever older conditioning...
        assert max(r.age for r in rt.records) > 5
        # ...and after the restart fresh outputs arrived again
        assert rt.records[-1].age < max(r.age for r in rt.records)
    finally:
        rt.close()


@pytest.mark.slow
def test_a_slow_worker_becomes_a_staleness_fault(dual):
    rt = process_runtime(dual, faulty(dual, "none", slow_s=2.0), staleness_limit=10)
    try:
        with pytest.raises(StaleGeneralistError, match="limit 10 ticks"):
            run_ticks(rt, 5.0)
        last = rt.records[-1]
        assert last.age == 11
        assert any(r.window == 0 for r in rt.records)  # past k_g it continued without generalist actions
    finally:
        rt.close()


@pytest.mark.slow
def test_a_worker_that_cannot_start_is_a_clear_error():
    w = ProcessWorker(WorkerSpec("robodual.policies.generalist_policy:load_generalist", {"path": "/nonexistent"}),
                      max_startup_failures=2)
    with pytest.raises(RuntimeError, match="failed 2 times before it was ready"):
        w.wait_ready(120)
    w.close()


@pytest.mark.slow
def test_reset_drops_the_output_of_a_call_from_the_previous_episode(dual):
    rt = process_runtime(dual, faulty(dual, "none", slow_s=0.5))
    try:
        for i in range(3):
            rt.step(obs(i), "push the block")  # tick 1 submitted a call that is still running
        assert not rt.channel.idle
        rt.reset()
        t0 = time.monotonic()
        rt.step(obs(0), "push the block")  # waits for a call of this episode, not the old one
        assert rt.records[-1].episode == 1 and rt.records[-1].generalist_tick == 0 and rt.records[-1].age == 0
        assert time.monotonic() - t0 > 0.5  # the old call finished, then a fresh one ran
    finally:
        rt.close()


@pytest.mark.slow
def test_a_standby_worker_takes_over_at_once(dual, tmp_path):
    rt = process_runtime(dual, faulty(dual, "crash", at_call=3, once_file=str(tmp_path / "once")),
                         hang_timeout_s=3.0, standby=True)
    try:
        deadline = time.monotonic() + 120
        while rt.channel._spare is None or not rt.channel._spare[2]:  # the standby has loaded
            rt.channel.poll(0)
            time.sleep(0.05)
            assert time.monotonic() < deadline
        run_ticks(rt, 2.0)
        kinds = [e.kind for e in rt.events]
        assert kinds[:4] == ["started", "ready", "crashed", "restarted"], kinds
        assert "took over" in rt.events[3].detail
        crash_tick = rt.events[2].tick
        after = [r for r in rt.records if r.tick > crash_tick + 5]
        # the standby answered within a few ticks instead of after a model load (seconds)
        assert after and max(r.age for r in after) < 50, max(r.age for r in after)
        assert rt.channel._spare is not None  # and a new standby is on its way
    finally:
        rt.close()
