"""The smoke-test experiment (experiments/smoke_metaworld.toml: 1 Meta-World task, 2
demonstrations, tiny models, 2 training steps, 1 short evaluation episode), run once per test
session and shared by test_experiment and test_report_browser."""

from __future__ import annotations

import shutil
from pathlib import Path

#: the shipped smoke-test experiment (users run the same file)
SMOKE = Path(__file__).resolve().parents[1] / "experiments" / "smoke_metaworld.toml"
TINY_TOML = SMOKE.read_text()

_RUN: dict[str, Path] = {}


def tiny_experiment(tmp_path_factory) -> tuple[Path, Path, dict]:
    """(config file, experiment directory, what run_experiment returned), made once per session.
    Tests that change the directory work on a copy (`copy_experiment`)."""
    if "dir" not in _RUN:
        from robodual.experiment import load_config, run_experiment
        from robodual.experiment.executor import InlineExecutor

        base = tmp_path_factory.mktemp("tiny_experiment")
        cfg_path = base / "tiny.toml"
        cfg_path.write_text(TINY_TOML)
        # two environments per evaluation: the batched path (any number gives the same episodes)
        res = run_experiment(load_config(cfg_path), base / "out", InlineExecutor(), progress=False, num_envs=2)
        _RUN.update(dir=base / "out", config=cfg_path, result=res)
    return _RUN["config"], _RUN["dir"], _RUN["result"]


def copy_experiment(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True)
    return dst
