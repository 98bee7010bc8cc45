"""Several environments of one task stepped together, the policy batched across them.

`run_episodes` runs a list of episodes (seed, instruction) on `len(envs)` environments: each
environment takes the next episode as soon as its last one ends, and on every step the policy
acts for all running environments at once (`Controllers.act`). One environment is the serial
evaluation; any number gives the same episodes, since nothing is shared between environments:

* each environment has its own policy state (`Controllers`): a specialist's temporal-aggregation
  buffer and sampling-noise generator (`ControlState`), and for a dual policy its own runtime
  (its own generalist channel, tick count and shifted window) on a specialist bound to that
  state;
* the sampling noise of an episode comes from a generator seeded with the episode's seed, so an
  episode's actions depend on its seed alone, not on which episodes ran before it or beside it;
* a Meta-World or ALOHA scene depends on the reset seed alone (and so do its scene variations,
  `envs.variations`: each outcome keeps the env's `variation_params` of its episode).

So per-episode successes, steps and actions equal the serial run's up to float rounding of the
batched model (tested). A dual policy on simulated time with *measured* generalist latencies
depends on wall-clock time whatever the number of environments (a fixed `generalist_latency`,
or the sync runtime, makes it repeatable); its runtime summary's `specialist_ms` is then the
time of the batched call. The environments step one after the other in this process; the gain
is the policy's batch (one call for all environments instead of one each), which is what a GPU
runs best.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..runtime.dual_runtime import StaleGeneralistError


@dataclass
class Episode:
    """One episode to run: its index among the task's episodes, seed and instruction; `record`:
    keep video frames."""

    index: int
    seed: int
    instruction: str
    record: bool = False


@dataclass
class EpisodeOutcome:
    episode: Episode
    success: bool = False
    steps: int = 0
    sum_reward: float = 0.0
    held_ticks: int = 0  # ticks the policy raised a fault (stale generalist) and the robot held
    frames: list = field(default_factory=list)
    actions: list = field(default_factory=list)  # the actions sent, when asked for (tests)
    variation_params: dict = field(default_factory=dict)  # the env's scene variations of this episode


class Controllers:
    """The policy's state for each of `n` environments, and one batched control step for them.

    - a specialist (`select_actions`): one `ControlState` each, one batched sampling call;
    - a dual policy in a runtime (`RuntimePolicy`): one runtime each (the given one first, the
      others from its factory), their specialists bound to their own states and batched;
    - any other policy: itself for one environment, independent shallow copies (reset before
      each episode) for several, each acting on its own.
    """

    def __init__(self, policy, n: int):
        self.policy, self.n = policy, int(n)
        self.mode = "other"
        if hasattr(policy, "runtime") and hasattr(policy.runtime, "begin"):
            self.mode = "runtime"
            self.specialist = policy.runtime.specialist
            self.runtimes = [policy.runtime] + [policy.fork() for _ in range(self.n - 1)]
            for rt in self.runtimes:  # each runtime on its own control state
                rt.specialist = self.specialist.bind()
        elif hasattr(policy, "select_actions") and hasattr(policy, "new_state"):
            self.mode = "specialist"
            self.states = [policy.new_state() for _ in range(self.n)]
        else:
            self.copies = [policy] if self.n == 1 else [copy.copy(policy) for _ in range(self.n)]

    def reset(self, i: int, seed: int) -> None:
        """Env `i` starts an episode whose sampling noise is seeded with `seed`."""
        if self.mode == "runtime":
            rt = self.runtimes[i]
            rt.reset()
            rt.specialist.control_state.seed(seed, self.specialist.device)
        elif self.mode == "specialist":
            self.states[i].reset()
            self.states[i].seed(seed, self.policy.device)
        else:
            self.copies[i].reset()

    def act(self, idx: list[int], obs: list[dict], instructions: list[str]) -> list[np.ndarray | None]:
        """One control step of environments `idx`; None where the robot must hold (a stale
        generalist)."""
        if self.mode == "specialist":
            return self.policy.select_actions(obs, instructions, [self.states[i] for i in idx])
        if self.mode == "other":
            out = []
            for i, o, text in zip(idx, obs, instructions):
                try:
                    out.append(self.copies[i].select_action(o, text))
                except StaleGeneralistError:
                    out.append(None)
            return out
        actions: list[np.ndarray | None] = [None] * len(idx)
        go, gens, ages = [], [], []
        for j, i in enumerate(idx):
            try:
                out_g, age = self.runtimes[i].begin(obs[j], instructions[j])
            except StaleGeneralistError:
                continue
            go.append(j), gens.append(out_g), ages.append(age)
        if go:
            t0 = time.perf_counter()
            acts = self.specialist.select_actions([obs[j] for j in go], [instructions[j] for j in go],
                                                  [self.runtimes[idx[j]].specialist.control_state for j in go], gens, ages)
            t1 = time.perf_counter()
            for j, a in zip(go, acts):
                self.runtimes[idx[j]].end(t0, t1)
                actions[j] = a
        return actions

    def summary(self) -> dict | None:
        """The runtimes' timing summary (None: no runtime); with several, their ticks together."""
        if self.mode != "runtime":
            return None
        if self.n == 1:
            return self.policy.summary()
        from ..runtime.timing import summarize

        records, events = [], []
        for r, rt in enumerate(self.runtimes):  # episodes numbered apart: generalist calls stay distinct
            records += [dataclasses.replace(t, episode=(t.episode, r)) for t in rt.records]
            events += list(rt.events)
        return {"mode": self.policy.mode, **summarize(records, events), "runtimes": self.n}

    def close(self) -> None:
        if self.mode == "runtime":
            for rt in self.runtimes[1:]:
                rt.close()
            self.policy.runtime.specialist = self.specialist


