"""Ways the runtime gets generalist outputs: a worker process (real time), an in-process
generalist on simulated time (evaluation), and the blocking every-N-ticks scheme of the paper.

All three implement the same small interface (`GeneralistChannel`): `submit` an observation
when `idle`, `poll` for the newest completed output. Outputs carry the tick of the observation
they were computed from, so the runtime can measure their age.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from ..records import GeneralistOutput
from .timing import WorkerEvent


@dataclass
class GeneralistResult:
    output: GeneralistOutput  # batch of one; output.tick = tick of its observation
    latency_s: float  # how long the call took (simulated channels: the latency they simulate)


class GeneralistChannel(Protocol):
    #: the youngest age in ticks its outputs have after an episode's first tick (a staleness
    #: limit below it would hold every tick but the first)
    min_age: int

    events: list[WorkerEvent]

    @property
    def idle(self) -> bool:
        """True when a new observation may be submitted."""

    def submit(self, images: dict[str, np.ndarray], instruction: str, tick: int) -> bool:
        """Start a generalist call on this observation (False, and nothing happens, if busy)."""

    def poll(self, tick: int) -> GeneralistResult | None:
        """The newest output completed by `tick` that was not returned before, or None."""

    def wait(self, images: dict[str, np.ndarray], instruction: str, tick: int, timeout_s: float) -> GeneralistResult:
        """Block until an output is available, submitting this observation as soon as the channel
        can take it (the start of an episode: the robot waits for its first plan)."""

    def close(self) -> None: ...


def _as_batch(images: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(np.asarray(v))[None] for k, v in images.items()}


class SimulatedChannel:
    """The generalist in this process on simulated time.

    A call runs to completion when submitted, but its output is only released at the first tick
    whose start is at or after `submit tick + latency`, where latency is the call's measured wall
    time (times `latency_scale`) or a fixed `latency_s`. Slowness therefore shows up as staleness
    exactly as on a robot, independently of how fast the simulator itself steps. An output never
    reaches the tick it was submitted at (the specialist of that tick runs concurrently).
    """

    #: the generalist computes inside submit (on simulated time it would run beside control), so
    #: the runtime leaves that time out of the tick's work
    inline = True
    #: the youngest output it delivers after an episode's first tick is one tick old
    min_age = 1

    def __init__(self, generalist, period_s: float, latency_s: float | None = None, latency_scale: float = 1.0):
        if period_s <= 0:
            raise ValueError(f"control period must be > 0 s, got {period_s}")
        self.generalist, self.period_s = generalist, float(period_s)
        self.latency_s, self.latency_scale = latency_s, float(latency_scale)
        self.events: list[WorkerEvent] = []
        self._pending: tuple[int, GeneralistResult] | None = None

    @property
    def idle(self) -> bool:
        return self._pending is None

    def submit(self, images, instruction, tick) -> bool:
        if self._pending is not None:
            return False
        t0 = time.perf_counter()
        with torch.no_grad():
            out = self.generalist.generate(_as_batch(images), [instruction])
        measured = time.perf_counter() - t0
        latency = self.latency_s if self.latency_s is not None else measured * self.latency_scale
        out.tick = tick
        self._pending = (tick + max(1, math.ceil(latency / self.period_s - 1e-9)), GeneralistResult(out, latency))
        return True

    def poll(self, tick):
        if self._pending is not None and tick >= self._pending[0]:
            res, self._pending = self._pending[1], None
            return res
        return None

    def wait(self, images, instruction, tick, timeout_s):
        if self._pending is None:
            self.submit(images, instruction, tick)
        res, self._pending = self._pending[1], None  # the robot waits for the output
        return res

    def reset(self) -> None:
        self._pending = None

    def close(self) -> None:
        self._pending = None


class SyncChannel:
    """The paper's blocking scheme: the generalist runs on every `every`-th tick and control waits."""

    def __init__(self, generalist, every: int):
        if every < 1:
            raise ValueError(f"generalist_every must be >= 1 tick, got {every}")
        self.generalist, self.every = generalist, int(every)
        # the output of a call tick is fresh (age 0) and serves the `every` ticks up to the next
        # call, ages 0 .. every - 1: a limit below every - 1 holds the later ticks of each cycle
        self.min_age = 0
        self.events: list[WorkerEvent] = []
        self._ready: GeneralistResult | None = None
        self._last_tick: int | None = None

    @property
    def idle(self) -> bool:
        return True

    def submit(self, images, instruction, tick) -> bool:
        if self._last_tick is not None and tick - self._last_tick < self.every:
            return False
        t0 = time.perf_counter()
        with torch.no_grad():
            out = self.generalist.generate(_as_batch(images), [instruction])
        out.tick, self._last_tick = tick, tick
        self._ready = GeneralistResult(out, time.perf_counter() - t0)
        return True

    def poll(self, tick):
        res, self._ready = self._ready, None
        return res

    def wait(self, images, instruction, tick, timeout_s):
        if self._ready is None:
            self._last_tick = None
            self.submit(images, instruction, tick)
        return self.poll(tick)

    def reset(self) -> None:
        self._ready, self._last_tick = None, None

    def close(self) -> None:
        self._ready = None
