"""The runtime: the generalist and the specialist at control time (see dual_runtime.py)."""

from __future__ import annotations

from .channels import GeneralistResult, SimulatedChannel, SyncChannel
from .dual_runtime import ControlClock, DualRuntime, StaleGeneralistError
from .timing import TickRecord, WorkerEvent, summarize
from .worker import ProcessWorker, WorkerSpec

__all__ = [
    "MODES", "make_runtime", "RuntimePolicy", "DualRuntime", "ControlClock", "StaleGeneralistError",
    "ProcessWorker", "WorkerSpec", "SimulatedChannel", "SyncChannel", "GeneralistResult",
    "TickRecord", "WorkerEvent", "summarize",
]

#: process: the generalist in a worker process, real time (robots, the server, bench dual);
#: simulated: in-process on simulated time, outputs released after their measured latency (eval);
#: sync: the paper's blocking loop, the generalist every `generalist_every` ticks.
MODES = ("process", "simulated", "sync")


def make_runtime(
    policy,
    mode: str = "process",
    *,
    control_hz: float = 20.0,
    staleness_limit: int | None = None,
    generalist_every: int | None = None,
    generalist_latency_s: float | None = None,
    latency_scale: float = 1.0,
    generalist_threads: int | None = 1,
    specialist_threads: int | None = None,
    hang_timeout_s: float = 30.0,
    worker_spec: WorkerSpec | None = None,
    first_output_timeout_s: float = 600.0,
    standby: bool = False,
) -> DualRuntime:
    """A DualRuntime for a DualPolicy. `worker_spec` replaces the generalist the process worker
    builds (default: the policy's generalist loaded from its directory)."""
    if mode not in MODES:
        raise ValueError(f"runtime mode must be one of {MODES}, got {mode!r}")
    if control_hz <= 0:
        raise ValueError(f"control_hz must be > 0, got {control_hz}")
    period = 1.0 / control_hz
    if mode == "process":
        spec = worker_spec or WorkerSpec(
            "robodual.policies.generalist_policy:load_generalist", {"path": policy.generalist_path},
            threads=generalist_threads or 1, device=str(policy.device),
        )
        channel = ProcessWorker(spec, hang_timeout_s=hang_timeout_s, standby=standby)
    elif mode == "simulated":
        channel = SimulatedChannel(policy.generalist, period, generalist_latency_s, latency_scale)
    else:
        channel = SyncChannel(policy.generalist, generalist_every or policy.generalist_every)
    return DualRuntime(policy.specialist, channel, k_g=policy.k_g,
                       image_keys=list(policy.generalist.config.image_keys), staleness_limit=staleness_limit,
                       period_s=period, specialist_threads=specialist_threads,
                       first_output_timeout_s=first_output_timeout_s)


class RuntimePolicy:
    """A DualRuntime behind the Policy interface (reset / select_action), for `evaluate`.

    factory: builds another runtime like `runtime` (same policy, mode and settings), for
    evaluations that step several environments at once, one runtime each (`fork`)."""

    def __init__(self, policy, runtime: DualRuntime, mode: str, factory=None):
        self.policy, self.runtime, self.mode, self.factory = policy, runtime, mode, factory
        self.image_keys = policy.image_keys

    def __getattr__(self, name):  # action_dim, proprio_dim, image_size, ... of the dual policy
        return getattr(self.policy, name)

    def reset(self) -> None:
        self.runtime.reset()

    def select_action(self, obs, instruction):
        return self.runtime.step(obs, instruction)

    def fork(self) -> DualRuntime:
        """A new, independent runtime like this one (its own channel and tick count)."""
        if self.factory is None:
            raise ValueError("this RuntimePolicy has no runtime factory; pass factory= to step several environments")
        return self.factory()

    def summary(self) -> dict:
        return {"mode": self.mode, **self.runtime.summary()}

    def close(self) -> None:
        self.runtime.close()
