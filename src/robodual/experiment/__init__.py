"""Experiments: one config file naming data, policies, evaluation and benchmark; every step run
once in a directory named by a hash of its inputs (`plan`), through an executor (`executor`),
with a report of what was measured (`results`, `report`). The `robodual experiment` command."""

from .config import ExperimentConfig, load_config, parse_config
from .plan import Plan, Step
from .runner import run_experiment, run_plan

__all__ = ["ExperimentConfig", "Plan", "Step", "load_config", "parse_config", "run_experiment", "run_plan"]
