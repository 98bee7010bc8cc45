"""`robodual experiment`: config validation, the hash-addressed plan, skipping and redoing steps,
the executors (in-process, local processes, submitit's local backend) and the report."""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path

import pytest
from experiment_fixtures import TINY_TOML, copy_experiment, tiny_experiment

from robodual.experiment import Plan, load_config, parse_config, run_experiment
from robodual.experiment.executor import InlineExecutor, LocalExecutor, StepFailed
from robodual.experiment.plan import DONE_MARKER, read_done
from robodual.experiment.report import write_report
from robodual.experiment.steps import subset_episodes


def _raw() -> dict:
    return tomllib.loads(TINY_TOML)


def _write(tmp_path: Path, raw: dict | None = None, text: str | None = None, name: str = "x.toml") -> Path:
    p = tmp_path / name
    if text is None:
        import yaml

        p = p.with_suffix(".yaml")
        text = yaml.safe_dump(raw)
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_experiment(tmp_path_factory)


# -- config ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("edit, message", [
    (lambda r: r["data"].update(sizes=[1, 5]), "data.sizes must be a non-empty list of integers in [1, episodes=2]"),
    (lambda r: r["data"].update(image_size=0), "data.image_size must be an integer > 0"),
    (lambda r: r["eval"].update(runtime="async"), "eval.runtime must be simulated or sync"),
    (lambda r: r["eval"].update(colour=1), "unknown setting(s) eval.colour"),
    (lambda r: r["bench"].update(generalist="big"), "bench.generalist must be timing or trained"),
    (lambda r: r["policy"][0].update(kind="vla"), "policy 'specialist': kind must be specialist, generalist or dual"),
    (lambda r: r["policy"][2].update(generalist="dual"), "policy 'dual': generalist must be the name of a generalist policy"),
    (lambda r: r["policy"][3].update(ablates="nope"), "policy 'dual-no-latents': ablates must be the name of another"),
    (lambda r: r["policy"][0]["train"].update(steps=0), "policy 'specialist': train config: steps must be an integer > 0"),
    (lambda r: r["policy"][0]["train"].update(dataset="x"), "policy 'specialist': train.dataset must be left out"),
    (lambda r: r["policy"][0]["train"].update(backend="tiny"), "unknown train setting(s) ['backend']"),
    (lambda r: r["policy"][1].update(guidance_scale=3.0), "policy 'generalist': guidance_scale must be absent"),
    (lambda r: r["policy"][3].update(sizes=[3]), "policy 'dual-no-latents': sizes must be a subset of data.sizes"),
    (lambda r: r.update(extra={}), "unknown section(s) ['extra']"),
    (lambda r: r["experiment"].update(num_envs=0), "experiment.num_envs must be an integer > 0"),
    (lambda r: r["policy"][1].update(pretrain={"steps": 2}, train={}), "policy 'generalist': pretrain must be absent without "
     "a [pretrain] section"),
    (lambda r: (r.update(pretrain={"tasks": ["reach"]}), r["policy"][0].update(pretrain={"steps": 2})),
     "policy 'specialist': pretrain must be absent for a specialist or dual policy"),
    (lambda r: r["policy"][0]["train"].update(init_from="x"), "policy 'specialist': train.init_from must be a shipped "
     "generalist's name"),
    (lambda r: (r.update(pretrain={"tasks": ["reach"]}), r["policy"][1].update(pretrain={"steps": 2}),
                r["policy"][1]["train"].update(init_from="x")), "train.init_from must be a shipped generalist's name"),
    (lambda r: (r.update(pretrain={"tasks": ["reach"]}), r["policy"][1].update(pretrain={"steps": 2})),
     "policy 'generalist': train config: chunk_size must be unset with init_from"),  # fine-tuning keeps the pretrained config
    (lambda r: r.update(pretrain={"tasks": [], "episodes": 1}), "pretrain.tasks must be a non-empty list"),
    (lambda r: r["policy"][0].update(timestep_spacing="first"), "policy 'specialist': timestep_spacing must be one of"),
    (lambda r: r["policy"][1].update(timestep_spacing="leading"), "policy 'generalist': timestep_spacing must be absent"),
    (lambda r: r["policy"][0].update(guidance_interval=[0.9, 0.1]), "policy 'specialist': guidance_interval must be "
     "two numbers low, high with 0 <= low <= high <= 1"),
    (lambda r: r["policy"][0].update(guidance_scale=-1), "policy 'specialist': guidance_scale must be a finite number >= 0"),
    (lambda r: r["policy"][1].update(guidance_interval=[0.9, 1.0]), "policy 'generalist': guidance_interval must be absent"),
    (lambda r: r["policy"][0].update(staleness_limit=4), "policy 'specialist': staleness_limit must be an integer > 0 "
     "ticks, for a dual policy"),
    (lambda r: r["policy"][0]["train"].update(latency_pairing="t"), "latency_pairing must be specialist or generalist"),
    (lambda r: r["policy"][0].update(evaluate=False), "policy 'specialist': evaluate must be true unless it is the "
     "generalist of a dual policy"),
    (lambda r: r["policy"][1].update(evaluate="no"), "policy 'generalist': evaluate must be true or false"),
    (lambda r: r["policy"][0]["train"].update(generalist_action_noise=0.2), "policy 'specialist': train config: "
     "generalist_action_noise must be 0 without a generalist"),
    (lambda r: r["policy"][2]["train"].update(generalist_action_noise=-1), "policy 'dual': train config: "
     "generalist_action_noise must be a finite number >= 0"),
    (lambda r: r["eval"].update(seed_start=1), "eval seeds 1-1 overlap the data collection seeds 0-1"),
    (lambda r: r["policy"][2]["train"].update(latency_max=0), "staleness_limit must be set for a dual policy trained "
     "with latency_max = 0"),
    (lambda r: r["policy"][2]["train"].update(text_pooling="mean"), "policy 'dual': train config: text_pooling must "
     "be tokens for a dual specialist"),  # caught when the config is read, not when its step runs
])
def test_bad_configs_are_refused_naming_the_field(edit, message):
    raw = _raw()
    edit(raw)
    with pytest.raises(ValueError) as e:
        parse_config(raw)
    assert message in str(e.value)


