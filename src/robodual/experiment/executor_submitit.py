"""A cluster executor over submitit (`pip install "robodual[cluster]"`): each step is one job
(SLURM by default; `cluster="local"` or `"debug"` runs jobs on this machine, as the tests do).

Job logs and pickles live in `folder` (the experiment's `submitit/`); the step itself writes only
into its step directory, and its completion marker there is what counts, so a job killed by the
cluster is simply run again by the next `robodual experiment run`.
"""

from __future__ import annotations

from pathlib import Path


def _run(step_dir: str, device: str, threads: int | None, num_envs: int = 1) -> dict:
    from .steps import run_step

    return run_step(step_dir, device, threads, num_envs=num_envs)


class _SubmititJob:
    def __init__(self, job):
        self.job = job

    def done(self) -> bool:
        return self.job.done()

    def result(self) -> dict:
        return self.job.result()

    def cancel(self) -> None:
        self.job.cancel(check=False)


class SubmititExecutor:
    """Submits each step as a submitit job.

    Args:
        folder: where submitit keeps its job files and logs.
        cluster: None (auto: SLURM where available), "slurm", "local" or "debug".
        max_parallel: jobs in flight at once.
        parameters: submitit executor parameters (timeout_min, slurm_partition, gpus_per_node,
            cpus_per_task, mem_gb, ...).
    """

    def __init__(self, folder: str | Path, cluster: str | None = None, max_parallel: int = 4, **parameters):
        try:
            import submitit
        except ImportError:
            raise ValueError('the submitit executor needs submitit: pip install "robodual[cluster]"') from None
        if not (isinstance(max_parallel, int) and max_parallel > 0):
            raise ValueError(f"submitit executor: max_parallel must be an integer > 0, got {max_parallel!r}")
        self.max_parallel = max_parallel
        self.executor = submitit.AutoExecutor(folder=str(folder), cluster=cluster)
        if parameters:
            self.executor.update_parameters(**parameters)

    def submit(self, step_dir: Path, device: str, threads: int | None, *, num_envs: int = 1) -> _SubmititJob:
        self.executor.update_parameters(name=Path(step_dir).name)
        return _SubmititJob(self.executor.submit(_run, str(step_dir), device, threads, num_envs))
