import json

import pytest

from robodual.cli.main import main
from robodual.data import LeRobotDataset


@pytest.mark.slow
def test_collect_train_eval_end_to_end(tmp_path, capsys):
    ds, run, ev = tmp_path / "ds", tmp_path / "run", tmp_path / "eval"
    assert main(["collect", "--env", "metaworld", "--tasks", "handle-press", "--episodes", "2",
                 "--image-size", "32", "--cameras", "topview", "--out", str(ds)]) == 0
    d = LeRobotDataset(ds)
    assert d.num_episodes == 2 and d.image_keys == ["observation.images.topview"]
    assert d.info["codebase_version"] == "v3.0"

    assert main(["train", "specialist", "--dataset", str(ds), "--preset", "cpu", "--steps", "3",
                 "--batch-size", "4", "--out", str(run), "--logger", "none",
                 "--set", '{"layers": 1, "width": 32, "heads": 2}']) == 0
    assert main(["eval", "--policy", str(run), "--env", "metaworld", "--tasks", "handle-press",
                 "--episodes", "1", "--max-steps", "5", "--out", str(ev)]) == 0
    info = json.loads((ev / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    assert set(info["per_task"]) == {"handle-press"}
    assert 0.0 <= info["per_task"]["handle-press"]["pc_success"] <= 100.0
    video = ev / info["per_task"]["handle-press"]["video_paths"][0]
    assert video.is_file() and video.stat().st_size > 0
    # evaluation defaults to seeds that collection did not use
    assert info["per_episode"][0]["seed"] not in d.read_extra("robodual_collection")["per_task"]["handle-press"]["seeds"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["collect", "--tasks", "fly-to-moon", "--episodes", "1", "--out", "X"], "fly-to-moon"),
        (["collect", "--env", "gazebo", "--tasks", "a", "--episodes", "1", "--out", "X"], "unknown env"),
        (["eval", "--policy", "MISSING", "--tasks", "handle-press", "--out", "X"], "neither a policy directory"),
        (["train", "specialist", "--dataset", "MISSING", "--out", "X", "--steps", "1"], "MISSING"),
    ],
)
def test_bad_input_is_one_clear_line(argv, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("robodual: error:") and message in err[0]


@pytest.mark.slow
def test_quickstart_fast_smoke(tmp_path):
    """The default quickstart is the dual pipeline: generalist, cache, dual specialist, dual eval."""
    out = tmp_path / "qs"
    assert main(["quickstart", "--fast", "--out", str(out)]) == 0
    summary = json.loads((out / "quickstart_summary.json").read_text())
    assert summary["policy_kind"] == "dual"
    assert set(summary["per_task_pc_success"]) == {"handle-press"}
    info = json.loads((out / "eval" / "eval_info.json").read_text())
    assert "runtime" in info  # evaluated through the dual runtime, which reports its timing
    assert (out / "cache" / "cache_info.json").is_file()
    tc = json.loads((out / "specialist" / "train_config.json").read_text())
    assert tc["generalist"] == str(out / "generalist") and tc["cache"] == str(out / "cache")
    assert set(summary["times_s"]) >= {"train_generalist_s", "cache_s", "train_specialist_s", "eval_s"}
    assert summary["plan"]["pretrained_generalist"] is None  # trained from scratch by default
    assert json.loads((out / "generalist" / "train_config.json").read_text()).get("init_from") is None
    assert main(["quickstart", "--fast", "--generalist", "tiny-mt50", "--out", str(out)]) == 2  # resumes its own only


@pytest.mark.slow
def test_quickstart_fine_tunes_a_pretrained_generalist_from_another_camera(tmp_path, dual, capsys):
    """--generalist: the pretrained generalist (here one trained on a 16 px camera "cam") is
    fine-tuned on the quickstart's topview 64 px data, then cached, conditioned on and evaluated."""
    out = tmp_path / "qs"
    assert main(["quickstart", "--fast", "--generalist", str(dual["generalist"]), "--out", str(out)]) == 0
    summary = json.loads((out / "quickstart_summary.json").read_text())
    assert summary["policy_kind"] == "dual" and summary["plan"]["pretrained_generalist"] == str(dual["generalist"])
    gtc = json.loads((out / "generalist" / "train_config.json").read_text())
    assert gtc["init_from"] == str(dual["generalist"])
    assert gtc["lr"] == 3e-4  # the C2 fine-tuning recipe, not the from-scratch rate
    tuned = json.loads(next((out / "generalist" / "checkpoints").glob("step-*/pretrained_model/config.json")).read_text())
    assert tuned["generalist"]["image_keys"] == ["observation.images.topview"]
    assert tuned["extra"]["camera_map"] == {"observation.images.topview": "observation.images.cam"}
    # the directory resumes the generalist it began with only: not another one, not one from scratch
    for other in (["--generalist", "tiny-mt50"], [], ["--generalist", "scratch"]):
        assert main(["quickstart", "--fast", *other, "--out", str(out)]) == 2
        assert f"holds a generalist fine-tuned from {dual['generalist']}" in capsys.readouterr().err


@pytest.mark.slow
def test_quickstart_specialist_only_fast_smoke(tmp_path, capsys):
    out = tmp_path / "qs"
    assert main(["quickstart", "--fast", "--specialist-only", "--out", str(out)]) == 0
    summary = json.loads((out / "quickstart_summary.json").read_text())
    assert summary["policy_kind"] == "specialist"
    assert not (out / "generalist").exists() and not (out / "cache").exists()
    tc = json.loads((out / "specialist" / "train_config.json").read_text())
    assert tc["generalist"] is None and tc["text_pooling"] == "tokens" and tc["overrides"] == {"guidance_scale": 1.0}
    # the same directory does not resume as the dual quickstart (it would evaluate this run as dual)
    assert main(["quickstart", "--fast", "--out", str(out)]) == 2
    assert "holds the specialist-only quickstart; run it with --specialist-only" in capsys.readouterr().err
    assert not (out / "generalist").exists()


@pytest.mark.slow
def test_generalist_train_eval_cache_bench(tmp_path, capsys):
    ds, run, ev, cache = tmp_path / "ds", tmp_path / "gen", tmp_path / "eval", tmp_path / "cache"
    assert main(["collect", "--tasks", "handle-press", "--episodes", "1", "--image-size", "32",
                 "--cameras", "topview", "--out", str(ds)]) == 0
    assert main(["train", "generalist", "--dataset", str(ds), "--backend", "tiny", "--steps", "2",
                 "--batch-size", "4", "--out", str(run), "--logger", "none",
                 "--set", '{"width": 32, "layers": 1, "heads": 2, "vision_layers": 1}']) == 0
    assert main(["eval", "--policy", str(run), "--tasks", "handle-press", "--episodes", "1",
                 "--max-steps", "3", "--replan-every", "1", "--out", str(ev)]) == 0
    assert json.loads((ev / "eval_info.json").read_text())["overall"]["n_episodes"] == 1
    capsys.readouterr()
    assert main(["cache", "generalist", "--generalist", str(run), "--dataset", str(ds), "--out", str(cache),
                 "--batch-size", "16"]) == 0
    from robodual.data.generalist_cache import GeneralistCache

    c = GeneralistCache(cache)
    assert c.complete and len(c) == LeRobotDataset(ds).num_frames and c.k_g == 8
    capsys.readouterr()
    assert main(["bench", "generalist", "--generalist", str(run), "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["backend"] == "tiny" and res["params"] > 0 and res["chunk_ms"] > 0
    # a generalist policy has no guidance to override
    assert main(["eval", "--policy", str(run), "--tasks", "handle-press", "--episodes", "1",
                 "--guidance-scale", "2", "--out", str(ev)]) == 2
    # the dual system on top: train from the cache, evaluate through both runtimes, bench it
    dual, dev = tmp_path / "dual", tmp_path / "dual_eval"
    assert main(["train", "specialist", "--dataset", str(ds), "--generalist", str(run), "--cache", str(cache),
                 "--steps", "2", "--batch-size", "4", "--out", str(dual), "--logger", "none",
                 "--set", '{"layers": 1, "width": 32, "heads": 2}']) == 0
    for mode in ("simulated", "sync"):
        capsys.readouterr()
        assert main(["eval", "--policy", str(dual), "--tasks", "handle-press", "--episodes", "1", "--max-steps", "4",
                     "--runtime", mode, "--out", str(dev / mode)]) == 0
        info = json.loads((dev / mode / "eval_info.json").read_text())
        assert info["runtime"]["mode"] == mode and info["runtime"]["ticks"] == 4
    # runtime flags on a policy without a generalist are refused
    assert main(["eval", "--policy", str(run), "--tasks", "handle-press", "--episodes", "1",
                 "--runtime", "sync", "--out", str(ev)]) == 2
    capsys.readouterr()
    assert main(["bench", "dual", "--generalist", str(run), "--seconds", "1", "--generalist-only-steps", "1",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["control_hz"] > 0 and res["generalist_only_hz"] > 0 and res["ticks"] > 0
    assert res["ratio"] == pytest.approx(res["control_hz"] / res["generalist_only_hz"], rel=0.05, abs=0.06)
    assert res["threads"] == {"generalist": 1, "specialist": 1, "alone": 2}