def run_episodes(
    envs: list,
    controllers: Controllers,
    episodes: list[Episode],
    max_steps: int,
    frame: Callable[[object, dict], np.ndarray] | None = None,
    on_done: Callable[[EpisodeOutcome], None] | None = None,
    keep_actions: bool = False,
) -> list[EpisodeOutcome]:
    """Run `episodes` on `envs` (one task), each env taking the next episode when its last one
    ends; returns the outcomes in the order of `episodes`. An episode ends at the first
    successful step, when the env terminates or truncates, or after `max_steps` steps.
    `frame(env, obs)`: the video frame of an observation (episodes with `record`)."""
    if len(envs) > controllers.n:
        raise ValueError(f"run_episodes: {len(envs)} environments but controllers for {controllers.n}")
    queue = deque(episodes)
    running: dict[int, tuple[EpisodeOutcome, dict, np.ndarray | None]] = {}
    done: list[EpisodeOutcome] = []

    def start(i: int) -> None:
        ep = queue.popleft()
        controllers.reset(i, ep.seed)
        obs = envs[i].reset(seed=ep.seed)
        out = EpisodeOutcome(ep, variation_params=dict(getattr(envs[i], "variation_params", None) or {}))
        running[i] = (out, obs, None)

    for i in range(min(len(envs), len(queue))):
        start(i)
    while running:
        idx = sorted(running)
        for i in idx:
            out, obs, _ = running[i]
            if out.episode.record and frame is not None:
                out.frames.append(frame(envs[i], obs))
        actions = controllers.act(idx, [running[i][1] for i in idx], [running[i][0].episode.instruction for i in idx])
        for i, action in zip(idx, actions):
            out, obs, last = running[i]
            env = envs[i]
            if action is None:  # what a robot does on this fault: hold position
                action, out.held_ticks = env.hold_action(last), out.held_ticks + 1
            action = np.asarray(action, dtype=np.float32)
            if keep_actions:
                out.actions.append(action)
            obs, reward, terminated, truncated, info = env.step(action)
            out.steps += 1
            out.sum_reward += float(reward)
            out.success = bool(info.get("success"))
            if out.success or terminated or truncated or out.steps >= max_steps:
                if out.episode.record and frame is not None:
                    out.frames.append(frame(env, obs))
                done.append(out)
                del running[i]
                if on_done is not None:
                    on_done(out)
                if queue:
                    start(i)
            else:
                running[i] = (out, obs, action)
    order = {id(ep): k for k, ep in enumerate(episodes)}
    return sorted(done, key=lambda o: order[id(o.episode)])