def test_a_dual_row_may_set_noise_on_the_generalist_actions():
    raw = _raw()
    raw["policy"][2]["train"]["generalist_action_noise"] = 0.35
    cfg = parse_config(raw)
    assert cfg.policies[2].train["generalist_action_noise"] == 0.35


def test_a_changed_default_changes_the_hash_of_every_step_it_affects_and_no_others(monkeypatch):
    """A step's hash covers the values in effect: a changed default of the specialist's model
    config (here its timestep spacing) gives every specialist training and everything downstream
    a new directory, and leaves the data, the generalists and their caches where they were."""
    import robodual.training.train_specialist as ts

    def hashes() -> dict[tuple[str, str], str]:
        return {(s.kind, s.title): s.hash for s in Plan(parse_config(_raw())).steps}

    before = hashes()
    built = ts.specialist_config

    def changed_default(*a, **kw):
        spec = built(*a, **kw)
        if spec.timestep_spacing == "trailing":
            return spec
        spec.timestep_spacing = "trailing"
        return spec

    monkeypatch.setattr(ts, "specialist_config", changed_default)
    after = hashes()
    assert before.keys() == after.keys()
    changed = {k for k in before if before[k] != after[k]}
    kinds = {k[0] for k in changed}
    assert kinds == {"train_specialist", "eval"}, changed
    assert all(k in changed for k in before if k[0] == "train_specialist")
    # generalist-only evaluations read no specialist: unchanged
    assert not any(k[0] == "eval" and k[1].startswith("eval generalist") for k in changed)
    monkeypatch.undo()
    # stating the value in effect is the same as leaving it unset; stating another is not
    raw = _raw()
    raw["policy"][0]["train"]["text_pooling"] = "mean"
    assert {(s.kind, s.title): s.hash for s in Plan(parse_config(raw)).steps} == before
    raw["policy"][0]["train"]["text_pooling"] = "tokens"
    assert {(s.kind, s.title): s.hash for s in Plan(parse_config(raw)).steps} != before


def test_a_trainer_field_added_at_its_neutral_value_keeps_every_hash():
    """first_step_weight arrived after results were stored: at 1 (what training computed before it
    existed) every hash is what it was, stated or not; any other value moves that generalist and
    what reads it."""
    def hashes(raw) -> dict[tuple[str, str], str]:
        return {(s.kind, s.title): s.hash for s in Plan(parse_config(raw)).steps}

    raw = _raw()
    before = hashes(raw)
    gen = next(p for p in raw["policy"] if p["kind"] == "generalist")
    gen["train"]["first_step_weight"] = 1.0
    assert hashes(raw) == before
    gen["train"]["first_step_weight"] = 8.0
    changed = {k for k, h in hashes(raw).items() if before.get(k) != h}
    assert {k[0] for k in changed} >= {"train_generalist"}
    assert not any(k[0] in ("collect", "subset") for k in changed)
    # a model-config field added later (the auxiliary state head): the same, off at 0
    gen["train"]["first_step_weight"] = 1.0
    own = dict(gen["train"].get("overrides", {}))
    gen["train"]["overrides"] = {**own, "aux_state_dim": 0, "aux_state_weight": 1.0}
    assert hashes(raw) == before
    gen["train"]["overrides"] = {**own, "aux_state_dim": 4}
    assert {k[0] for k, h in hashes(raw).items() if before.get(k) != h} >= {"train_generalist"}


def test_an_eval_default_changes_the_eval_hashes_only(monkeypatch):
    import robodual.evaluation.config as ec

    before = {(s.kind, s.title): s.hash for s in Plan(parse_config(_raw())).steps}
    orig = ec.EvalConfig.__init__

    def init(self, *a, **kw):
        orig(self, *a, **kw)
        self.control_hz = 10.0  # as if its default had changed

    monkeypatch.setattr(ec.EvalConfig, "__init__", init)
    after = {(s.kind, s.title): s.hash for s in Plan(parse_config(_raw())).steps}
    changed = {k[0] for k in before if before[k] != after[k]}
    assert changed == {"eval"}


def test_toml_and_yaml_give_the_same_plan(tmp_path):
    a = load_config(_write(tmp_path, text=TINY_TOML))
    b = load_config(_write(tmp_path, raw=_raw()))
    assert [s.hash for s in Plan(a).steps] == [s.hash for s in Plan(b).steps]


