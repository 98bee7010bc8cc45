"""The dual system at control time: the specialist on every tick, conditioned on the newest
generalist output through the shifted window set by that output's *measured* age.

Per tick (`step`):
1. take the newest output the generalist channel has completed;
2. if the channel is idle, hand it this tick's observation (the newest it can get);
3. age = this tick - the tick of the observation the output was computed from. With age < k_g
   the specialist sees the generalist's actions from `age` on (shifted window); with age >= k_g
   none are left and it continues on the latents alone (the branch the generalist-action
   dropout trained); past `staleness_limit` ticks `StaleGeneralistError` is raised so the
   caller can hold position;
4. the specialist denoises a chunk, which temporal aggregation blends with the earlier ones.

The channel decides what asynchrony means: a worker process (real time), simulated time, or the
paper's blocking every-N-ticks scheme (see `channels.py`, `worker.py`).
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import torch

from ..records import GeneralistOutput
from .channels import GeneralistChannel, GeneralistResult
from .timing import TickRecord, WorkerEvent, summarize


class StaleGeneralistError(RuntimeError):
    """The newest generalist output is older than the runtime's staleness limit."""

    def __init__(self, tick: int, age: int | None, limit: int):
        self.tick, self.age, self.limit = tick, age, limit
        what = "no generalist output yet" if age is None else f"the newest generalist output is {age} ticks old"
        super().__init__(f"tick {tick}: {what} (staleness limit {limit} ticks); hold position")


