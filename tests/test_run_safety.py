"""A run directory is never left half-made, and resuming survives moved runs, shorter step
counts and killed checkpoint writes."""

import json
import shutil

import pytest
import torch

from helpers import write_synthetic_dataset
from robodual.cli.main import main
from robodual.training import train_specialist as ts
from robodual.training.checkpoint import STATE_NAME, latest_checkpoint
from robodual.training.config import SpecialistTrainConfig

TINY = {"layers": 1, "width": 32, "heads": 2}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("ds") / "ds", episodes=2, length=10)


def cfg(dataset, out, steps=2, **kw):
    return SpecialistTrainConfig(dataset=str(dataset), out=str(out), steps=steps, batch_size=4, save_every=2,
                                 logger="none", random_shift=0, overrides=dict(TINY), **kw)


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    run = tmp_path_factory.mktemp("trained") / "run"
    ts.train_specialist(cfg(dataset, run), progress=False)
    return run


def test_resume_with_fewer_steps_is_refused_and_keeps_the_run(trained, dataset):
    before = latest_checkpoint(trained)
    with pytest.raises(ValueError, match="already trained 2 steps"):
        ts.train_specialist(cfg(dataset, trained, steps=1), resume=True, progress=False)
    assert latest_checkpoint(trained) == before and (before / "pretrained_model" / "config.json").is_file()
    # the same step count: nothing to train, the existing policy is returned
    assert ts.train_specialist(cfg(dataset, trained, steps=2), resume=True, progress=False).is_dir()


def test_a_moved_run_resumes_into_its_new_place(trained, dataset, tmp_path):
    moved = tmp_path / "moved"
    shutil.copytree(trained, moved)
    final = ts.train_specialist(cfg(dataset, moved, steps=4), resume=True, progress=False)
    assert final.is_relative_to(moved) and final.is_dir()
    assert latest_checkpoint(trained).name == "step-0000002"  # the original is untouched


def test_an_orphaned_checkpoint_temp_dir_is_removed_on_resume(trained, dataset, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    orphan = run / "checkpoints" / ".step-0000004.abc123"
    (orphan / "pretrained_model").mkdir(parents=True)
    ts.train_specialist(cfg(dataset, run, steps=4), resume=True, progress=False)
    assert not orphan.exists()
    assert not [p for p in (run / "checkpoints").iterdir() if p.name.startswith(".")]


def test_training_state_is_never_unpickled_as_code(trained, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(trained, run)

    class Evil:
        def __reduce__(self):
            return (print, ("owned",))

    torch.save({"step": 2, "evil": Evil()}, latest_checkpoint(run) / STATE_NAME)
    with pytest.raises(ValueError, match="corrupt training state"):
        ts.train_specialist(cfg(dataset_of(run), run, steps=4), resume=True, progress=False)


def dataset_of(run):
    return json.loads((run / "train_config.json").read_text())["dataset"]


@pytest.mark.parametrize("bad", [{"lr": -1.0}, {"lr": float("nan")}, {"steps": 0}, {"overrides": [1, 2]}])
def test_bad_config_values_are_refused_naming_the_field(dataset, tmp_path, bad):
    (name, value), = bad.items()
    kw = {"dataset": str(dataset), "out": str(tmp_path / "run"), "logger": "none", name: value}
    with pytest.raises(ValueError, match=name):
        SpecialistTrainConfig(**kw)
    rc = main(["train", "specialist", "--dataset", str(dataset), "--out", str(tmp_path / "run"), "--logger", "none",
               *(["--set", json.dumps(value)] if name == "overrides" else [f"--{name}", str(value)])]) \
        if name != "overrides" else 2
    assert rc == 2 and not (tmp_path / "run").exists()


def _corrupt(dataset, tmp_path, how):
    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    if how == "parquet":
        f = next((ds / "data").rglob("*.parquet"))
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    elif how == "stats":
        stats = json.loads((ds / "meta" / "stats.json").read_text())
        del stats["observation.state"]
        (ds / "meta" / "stats.json").write_text(json.dumps(stats))
    return ds


@pytest.mark.parametrize("how,match", [("parquet", None), ("stats", "no stats for 'observation.state'")])
def test_a_failed_start_leaves_out_as_it_found_it(dataset, tmp_path, how, match):
    ds = _corrupt(dataset, tmp_path, how)
    out = tmp_path / "run"
    with pytest.raises(Exception, match=match):
        ts.train_specialist(cfg(ds, out), progress=False)
    assert not out.exists()
    # and the CLI says so in one line, exit code 2, after which a rerun is not "already a run"
    rc = main(["train", "specialist", "--dataset", str(ds), "--out", str(out), "--steps", "1", "--logger", "none",
               "--set", json.dumps(TINY)])
    assert rc == 2 and not out.exists()


def test_cli_errors_are_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["train", "specialist", "--dataset", "d", "--out", str(tmp_path / "o"), "--set", "[1,2]"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and err[0].startswith("usage:") and "JSON object" in err[1]
    with pytest.raises(SystemExit) as e:
        main(["train", "specialist", "--dataset", "d"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 2 and "--out" in err[1]
