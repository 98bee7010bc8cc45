"""Executors: how a step directory gets run. One small interface, three implementations:

- `LocalExecutor` (the default): each step in its own local process
  (`python -m robodual.experiment.steps STEP_DIR`), its output in STEP_DIR/log.txt, one at a time
  (every step but the subset uses the whole machine);
- `InlineExecutor`: each step in this process (no process start-up; for tiny runs and debugging);
- `SubmititExecutor` (`executor_submitit.py`): each step a job on a SLURM cluster through
  submitit, several at once.

The scheduler (`runner.run_plan`) asks an executor to `submit` a step whose dependencies are
done, and polls the returned `Job` (`done()`, then `result()`, which raises what the step raised).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Protocol


class StepFailed(RuntimeError):
    """A step ended without writing its completion marker."""


class Job(Protocol):
    def done(self) -> bool: ...

    def result(self) -> dict: ...

    def cancel(self) -> None: ...


class Executor(Protocol):
    #: how many steps may run at once
    max_parallel: int

    def submit(self, step_dir: Path, device: str, threads: int | None, *, num_envs: int = 1) -> Job: ...


class _DoneJob:
    def __init__(self, result: dict | None = None, error: BaseException | None = None):
        self._result, self._error = result, error

    def done(self) -> bool:
        return True

    def result(self) -> dict:
        if self._error is not None:
            raise self._error
        return self._result  # type: ignore[return-value]

    def cancel(self) -> None:
        pass


class InlineExecutor:
    """Runs each step in this process, at submit time."""

    max_parallel = 1

    def submit(self, step_dir: Path, device: str, threads: int | None, *, num_envs: int = 1) -> Job:
        from .steps import run_step

        try:
            return _DoneJob(run_step(step_dir, device, threads, num_envs=num_envs))
        except Exception as e:  # reported by result(), as the other executors do
            return _DoneJob(error=e)


def _error_of(log: Path) -> str:
    """The last error line a step printed (its `robodual: error:` line or exception)."""
    try:
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return "no log"
    for ln in reversed(lines):
        if "Error" in ln or "error:" in ln:
            return ln.strip()
    return lines[-1].strip() if lines else "no output"


class _ProcessJob:
    def __init__(self, step_dir: Path, device: str, threads: int | None, num_envs: int = 1):
        self.step_dir = Path(step_dir)
        self.log = self.step_dir / "log.txt"
        cmd = [sys.executable, "-m", "robodual.experiment.steps", str(self.step_dir), "--device", device]
        if threads:
            cmd += ["--threads", str(threads)]
        if num_envs != 1:
            cmd += ["--num-envs", str(num_envs)]
        with open(self.log, "ab") as f:
            self.proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

    def done(self) -> bool:
        return self.proc.poll() is not None

    def result(self) -> dict:
        from .plan import read_done

        self.proc.wait()
        marker = read_done(self.step_dir)
        if self.proc.returncode != 0 or marker is None:
            raise StepFailed(f"step {self.step_dir.name} failed (exit {self.proc.returncode}): {_error_of(self.log)} "
                             f"(log: {self.log})")
        return marker

    def cancel(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class LocalExecutor:
    """Runs each step in its own local process, one at a time."""

    max_parallel = 1

    def submit(self, step_dir: Path, device: str, threads: int | None, *, num_envs: int = 1) -> Job:
        return _ProcessJob(step_dir, device, threads, num_envs)


def make_executor(name: str, folder: Path | None = None, **options) -> Executor:
    """`local`, `inline` or `submitit` (`options`: submitit's executor parameters, e.g.
    slurm_partition, timeout_min, gpus_per_node; `cluster="local"` runs the jobs on this machine)."""
    if name == "local":
        return LocalExecutor()
    if name == "inline":
        return InlineExecutor()
    if name == "submitit":
        from .executor_submitit import SubmititExecutor

        return SubmititExecutor(folder or Path("submitit"), **options)
    raise ValueError(f"--executor must be local, inline or submitit, got {name!r}")