class DualRuntime:
    def __init__(
        self,
        specialist,
        channel: GeneralistChannel,
        *,
        k_g: int,
        image_keys: list[str],
        staleness_limit: int | None = None,
        period_s: float | None = None,
        specialist_threads: int | None = None,
        first_output_timeout_s: float = 600.0,
    ):
        """specialist: a SpecialistPolicy trained with a generalist. image_keys: the cameras the
        generalist reads (only those travel to it). staleness_limit: ticks; by default the
        checkpoint's own `latency_max`, the oldest output training paired the specialist with
        (4 k_g for checkpoints that do not record it); a larger limit is allowed with a warning.
        period_s: the control period, for missed-deadline accounting."""
        self.specialist, self.channel, self.k_g = specialist, channel, int(k_g)
        self.image_keys = list(image_keys)
        trained = getattr(getattr(specialist, "config", None), "latency_max", None)
        default = int(trained) if trained is not None else 4 * self.k_g
        self.staleness_limit = int(staleness_limit if staleness_limit is not None else default)
        if self.staleness_limit < 0:
            raise ValueError(f"staleness_limit must be >= 0 ticks, got {self.staleness_limit}")
        floor = int(getattr(channel, "min_age", 0))
        if staleness_limit is None and self.staleness_limit < floor:
            # e.g. latency_max = 0 (trained without latency-aware pairs) on an asynchronous channel:
            # the default limit would hold the robot on every tick but the first
            raise ValueError(
                f"the specialist was trained with latency_max {self.staleness_limit} ticks, the default staleness "
                f"limit, but this runtime's generalist outputs are at least {floor} tick(s) old "
                f"({type(channel).__name__}): every tick would hold. Give a staleness limit of at least {floor} "
                f"(--staleness-limit; e.g. {max(floor, self.k_g)}) to run it on older outputs than it was trained on, or "
                f"train with latency_max >= {floor}")
        if trained is not None and self.staleness_limit > int(trained):
            warnings.warn(
                f"staleness limit {self.staleness_limit} ticks is beyond what the specialist was trained on "
                f"(latency_max {int(trained)} ticks): older generalist outputs condition it out of distribution; "
                f"train with --latency-max {self.staleness_limit} to cover them", stacklevel=2)
        self.period_s = period_s
        self.first_output_timeout_s = float(first_output_timeout_s)
        if specialist_threads:
            torch.set_num_threads(int(specialist_threads))
        self.records: list[TickRecord] = []
        self.episode = -1
        self.reset()

    # -- episode -------------------------------------------------------------------------------
    def reset(self) -> None:
        self.episode += 1
        self.specialist.reset()
        if hasattr(self.channel, "reset"):
            self.channel.reset()
        self.tick = 0
        self.latest: GeneralistResult | None = None
        self.instruction: str | None = None
        self._since = 0  # outputs of observations before this tick belong to an earlier instruction

    def _images(self, obs: dict) -> dict[str, np.ndarray]:
        missing = [k for k in self.image_keys if k not in obs]
        if missing:
            raise KeyError(f"observation is missing {missing}; the generalist needs {self.image_keys}")
        return {k: np.asarray(obs[k]) for k in self.image_keys}

    def _take(self, res: GeneralistResult | None) -> None:
        if res is None or res.output.tick < self._since:
            return  # computed for an earlier instruction: it must not condition this one
        if self.latest is None or res.output.tick >= self.latest.output.tick:
            self.latest = res

    @property
    def events(self) -> list[WorkerEvent]:
        return self.channel.events

    # -- control -------------------------------------------------------------------------------
    def step(self, obs: dict, instruction: str) -> np.ndarray:
        """One control tick: observation -> action. Raises StaleGeneralistError past the limit."""
        out, age = self.begin(obs, instruction)
        t0 = time.perf_counter()
        action = self.specialist.select_action(obs, instruction, generalist=out, age=age)
        self.end(t0, time.perf_counter())
        return action

    def begin(self, obs: dict, instruction: str) -> tuple[GeneralistOutput, int]:
        """The first half of `step`: the tick's generalist output and its age, for the caller to
        run the specialist on (several runtimes' specialists batched, in evaluation), then `end`.
        Raises StaleGeneralistError past the limit (the tick is then complete)."""
        t_start = time.perf_counter()
        tick = self.tick
        self.tick += 1
        if instruction != self.instruction:  # a new task: nothing of the old one may condition it
            if self.instruction is not None:
                self.specialist.reset()  # nor blend into its actions through temporal aggregation
                if hasattr(self.channel, "reset"):
                    self.channel.reset()  # calls in flight for the old instruction are dropped
            self.instruction, self.latest, self._since = instruction, None, tick
        images = self._images(obs)
        t_channel = time.perf_counter()
        self._take(self.channel.poll(tick))
        waited = self.latest is None and tick == self._since
        if waited:
            # An episode's (or a new instruction's) first tick: the robot waits for the first plan
            # rather than move unguided.
            self._take(self.channel.wait(images, instruction, tick, self.first_output_timeout_s))
        elif self.channel.idle:
            self.channel.submit(images, instruction, tick)
            self._take(self.channel.poll(tick))
        if getattr(self.channel, "inline", False):
            t_start += time.perf_counter() - t_channel  # simulated: the generalist is not this tick's work
        out: GeneralistOutput | None = self.latest.output if self.latest else None
        age = None if out is None else tick - out.tick
        if age is None or age > self.staleness_limit:
            self.records.append(TickRecord(tick, 0.0, age, out.tick if out else None,
                                           self.latest.latency_s * 1e3 if self.latest else None, 0,
                                           tick_ms=(time.perf_counter() - t_start) * 1e3, episode=self.episode))
            # the robot holds: chunks predicted for the ticks it holds through must not be
            # executed when control resumes, so temporal aggregation starts afresh
            self.specialist.reset()
            raise StaleGeneralistError(tick, age, self.staleness_limit)
        self._open = (tick, t_start, out, age)
        return out, age

    def end(self, t0: float, t1: float) -> None:
        """The second half of `step`: record the tick whose specialist ran from t0 to t1
        (perf_counter seconds)."""
        tick, t_start, out, age = self._open
        tick_s = t1 - t_start
        self.records.append(TickRecord(
            tick=tick, specialist_ms=(t1 - t0) * 1e3, age=age, generalist_tick=out.tick,
            generalist_ms=self.latest.latency_s * 1e3, window=max(0, self.k_g - age),
            missed_deadline=bool(self.period_s is not None and tick_s > self.period_s), tick_ms=tick_s * 1e3,
            episode=self.episode,
        ))

    def summary(self) -> dict:
        return summarize(self.records, self.events)

    def close(self) -> None:
        self.channel.close()


class ControlClock:
    """A fixed-rate clock: `wait()` sleeps until the next tick's deadline and reports whether the
    previous tick overran its period (a missed deadline). A late tick does not try to catch up:
    the schedule restarts from now, as a real-time controller would."""

    def __init__(self, hz: float):
        if hz <= 0:
            raise ValueError(f"control rate must be > 0 Hz, got {hz}")
        self.period_s = 1.0 / float(hz)
        self._next = time.perf_counter() + self.period_s
        self.missed = 0

    def wait(self) -> bool:
        now = time.perf_counter()
        if now > self._next:
            self.missed += 1
            self._next = now + self.period_s
            return True
        time.sleep(self._next - now)
        self._next += self.period_s
        return False
