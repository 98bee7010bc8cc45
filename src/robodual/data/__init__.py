"""Datasets in LeRobot's v3.0 format (reading and writing without the ``lerobot`` package)."""

from .lerobot import CODEBASE_VERSION, LeRobotDataset, LeRobotDatasetWriter
from .stats import NormStats, aggregate_stats, compute_stats

__all__ = [
    "CODEBASE_VERSION",
    "LeRobotDataset",
    "LeRobotDatasetWriter",
    "NormStats",
    "aggregate_stats",
    "compute_stats",
]
