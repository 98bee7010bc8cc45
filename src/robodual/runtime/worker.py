"""The generalist in its own process: real-time asynchrony, a thread budget of its own, and
isolation from its faults.

A process rather than a thread because a hung thread cannot be stopped in Python, and a crash
(segfault, CUDA error, OOM kill) in a thread takes control down with it. The worker is built in
the child from a picklable `WorkerSpec` ("module:function" + keyword arguments), so the same
mechanism serves trained checkpoints, the benchmark's random timing model and fault injection.
The parent watches it: a dead process is a crash, a call running longer than `hang_timeout_s`
is a hang (the process is killed); either way a new worker is started and the event reported.
Control never waits for any of this.
"""

from __future__ import annotations

import importlib
import multiprocessing as mp
import os
import time
import traceback
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..records import GeneralistOutput
from .channels import GeneralistResult
from .timing import WorkerEvent


@dataclass
class WorkerSpec:
    factory: str  # "package.module:function" returning an object with generate(images, instructions)
    kwargs: dict[str, Any] = field(default_factory=dict)
    threads: int = 1  # torch threads of the worker process (its CPU budget)
    device: str = "cpu"  # passed to the factory as `device` unless the kwargs name one


def resolve_factory(name: str):
    mod, _, fn = name.partition(":")
    if not fn:
        raise ValueError(f"worker factory must be 'module:function', got {name!r}")
    return getattr(importlib.import_module(mod), fn)


def _child_main(conn, spec: WorkerSpec) -> None:
    torch.set_num_threads(max(1, spec.threads))
    try:
        kwargs = {"device": spec.device, **spec.kwargs}
        generalist = resolve_factory(spec.factory)(**kwargs)
        if hasattr(generalist, "eval"):
            generalist.eval()
        if hasattr(generalist, "warmup"):
            generalist.warmup()
        params = sum(p.numel() for p in generalist.parameters()) if hasattr(generalist, "parameters") else None
    except BaseException:
        conn.send(("error", None, "building the generalist failed:\n" + traceback.format_exc()))
        return
    conn.send(("ready", None, {"pid": os.getpid(), "params": params}))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        seq, tick, images, instruction = msg
        t0 = time.perf_counter()
        try:
            with torch.no_grad():
                out = generalist.generate({k: torch.as_tensor(v)[None] for k, v in images.items()}, [instruction])
            payload = {
                "tick": tick,
                "actions": out.actions.float().cpu().numpy(),
                "latents": out.latents.float().cpu().numpy(),
                "latents_mask": out.latents_mask.cpu().numpy(),
                "latency_s": time.perf_counter() - t0,
            }
        except BaseException:
            conn.send(("error", seq, traceback.format_exc()))
            return  # a failed call leaves the model in an unknown state: the parent restarts us
        conn.send(("output", seq, payload))