def test_only_keeps_what_the_named_policies_need_with_the_full_plans_directories(tmp_path, capsys):
    cfg = parse_config(_raw())
    full = {s.hash: s for s in Plan(cfg).steps}
    part = Plan(cfg).select(["dual-no-latents"])
    assert all(s.hash in full for s in part.steps)  # the same steps and directories, not new ones
    titles = [s.title for s in part.steps]
    # the dual ablation at its one size (2), its generalist trained there but not evaluated, and the data
    # (two evaluations: the clean scene and the smoke config's second scene)
    assert [s.kind for s in part.steps].count("eval") == 2 and "eval dual-no-latents @ 2 (train)" in titles
    assert "eval dual-no-latents @ 2 (train, distractors)" in titles
    assert any("train generalist generalist @ 2" in t for t in titles)
    assert not any("generalist @ 1" in t or t.startswith("eval generalist") or "specialist specialist" in t
                   for t in titles), titles
    assert {s.kind for s in part.steps} == {"collect", "subset", "train_generalist", "cache", "train_specialist", "eval"}
    assert [s.kind for s in part.steps].count("subset") == 1
    # every dependency of a kept step is kept, in an order where each follows its dependencies
    seen = set()
    for s in part.steps:
        assert all(d.hash in seen for d in s.deps.values()), s.title
        seen.add(s.hash)
    # NAME@SIZE: that policy's steps at one size, with the full plan's hashes
    one = Plan(cfg).select(["dual@1"])
    assert all(s.hash in full for s in one.steps)
    assert [s.title for s in one.steps if s.kind == "eval"] == ["eval dual @ 1 (train)"]
    assert not any("@ 2" in s.title for s in one.steps)
    assert {s.hash for s in Plan(cfg).select(["dual@1", "dual"]).steps} == {s.hash for s in Plan(cfg).select(["dual"]).steps}
    for bad in ("dual@3", "dual@x", "dual-no-latents@1"):
        with pytest.raises(ValueError, match="the size after '@' must be one of"):
            Plan(cfg).select([bad])
    with_gen = Plan(cfg).select(["dual", "generalist", "bench"])
    kinds = [s.kind for s in with_gen.steps]
    assert kinds.count("bench") == 1 and any(s.title.startswith("eval generalist") for s in with_gen.steps)
    for bad, msg in ((["dual", "nope"], "unknown: nope"), ([], "none given"), ([" "], "none given")):
        with pytest.raises(ValueError, match=msg) as e:
            Plan(cfg).select(bad)
        assert "valid: specialist, generalist, dual, dual-no-latents, bench" in str(e.value)
    # the CLI refuses a wrong name in one line before anything is written
    from robodual.cli.main import main

    out = tmp_path / "out"
    assert main(["experiment", "run", str(_write(tmp_path, text=TINY_TOML, name="x.toml")), "--out", str(out),
                 "--only", "dual,duel"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown: duel" in err[0] and not (out / "steps").exists()


def test_the_cli_reports_a_bad_config_in_one_line(tmp_path, capsys):
    from robodual.cli.main import main

    raw = _raw()
    raw["data"]["tasks"] = ["no-such-task"]
    out = tmp_path / "out"
    assert main(["experiment", "run", str(_write(tmp_path, raw=raw)), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("robodual: error:") and "no-such-task" in err[0]
    assert not (out / "steps").exists()  # nothing was written
    assert main(["experiment", "report", str(tmp_path / "nothing")]) == 2


# -- the plan --------------------------------------------------------------------------------------
def test_the_plan_shares_steps_and_hashes_only_inputs():
    cfg = parse_config(_raw())
    plan = Plan(cfg)
    kinds = [s.kind for s in plan.steps]
    assert kinds.count("collect") == 1 and kinds.count("subset") == 2 and kinds.count("train_generalist") == 2
    assert kinds.count("cache") == 2  # one per generalist and size, shared by both dual policies
    # 3 policies at 2 sizes + the ablation at 1; heldout at the largest size, not for the ablation: 7 + 3;
    # the second scene (distractors) at the largest size for every evaluated policy: + 4
    assert kinds.count("train_specialist") == 5 and kinds.count("eval") == 14 and kinds.count("bench") == 1
    for s in plan.steps:  # dependencies come first
        assert all(plan.steps.index(d) < plan.steps.index(s) for d in s.deps.values())
    # execution settings are not inputs; a budget is, and only for its policy's steps
    raw = _raw()
    raw["experiment"].update(threads=2, device="cuda")
    assert [s.hash for s in Plan(parse_config(raw)).steps] == [s.hash for s in plan.steps]
    raw["policy"][0]["train"]["steps"] = 3
    changed = {s.title for s, t in zip(plan.steps, Plan(parse_config(raw)).steps) if s.hash != t.hash}
    assert changed == {"train specialist specialist @ 1", "train specialist specialist @ 2",
                       "eval specialist @ 1 (train)", "eval specialist @ 2 (train)", "eval specialist @ 2 (heldout)",
                       "eval specialist @ 2 (train, distractors)"}
    # a guidance-only variant shares its training with the policy it varies
    raw = _raw()
    raw["policy"].append({**raw["policy"][2], "name": "dual-g1", "ablates": "dual", "guidance_scale": 1.0, "sizes": [2]})
    plan2 = Plan(parse_config(raw))
    assert len([s for s in plan2.steps if s.kind == "train_specialist"]) == 5
    assert len([s for s in plan2.steps if s.kind == "eval"]) == 14 + 2  # its clean and its distractors scene
    # so do evaluation-time spacing and staleness variants; setting them changes only their evaluation
    raw["policy"].append({**raw["policy"][2], "name": "dual-leading", "ablates": "dual", "timestep_spacing": "leading",
                          "staleness_limit": 7, "guidance_interval": [0.9, 1], "sizes": [2]})
    plan3 = Plan(parse_config(raw))
    assert len([s for s in plan3.steps if s.kind == "train_specialist"]) == 5
    evals = {s.title: s for s in plan3.steps if s.kind == "eval"}
    assert len(evals) == 14 + 4
    lead = evals["eval dual-leading @ 2 (train)"]
    assert lead.params["timestep_spacing"] == "leading" and lead.params["staleness_limit"] == 7
    assert lead.params["guidance_interval"] == [0.9, 1.0]
    assert lead.deps["policy"].hash == evals["eval dual @ 2 (train)"].deps["policy"].hash
    assert not {"timestep_spacing", "guidance_interval"} & set(evals["eval dual @ 2 (train)"].params)  # unchanged hashes elsewhere
    # a generalist trained only for its dual policies: its evaluations go, the rest stays as it was
    raw["policy"][1]["evaluate"] = False
    plan4 = Plan(parse_config(raw))
    assert [s.hash for s in plan4.steps] == [s.hash for s in plan3.steps if not s.title.startswith("eval generalist")]
    assert len(plan4.steps) < len(plan3.steps)


def test_subsets_are_nested_and_fixed_by_the_seed():
    class FakeDataset:  # the two attributes and the one method subset_episodes reads
        tasks = ["a", "b"]
        episodes = [{"episode_index": i} for i in range(12)]

        def episode_frames(self, i, keys):
            return {"task_index": [i % 2]}

    ds = FakeDataset()
    small, big = subset_episodes(ds, 2, 0), subset_episodes(ds, 5, 0)
    assert len(small) == 4 and len(big) == 10 and set(small) <= set(big)
    assert subset_episodes(ds, 5, 0) == big and subset_episodes(ds, 5, 1) != big
    with pytest.raises(ValueError, match="fewer than 7"):
        subset_episodes(ds, 7, 0)


# -- running ---------------------------------------------------------------------------------------
@pytest.mark.slow
def test_the_tiny_experiment_runs_end_to_end(tiny):
    cfg_path, root, res = tiny
    plan = Plan(load_config(cfg_path))
    assert len(res["ran"]) == len(plan.steps) and not res["skipped"]
    for s in plan.steps:
        done = read_done(s.directory(root))
        assert done is not None and done["hash"] == s.hash and done["elapsed_s"] > 0
    results = json.loads((root / "results.json").read_text())
    rows = [r for r in results["success"] if r["task"] == "handle-press"]
    assert {(r["policy"], r["size"], r["instructions"]) for r in rows} >= {
        ("specialist", 1, "train"), ("dual", 2, "heldout"), ("dual-no-latents", 2, "train")}
    assert all(r["n"] == 1 and 0 <= r["ci95"][0] <= r["pc_success"] <= r["ci95"][1] <= 100 for r in rows)
    # the report's success numbers are the evaluation's own
    info = json.loads(next((root / "steps").glob("eval-*/eval/eval_info.json")).read_text())
    assert info["per_task"]["handle-press"]["n_episodes"] == 1
    # evaluations ran with the experiment's num_envs (how a step runs: not in its hash)
    evals = [read_done(s.directory(root)) for s in plan.steps if s.kind == "eval"]
    assert evals and all(d["num_envs"] == 2 for d in evals)
    assert info["num_envs"] == 2 and info["inference"] == "auto"
    assert results["bench"]["tick_ms_per_tick"] and results["claims"]["C3"]["measured"]
    assert set(results["claims"]) == {"C1", "C2", "C3", "C4"} and results["claims"]["C4"]["ablations"]
    # every ablation is paired with its base on the same episodes (tasks x seeds)
    n_episodes = sum(r["n"] for r in results["success"] if r["task"] != "overall"
                     and (r["policy"], r["size"], r["instructions"]) == ("dual", 2, "train"))
    assert all(a["paired"]["n"] == n_episodes > 0 for a in results["claims"]["C4"]["ablations"])
    assert results["cpu_time_s"] > 0 and results["machine"]["torch"]
    videos = [r["video"] for r in rows if r["video"]]
    assert len(videos) == 4 and all((root / v).is_file() for v in videos)  # largest size, train set only


@pytest.mark.slow
def test_a_rerun_skips_every_step(tiny, tmp_path):
    cfg_path, root, _ = tiny
    root = copy_experiment(root, tmp_path / "exp")
    res = run_experiment(load_config(cfg_path), root, InlineExecutor(), progress=False, report=False)
    assert res["ran"] == [] and len(res["skipped"]) == len(Plan(load_config(cfg_path)).steps)


@pytest.mark.slow
def test_a_run_limited_by_only_still_reports_every_finished_step_of_the_config(tiny, tmp_path):
    import json

    cfg_path, root, _ = tiny
    root = copy_experiment(root, tmp_path / "exp")
    cfg = load_config(cfg_path)
    res = run_experiment(cfg, root, InlineExecutor(), progress=False, report=False, only=["specialist"])
    assert res["ran"] == [] and 0 < len(res["skipped"]) < len(Plan(cfg).steps)  # only its own steps were looked at
    plan = json.loads((root / "plan.json").read_text())
    assert plan["only"] == ["specialist"] and len(plan["steps"]) == len(Plan(cfg).steps)
    page = write_report(root).read_text()
    assert "The last run was limited to specialist (--only)" in page and "<th>dual-no-latents</th>" in page


@pytest.mark.slow
def test_a_changed_budget_reruns_only_that_policys_steps(tiny, tmp_path):
    _, root, _ = tiny
    root = copy_experiment(root, tmp_path / "exp")
    raw = _raw()
    raw["policy"][3]["train"]["steps"] = 3
    cfg = parse_config(raw)
    res = run_experiment(cfg, root, InlineExecutor(), progress=False, report=False)
    titles = sorted(s.title for s in Plan(cfg).steps if s.name in res["ran"])
    assert titles == ["eval dual-no-latents @ 2 (train)", "eval dual-no-latents @ 2 (train, distractors)",
                      "train dual dual-no-latents @ 2"]
    train = next(s for s in Plan(cfg).steps if s.title == "train dual dual-no-latents @ 2")
    summary = json.loads((train.directory(root) / "run" / "train_summary.json").read_text())
    assert summary["steps"] == 3


@pytest.mark.slow
def test_a_killed_step_is_redone_and_its_dependents_kept(tiny, tmp_path):
    cfg_path, root, _ = tiny
    root = copy_experiment(root, tmp_path / "exp")
    plan = Plan(load_config(cfg_path))
    killed = next(s for s in plan.steps if s.title == "train specialist specialist @ 2")
    (killed.directory(root) / DONE_MARKER).unlink()  # as a kill before the marker leaves it
    ev = next(s for s in plan.steps if s.title == "eval specialist @ 2 (train)")
    shutil_rmtree(ev.directory(root) / "eval")
    (ev.directory(root) / DONE_MARKER).unlink()
    res = run_experiment(load_config(cfg_path), root, InlineExecutor(), progress=False, report=False, results=None)
    assert sorted(res["ran"]) == sorted([killed.name, ev.name])
    assert read_done(killed.directory(root)) and (ev.directory(root) / "eval" / "eval_info.json").is_file()


@pytest.mark.slow
def test_the_result_store_holds_every_result_and_a_fresh_directory_reruns_nothing(tiny, tmp_path, capsys):
    from robodual.cli.main import main
    from robodual.experiment.store import ResultStore, default_store

    cfg_path, root, _ = tiny
    cfg = load_config(cfg_path)
    plan = Plan(cfg)
    store = ResultStore(default_store(cfg.source))
    entries = store.entries()
    results = [s for s in plan.steps if s.kind in ("eval", "bench")]
    assert sorted(entries) == sorted(s.name for s in results)
    files = {p.name for p in store.root.rglob("*") if p.is_file()}
    assert files == {"result.json", "eval_info.json", "bench.json"}  # no checkpoints, no videos
    ev = next(s for s in results if s.title == "eval dual @ 2 (train)")
    e = entries[ev.name]
    assert e["hash"] == ev.hash and e["resolved"]["eval"]["episodes"] == 1
    assert any(name.startswith("train_specialist-") for name in e["training"])  # the summaries it read
    # a fresh directory on "another machine": every result restored, no step run, not even training
    fresh = tmp_path / "fresh"
    res = run_experiment(cfg, fresh, InlineExecutor(), progress=False, report=False)
    assert res["ran"] == [] and sorted(res["restored"]) == sorted(s.name for s in results)
    assert not any((s.directory(fresh) / "run").exists() for s in plan.steps if s.kind.startswith("train"))
    # and the report rebuilt from the store alone shows the measured numbers
    other = tmp_path / "report-only"
    assert main(["experiment", "report", str(other), "--config", str(cfg_path)]) == 0
    a, b = json.loads((root / "results.json").read_text()), json.loads((other / "results.json").read_text())
    key = lambda r: (r["policy"], r["size"], r["instructions"], r["task"])  # noqa: E731
    assert sorted((key(r), r["successes"], r["n"]) for r in a["success"]) == \
        sorted((key(r), r["successes"], r["n"]) for r in b["success"])
    assert b["missing_steps"] == [] and len(b["restored_steps"]) == len(results)
    page = (other / "report.html").read_text()
    assert "come from the committed result store" in page
    assert cfg.eval.videos  # recorded in the run, kept out of the store: the page says why they are missing
    assert "results restored from the committed result store carry none" in page


@pytest.mark.slow
def test_a_stale_stored_result_is_reported_and_rerun_never_reused(tiny, tmp_path):
    from robodual.experiment.store import RESULT, ResultStore

    cfg_path, root, _ = tiny
    cfg = load_config(cfg_path)
    plan = Plan(cfg)
    store = ResultStore(tmp_path / "store")
    import shutil as _sh

    from robodual.experiment.store import default_store

    _sh.copytree(default_store(cfg.source), store.root)
    ev = next(s for s in plan.steps if s.title == "eval specialist @ 2 (train)")
    entry = json.loads((store.root / ev.name / RESULT).read_text())
    entry["resolved"]["eval"]["max_steps"] = 400  # edited by hand: its values no longer give its hash
    (store.root / ev.name / RESULT).write_text(json.dumps(entry))
    stale = store.stale(plan)
    assert [s["dir"] for s in stale] == [ev.name] and "no longer give its hash" in stale[0]["reason"]
    fresh = tmp_path / "fresh"
    res = run_experiment(cfg, fresh, InlineExecutor(), progress=False, report=True, results=store.root)
    assert ev.name in res["ran"] and ev.name not in res["restored"]  # rerun, with the training it reads
    assert any(n.startswith("train_specialist-") for n in res["ran"])
    assert not any(n.startswith("train_generalist-") for n in res["ran"])  # only what the stale one needs
    assert store.stale(plan) == []  # the rerun replaced it
    # a changed config: the old results of that policy are stale, and storing the new one removes them
    raw = _raw()
    raw["eval"]["max_steps"] = 3
    changed = Plan(parse_config(raw))
    assert len(store.stale(changed)) == sum(1 for s in plan.steps if s.kind == "eval")


@pytest.mark.slow
def test_results_finished_without_the_store_are_stored_by_the_next_run(tiny, tmp_path):
    """An evaluation finished in the directory but missing from the store (run with --no-results,
    or by another config sharing the directory) is stored by the next run, which runs nothing."""
    from robodual.experiment.store import ResultStore

    cfg_path, root, _ = tiny
    root = copy_experiment(root, tmp_path / "exp")
    cfg = load_config(cfg_path)
    store = ResultStore(tmp_path / "empty-store")
    res = run_experiment(cfg, root, InlineExecutor(), progress=False, report=False, results=store.root)
    assert res["ran"] == [] and res["restored"] == []
    evals = sorted(s.name for s in Plan(cfg).steps if s.kind in ("eval", "bench"))
    assert sorted(store.entries()) == evals and store.stale(Plan(cfg)) == []


def shutil_rmtree(p: Path) -> None:
    import shutil

    shutil.rmtree(p)


@pytest.mark.slow
def test_the_local_executor_runs_steps_in_processes_and_reports_failures(tiny, tmp_path):
    cfg_path, root, _ = tiny
    root = copy_experiment(root, tmp_path / "exp")
    plan = Plan(load_config(cfg_path))
    sub = next(s for s in plan.steps if s.kind == "subset" and s.params["episodes"] == 1)
    ev = next(s for s in plan.steps if s.title == "eval specialist @ 1 (train)")
    chain = [sub, ev.deps["policy"], ev]  # the subset is run because the evaluation needs it

    def undo():
        for s in chain:
            (s.directory(root) / DONE_MARKER).unlink()

    undo()
    res = run_experiment(load_config(cfg_path), root, LocalExecutor(), progress=False, report=False, results=None)
    assert res["ran"] == [s.name for s in chain] and (sub.directory(root) / "log.txt").is_file()
    # a step that fails: its error line comes back, the marker stays absent
    undo()
    spec = json.loads((sub.directory(root) / "step.json").read_text())
    spec["params"]["episodes"] = 5
    (sub.directory(root) / "step.json").write_text(json.dumps(spec))
    with pytest.raises(StepFailed, match="fewer than 5"):
        run_experiment(load_config(cfg_path), root, LocalExecutor(), progress=False, report=False, results=None)
    assert read_done(sub.directory(root)) is None


@pytest.mark.slow
def test_the_local_executor_passes_num_envs_to_an_evaluation(tiny, tmp_path):
    cfg_path, root, _ = tiny
    root = copy_experiment(root, tmp_path / "exp")
    plan = Plan(load_config(cfg_path))
    ev = next(s for s in plan.steps if s.kind == "eval")
    (ev.directory(root) / DONE_MARKER).unlink()
    res = run_experiment(load_config(cfg_path), root, LocalExecutor(), progress=False, report=False, num_envs=3,
                         results=None)
    assert res["ran"] == [ev.name] and read_done(ev.directory(root))["num_envs"] == 3
    assert json.loads((ev.directory(root) / "eval" / "eval_info.json").read_text())["num_envs"] == 3


@pytest.mark.slow
def test_the_submitit_executor_runs_a_step_on_its_local_backend(tiny, tmp_path):
    pytest.importorskip("submitit")
    from robodual.experiment.executor_submitit import SubmititExecutor

    cfg_path, root, _ = tiny
    root = copy_experiment(root, tmp_path / "exp")
    plan = Plan(load_config(cfg_path))
    ev = next(s for s in plan.steps if s.title == "eval specialist @ 1 (train)")
    (ev.directory(root) / DONE_MARKER).unlink()
    ex = SubmititExecutor(tmp_path / "submitit", cluster="local", timeout_min=5)
    res = run_experiment(load_config(cfg_path), root, ex, progress=False, report=False, results=None)
    assert res["ran"] == [ev.name] and read_done(ev.directory(root))["kind"] == "eval"
    assert list((tmp_path / "submitit").iterdir())  # submitit's job files


@pytest.mark.slow
def test_the_report_of_another_config_over_a_shared_directory(tiny, tmp_path):
    """`experiment report DIR --config FILE`: that config's plan over DIR's steps, its unrun steps
    reported as missing (DIR is a copy here that links the tiny experiment's steps)."""
    from robodual.cli.main import main

    cfg_path, root, _ = tiny
    raw = _raw()
    raw["policy"].append({**raw["policy"][2], "name": "dual-g5", "ablates": "dual", "guidance_scale": 5.0,
                          "sizes": [2]})
    other = tmp_path / "shared"
    other.mkdir()
    (other / "steps").symlink_to(root / "steps")
    assert main(["experiment", "report", str(other), "--config", str(_write(tmp_path, raw=raw))]) == 0
    results = json.loads((other / "results.json").read_text())
    assert "dual-g5" in [p["name"] for p in results["config"]["policies"]]
    page = (other / "report.html").read_text()
    assert "2 step(s) have not finished" in page and page.count('<video class="ep"') == 4
    # no steps and no stored results (a config elsewhere has its own, empty, store)
    assert main(["experiment", "report", str(tmp_path / "none"), "--config", str(_write(tmp_path, raw=_raw()))]) == 2


@pytest.mark.slow
def test_the_report_is_self_contained(tiny):
    _, root, _ = tiny
    page = write_report(root).read_text()
    for heading in ("Claims", "Success per policy and task", "Data efficiency", "Ablations", "Paraphrase robustness",
                    "Control rate and latency", "First episodes", "Configuration", "Machine and cost"):
        assert f"<h2>{heading}</h2>" in page
    assert "http://" not in page and "https://" not in page and "<script" not in page
    assert page.count("data:image/png;base64,") >= 3 and page.count('<video class="ep"') == 4
    assert page.count("data:video/mp4;base64,") == 4
    # paraphrase robustness pairs each policy's training-instruction episodes with its held-out ones
    robust = page[page.index("<h2>Paraphrase robustness</h2>"):page.index("<h2>Control rate")]
    assert "<th>train / heldout</th>" in robust
    scenes = page[page.index("<h2>Scene variations</h2>"):page.index("<h2>Control rate")]
    assert "<th>clean / distractors</th>" in scenes
    assert re.search(r"<tr><th>dual</th>.*?<td>\d+ / \d+, p = [0-9.e-]+</td></tr>", scenes)
    assert re.search(r"<tr><th>specialist</th>.*?<td>\d+ / \d+, p = [0-9.e-]+</td></tr>", robust)


def test_episode_videos_shrink_so_a_row_of_many_tasks_fits_the_page():
    from robodual.experiment.report import NAME_COLUMN, PAGE_WIDTH, _video, video_width

    assert video_width(1) == video_width(2) == 256  # the evaluation's own size where it fits
    for n in (4, 6, 8):
        w = video_width(n)
        assert w < 256 and NAME_COLUMN + n * (w + 18) <= PAGE_WIDTH, n  # 18: a cell's padding and borders
    assert video_width(12) == video_width(50) == 96  # a floor: beyond it the table scrolls in its own box
    assert 'style="width:109px"' in _video("AAAA", "dual drawer-open", video_width(8))


def _claims_of(rates: dict[tuple[str, int], tuple[float, float, float]], bench_ratio: float = 5.0) -> dict:
    from robodual.experiment.results import claims

    kinds = {"spec": "specialist", "gen": "generalist", "dual": "dual", "dual-noact": "dual", "dual-g3": "dual",
             "dual-nolat": "dual"}
    overrides = {"dual-noact": {"use_generalist_actions": False}, "dual-nolat": {"use_latents": False}}
    policies = [{"name": n, "kind": k, "ablates": "dual" if n.startswith("dual-") else None, "label": n,
                 "train": {"overrides": overrides.get(n, {})}} for n, k in kinds.items()]
    success = [{"policy": p, "size": n, "task": "overall", "instructions": "train", "pc_success": pc,
                "ci95": [lo, hi]} for (p, n), (pc, lo, hi) in rates.items()]
    res = {"sizes": sorted({n for _, n in rates}), "config": {"policies": policies}, "success": success,
           "instructions": ["train"], "bench": {"control_hz": 20.0, "generalist_only_hz": 20.0 / bench_ratio,
                                                "ratio": bench_ratio}}
    return claims(res)


def test_claim_verdicts_say_within_noise_when_intervals_overlap():
    sep = {("spec", 30): (50, 40, 60), ("gen", 30): (20, 12, 30), ("dual", 30): (85, 76, 91),
           ("dual-noact", 30): (60, 50, 70), ("spec", 3): (10, 5, 19), ("gen", 3): (5, 2, 12),
           ("dual", 3): (70, 59, 79), ("dual-noact", 3): (60, 50, 70)}
    c = _claims_of(sep)
    assert [c[k]["verdict"] for k in ("C1", "C2", "C3", "C4")] == ["holds", "holds", "holds", "holds"]
    close = {**sep, ("dual", 30): (55, 44, 65), ("dual", 3): (15, 8, 25)}
    c = _claims_of(close, bench_ratio=2.0)
    assert c["C1"]["verdict"] == "within noise"      # dual ahead, intervals overlap specialist-only
    assert c["C2"]["verdict"] == "within noise"
    assert c["C3"]["verdict"] == "does not hold"     # a measured rate below the paper's 3.8x
    assert c["C4"]["verdict"] == "within noise"      # the ablation beats dual, within noise
    worse = {**sep, ("dual", 30): (20, 12, 30), ("dual-noact", 30): (60, 50, 70)}
    c = _claims_of(worse)
    assert c["C1"]["verdict"] == "does not hold"     # specialist-only measurably better
    assert c["C4"]["verdict"] == "does not hold"     # an ablation measurably better than dual



def test_paired_mcnemar_matches_episodes_by_task_and_seed():
    """Two policies on the same 20 episodes: 7 only the first solved, 1 only the second, the rest
    agree. The exact two-sided binomial p of 7 vs 1 is 0.0703; episodes the other policy did not
    run are left out, and a policy without per-episode outcomes gets no test."""
    from robodual.experiment.results import paired

    seeds = range(100000, 100020)
    a = [["t", s, i < 12] for i, s in enumerate(seeds)]                 # solves 0-11
    b = [["t", s, 7 <= i < 12 or i == 19] for i, s in enumerate(seeds)]  # solves 7-11 and 19
    b.append(["u", 5, True])                                              # an episode a never ran
    res = {"instructions": ["train"], "episodes": [
        {"policy": "a", "size": 30, "instructions": "train", "outcomes": a},
        {"policy": "b", "size": 30, "instructions": "train", "outcomes": b}]}
    t = paired(res, "a", "b", 30)
    assert (t["n"], t["only_a"], t["only_b"]) == (20, 7, 1)
    assert t["p_value"] == pytest.approx(0.0703, abs=1e-4)
    assert paired(res, "b", "a", 30)["only_a"] == 1
    assert paired(res, "a", "c", 30) is None and paired(res, "a", "b", 10) is None
    same = {**res, "episodes": [res["episodes"][0], {**res["episodes"][0], "policy": "b"}]}
    assert paired(same, "a", "b", 30)["p_value"] == 1.0  # no discordant episode
    # one policy, two instruction sets (training instructions against held-out paraphrases)
    both = {"instructions": ["train", "heldout"], "episodes": [
        {"policy": "a", "size": 30, "instructions": "train", "outcomes": a},
        {"policy": "a", "size": 30, "instructions": "heldout", "outcomes": b}]}
    t = paired(both, "a", "a", 30, "train", "heldout")
    assert (t["n"], t["only_a"], t["only_b"]) == (20, 7, 1)
    assert paired(both, "a", "a", 30)["only_a"] == 0  # without instructions_b: train against itself
    assert paired(both, "a", "a", 30, "train", "phrasings") is None


def test_c4_counts_only_the_ablations_of_a_conditioning_source():
    """A guidance-scale variant is listed with the ablations but is no conditioning source; the
    claim needs every source's drop positive and the discretized actions' the largest."""
    base = {("spec", 30): (50, 40, 60), ("gen", 30): (20, 12, 30), ("dual", 30): (85, 76, 91),
            ("dual-noact", 30): (50, 40, 60), ("dual-nolat", 30): (60, 50, 70), ("dual-g3", 30): (20, 12, 30)}
    c4 = _claims_of(base)["C4"]
    assert {r["policy"]: r["source"] for r in c4["ablations"]} == {
        "dual-noact": "discretized actions", "dual-g3": None, "dual-nolat": "latents"}
    assert c4["largest_drop"] == "dual-noact" and c4["actions_most"] is True  # not dual-g3's larger drop
    assert c4["verdict"] == "holds"
    c4 = _claims_of({**base, ("dual-noact", 30): (65, 55, 74), ("dual-nolat", 30): (40, 30, 50)})["C4"]
    assert c4["largest_drop"] == "dual-nolat" and c4["actions_most"] is False and c4["verdict"] == "does not hold"
    without = {k: v for k, v in base.items() if k[0] not in ("dual-noact", "dual-nolat")}
    c4 = _claims_of(without)["C4"]
    assert not c4["measured"] and [r["policy"] for r in c4["ablations"]] == ["dual-g3"]


@pytest.mark.parametrize("path", sorted((Path(__file__).parent.parent / "experiments").glob("*.toml")),
                         ids=lambda p: p.stem)
def test_every_shipped_experiment_config_parses_and_plans(path):
    from robodual.experiment.config import load_config
    from robodual.experiment.plan import Plan

    plan = Plan(load_config(path))
    kinds = {s.kind for s in plan.steps}
    assert {"collect", "subset", "eval"} <= kinds
    assert len({s.hash for s in plan.steps}) == len(plan.steps)  # no two steps share a directory


def test_opposite_runs_only_with_the_paraphrase_sets_and_is_reported(tmp_path):
    from robodual.experiment.report import _opposite_html

    raw = tomllib.loads(TINY_TOML)
    raw["data"]["tasks"] = ["drawer-open", "handle-press"]
    raw["eval"]["instructions"] = ["train", "heldout"]
    raw["eval"]["opposite"] = True
    raw["eval"]["scenes"] = ["clean"]  # the opposite-task runs use the clean scene
    plan = Plan(parse_config(raw))
    evals = [s for s in plan.steps if s.kind == "eval"]
    assert {s.params["instructions"]: s.params.get("opposite", False) for s in evals} == {"train": False, "heldout": True}
    base = dict(raw["eval"], opposite=False)
    plain = Plan(parse_config({**raw, "eval": base}))
    same = {s.hash for s in plain.steps if s.kind == "eval" and s.params["instructions"] == "train"}
    assert same == {s.hash for s in evals if s.params["instructions"] == "train"}  # other hashes unchanged
    for bad in ({"instructions": ["train"]}, {"tasks": ["handle-press"]}):
        r = tomllib.loads(TINY_TOML)
        r["eval"].update(opposite=True, instructions=bad.get("instructions", ["train", "heldout"]))
        r["data"]["tasks"] = bad.get("tasks", r["data"]["tasks"])
        with pytest.raises(ValueError, match="eval.opposite"):
            parse_config(r)
    rows = [{"policy": "spec", "size": 2, "instructions": "heldout", "scene": sc, "instructed_task": "x",
             "n": 4, "opposite": k, "pc_opposite": 25.0 * k, "ci95": [0.0, 60.0]} for sc, k in
            (("drawer-close", 1), ("overall", 1))]
    page = _opposite_html({"opposite": rows})
    assert "drawer-close scene" in page and "25.0%" in page and "1/4" in page
    assert _opposite_html({"opposite": []}) == ""


def _pretrain_raw() -> dict:
    """The smoke data with a generalist pretrained on two other tasks: one fine-tuned on the
    target data, one used as pretrained (the same pretraining run), and a dual on the first."""
    raw = tomllib.loads(TINY_TOML)
    raw["data"]["sizes"] = [1]
    raw["eval"]["instructions"] = ["train"]
    raw["bench"] = {"enabled": False}
    raw["pretrain"] = {"tasks": ["button-press-topdown", "handle-press"], "episodes": 1}
    gen = raw["policy"][1]
    pretrain = dict(gen["train"])
    finetune = {k: v for k, v in gen["train"].items() if k not in ("chunk_size", "overrides")}
    raw["policy"] = [
        {"name": "broad", "kind": "generalist", "pretrain": pretrain, "train": finetune},
        {"name": "broad-frozen", "kind": "generalist", "pretrain": pretrain},
        {**raw["policy"][2], "generalist": "broad"},
    ]
    return raw


def test_a_pretrained_generalist_is_planned_once_and_fine_tuned_per_size():
    plan = Plan(parse_config(_pretrain_raw()))
    collects = [s for s in plan.steps if s.kind == "collect"]
    assert len(collects) == 2 and {tuple(c.params["tasks"]) for c in collects} >= {
        ("button-press-topdown", "handle-press")}
    gens = [s for s in plan.steps if s.kind == "train_generalist"]
    pre = [s for s in gens if "init" not in s.deps]
    tuned = [s for s in gens if "init" in s.deps]
    assert len(pre) == 1 and len(tuned) == 1  # both generalists share one pretraining run
    assert pre[0].deps["data"].params["tasks"] == ["button-press-topdown", "handle-press"]
    assert tuned[0].deps["init"] is pre[0] and tuned[0].deps["data"].kind == "subset"
    dual = next(s for s in plan.steps if s.kind == "train_specialist")
    assert dual.deps["generalist"] is tuned[0]
    frozen_eval = next(s for s in plan.steps if s.kind == "eval" and s.labels[0]["policy"] == "broad-frozen")
    assert frozen_eval.deps["policy"] is pre[0]


@pytest.mark.slow
def test_a_pretrained_generalist_is_fine_tuned_from_its_weights(tmp_path):
    from robodual.policies.generalist_policy import GeneralistPolicy

    raw = _pretrain_raw()
    raw["policy"] = raw["policy"][:1]
    cfg = parse_config(raw)
    root = tmp_path / "out"
    run_experiment(cfg, root, InlineExecutor(), progress=False, report=False)
    plan = Plan(cfg)
    pre = next(s for s in plan.steps if s.kind == "train_generalist" and "init" not in s.deps)
    tuned = next(s for s in plan.steps if s.kind == "train_generalist" and "init" in s.deps)
    policy = GeneralistPolicy.from_pretrained(tuned.directory(root) / "run")
    assert policy.extra["init_from"].startswith(str(pre.directory(root)))
    base = GeneralistPolicy.from_pretrained(pre.directory(root) / "run")
    assert policy.config.to_dict() == base.config.to_dict()
    assert all(read_done(s.directory(root)) is not None for s in plan.steps)


def test_a_rows_own_cameras_are_the_sensors_its_hash_resolves():
    """A row that trains on some of the recorded cameras (the added-sensor ablation records two)
    hashes the model its trainer builds: its own cameras' sensors, not every recorded one."""
    from robodual.experiment.plan import resolved_training
    from robodual.training.config import SpecialistTrainConfig

    def sensors(cams):
        tc = SpecialistTrainConfig(dataset="d", out="o", preset="cpu", cameras=cams)
        return [s["name"] for s in resolved_training(tc, ["topview", "gripperPOV"], 64)["model"]["sensors"]]

    assert sensors(["topview"]) == ["observation.images.topview"]
    assert sensors(None) == ["observation.images.topview", "observation.images.gripperPOV"]


def test_a_killed_runner_cancels_its_running_step(tmp_path):
    """SIGTERM (`kill` of the runner) stops the run as Ctrl-C does: the running step's job is
    cancelled, not left training on in its own process, and the handler is put back."""
    import os
    import signal

    from robodual.experiment.runner import run_plan

    cancelled = []

    class Job:
        def done(self):
            os.kill(os.getpid(), signal.SIGTERM)  # the runner is killed while the step runs
            return False

        def result(self):
            raise AssertionError("never finishes")

        def cancel(self):
            cancelled.append(True)

    class Executor:
        max_parallel = 1

        def submit(self, step_dir, device, threads, *, num_envs=1):
            return Job()

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        run_plan(Plan(parse_config(_raw())), tmp_path / "exp", Executor(), progress=False)
    assert cancelled == [True]
    assert signal.getsignal(signal.SIGTERM) == before