class ProcessWorker:
    """A `GeneralistChannel` backed by a worker process, restarted after a crash or hang."""

    #: an output computed from tick t's observation arrives at tick t + 1 at the earliest
    min_age = 1

    def __init__(self, spec: WorkerSpec, *, hang_timeout_s: float = 30.0, startup_timeout_s: float = 600.0,
                 max_startup_failures: int = 3, standby: bool = False):
        """standby: keep a second, loaded worker ready to take over at once after a fault
        (recovery in ticks instead of a model load; costs a second copy of the generalist)."""
        self.spec = spec
        self.standby = bool(standby)
        self._spare = None  # (process, pipe, ready) of the standby worker
        # A worker that dies before it is ready is misconfigured (bad path, no memory), not
        # unlucky: after this many such failures in a row, poll raises instead of retrying.
        self.max_startup_failures = int(max_startup_failures)
        self._startup_failures = 0
        self.hang_timeout_s, self.startup_timeout_s = float(hang_timeout_s), float(startup_timeout_s)
        self.events: list[WorkerEvent] = []
        self.info: dict[str, Any] = {}
        self.restarts = 0
        self._ctx = mp.get_context("spawn")  # never fork a process holding torch threads / CUDA
        self._seq = 0
        self._discard_through = 0  # outputs of calls up to this number belong to a past episode
        self._proc = None
        self._start(tick=0, kind="started")
        if self.standby:
            self._start_spare()

    # -- process management --------------------------------------------------------------------
    def _spawn(self):
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(target=_child_main, args=(child, self.spec), daemon=True,
                                 name="robodual-generalist")
        proc.start()
        child.close()
        return proc, parent

    def _start(self, tick: int, kind: str) -> None:
        self._proc, self._conn = self._spawn()
        self._ready, self._started_at = False, time.monotonic()
        self._inflight: tuple[int, int, float] | None = None  # (seq, tick, wall start)
        self.events.append(WorkerEvent(kind, tick, f"pid {self._proc.pid}"))

    def _start_spare(self) -> None:
        proc, conn = self._spawn()
        self._spare = [proc, conn, False]

    def _poll_spare(self) -> None:
        if self._spare is None:
            return
        proc, conn, _ = self._spare
        try:
            while conn.poll():
                kind, _, _ = conn.recv()
                if kind == "ready":
                    self._spare[2] = True
                elif kind == "error":
                    raise EOFError
        except (EOFError, OSError):
            proc.kill()
            self._spare = None  # a new one is started at the next restart

    def _take_over(self, tick: int) -> bool:
        """Make the ready standby the active worker; False if there is none."""
        self._poll_spare()
        if self._spare is None or not self._spare[2] or not self._spare[0].is_alive():
            return False
        self._proc, self._conn, _ = self._spare
        self._spare = None
        self._ready, self._started_at, self._inflight = True, time.monotonic(), None
        self.events.append(WorkerEvent("restarted", tick, f"standby pid {self._proc.pid} took over"))
        self._start_spare()
        return True

    def _kill(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            self._proc.kill()
        if self._proc is not None:
            self._proc.join(timeout=5)
        try:
            self._conn.close()
        except OSError:
            pass

    def _restart(self, tick: int, why: str, detail: str) -> None:
        self.events.append(WorkerEvent(why, tick, detail))
        self._kill()
        if not self._ready:
            self._startup_failures += 1
            if self._startup_failures >= self.max_startup_failures:
                self._proc = None
                raise RuntimeError(
                    f"the generalist worker failed {self._startup_failures} times before it was ready: {detail}"
                )
        self.restarts += 1
        if self.standby and self._take_over(tick):
            return
        self._start(tick, "restarted")
        if self.standby and self._spare is None:
            self._start_spare()

    @property
    def ready(self) -> bool:
        return self._ready

    @property
    def idle(self) -> bool:
        return self._ready and self._inflight is None

    # -- channel interface ---------------------------------------------------------------------
    def submit(self, images, instruction, tick) -> bool:
        if not self.idle:
            return False
        self._seq += 1
        images = {k: np.ascontiguousarray(v) for k, v in images.items()}
        try:
            self._conn.send((self._seq, int(tick), images, str(instruction)))
        except (OSError, EOFError, BrokenPipeError):
            self._restart(tick, "crashed", "the worker's pipe closed")
            return False
        self._inflight = (self._seq, int(tick), time.monotonic())
        return True

    def poll(self, tick) -> GeneralistResult | None:
        newest = None
        self._poll_spare()
        try:
            while self._conn.poll():
                kind, seq, payload = self._conn.recv()
                if kind == "ready":
                    self._ready, self.info, self._startup_failures = True, payload, 0
                    self.events.append(WorkerEvent("ready", tick, f"pid {payload.get('pid')}"))
                elif kind == "output":
                    self._inflight = None
                    if seq <= self._discard_through:
                        continue
                    out = GeneralistOutput(
                        actions=torch.from_numpy(payload["actions"]), latents=torch.from_numpy(payload["latents"]),
                        latents_mask=torch.from_numpy(payload["latents_mask"]), tick=int(payload["tick"]),
                    )
                    newest = GeneralistResult(out, float(payload["latency_s"]))
                elif kind == "error":
                    self._restart(tick, "error", " | ".join(str(payload).strip().splitlines()[-3:]))
                    return newest
        except (EOFError, OSError):
            self._restart(tick, "crashed", f"the worker exited (code {self._proc.exitcode})")
            return newest
        now = time.monotonic()
        if not self._proc.is_alive():
            self._restart(tick, "crashed", f"the worker exited (code {self._proc.exitcode})")
        elif self._inflight is not None and now - self._inflight[2] > self.hang_timeout_s:
            self._restart(tick, "hung", f"no output for {now - self._inflight[2]:.1f} s (limit {self.hang_timeout_s} s)")
        elif not self._ready and now - self._started_at > self.startup_timeout_s:
            self._restart(tick, "hung", f"not ready after {self.startup_timeout_s} s")
        return newest

    def wait(self, images, instruction, tick: int, timeout_s: float) -> GeneralistResult:
        """Block for an output. A call that raises here (e.g. the observation lacks the
        generalist's camera) would raise again on every retry, so it is raised to the caller."""
        deadline = time.monotonic() + timeout_s
        seen = len(self.events)
        while time.monotonic() < deadline:
            res = self.poll(tick)
            if res is not None:
                return res
            errors = [e for e in self.events[seen:] if e.kind == "error"]
            if errors and images is not None:
                raise RuntimeError(f"the generalist failed on this observation: {errors[0].detail}")
            if self.idle and images is not None:
                self.submit(images, instruction, tick)
            time.sleep(0.002)
        raise TimeoutError(f"the generalist worker gave no output within {timeout_s} s")

    def wait_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not self._ready:
            if time.monotonic() > deadline:
                raise TimeoutError(f"the generalist worker was not ready within {timeout_s} s")
            self.poll(0)
            time.sleep(0.01)

    def reset(self) -> None:
        """A new episode: the output of a call still in flight will be dropped when it arrives
        (its ticks count from another episode); control does not wait for it here."""
        self._discard_through = self._seq

    def close(self) -> None:
        if self._spare is not None:
            self._spare[0].kill()
            self._spare[0].join(timeout=5)
            self._spare = None
        try:
            self._conn.send(None)
        except (OSError, EOFError, BrokenPipeError):
            pass
        if self._proc is not None:
            self._proc.join(timeout=2)
            self._kill()
        self._proc = None

    def __del__(self):
        try:
            if self._proc is not None:
                self._kill()
        except Exception:
            pass
