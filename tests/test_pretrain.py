"""The pretraining recipe (`robodual pretrain generalist`) end to end on a tiny plan: survey,
multi-camera collection, camera-pool training, evaluation, the shipped directory and its card,
and the resume state a new machine continues from."""

import json

import pytest

from robodual.policies import from_pretrained, shipped
from robodual.pretrain import RECIPES, PretrainPlan, export_resume_state, pretraining_tasks, run_pretrain

TINY = {"width": 32, "layers": 1, "heads": 2, "vision_layers": 1, "patch_size": 8, "text_max_tokens": 8}


def plan(**kw) -> PretrainPlan:
    d = dict(name="tiny-test", survey_tasks=["reach", "drawer-open"], survey_seeds=1, held_out=["drawer-open"],
             cameras=["topview", "corner2"], image_size=32, episodes=1, steps=2, batch_size=4, save_every=1,
             color_jitter=0.5, overrides=dict(TINY), eval_tasks=["reach", "drawer-open"], eval_episodes=1, eval_max_steps=4)
    return PretrainPlan(**{**d, **kw})


def test_held_out_and_failing_tasks_are_left_out_with_their_reason():
    survey = {"a": {"successes": 10, "episodes": 10}, "b": {"successes": 7, "episodes": 10},
              "drawer-open": {"successes": 10, "episodes": 10}}
    kept, left = pretraining_tasks(PretrainPlan(), survey)
    assert kept == ["a"] and left == {"b": "expert succeeds on 7/10 survey seeds",
                                      "drawer-open": "held out (a target task)"}


def test_each_named_recipe_ships_under_its_own_name():
    assert RECIPES["tiny-mt50"] == PretrainPlan()  # the shipped generalist's recipe is the default plan
    assert all(p.name == name for name, p in RECIPES.items())
    aux = RECIPES["tiny-mt50-aux"]  # the default plan with the auxiliary state head, on two of its cameras
    assert aux.overrides == {"aux_state_dim": 4} and PretrainPlan().overrides == {}
    assert aux.train_cameras == ["topview", "corner2"] and aux.cameras == PretrainPlan().cameras


def test_an_unknown_recipe_lists_the_named_ones(capsys):
    from robodual.cli.main import main

    with pytest.raises(SystemExit) as e:
        main(["pretrain", "generalist", "--recipe", "nope"])
    assert e.value.code == 2 and "'tiny-mt50', 'tiny-mt50-aux'" in capsys.readouterr().err


@pytest.mark.slow
def test_the_recipe_ships_a_generalist_with_its_card_and_a_new_machine_resumes_it(tmp_path, monkeypatch):
    out, store = tmp_path / "pre", tmp_path / "store"
    # the auxiliary state head and the training cameras reach the training run and the card
    summary = run_pretrain(out, plan(train_cameras=["topview", "corner2"], overrides={**TINY, "aux_state_dim": 4}),
                           threads=1, ship_root=store)
    assert summary["tasks"] == ["reach"] and summary["left_out"] == {"drawer-open": "held out (a target task)"}
    assert list(summary["eval"]["per_task_successes"]) == ["reach"]  # held-out tasks are not its card's
    monkeypatch.setattr(shipped, "SHIPPED_DIR", store)
    shipped._verified.cache_clear()
    g = from_pretrained("tiny-test")
    assert g.image_keys == ["observation.images.topview"]  # one view slot, fed by both cameras
    card = json.loads((store / "tiny-test" / "card.json").read_text())
    assert card["data"]["held_out_tasks"] == ["drawer-open"] and card["data"]["cameras"] == ["topview", "corner2"]
    assert card["training"]["steps"] == 2 and card["machine"]["cpu"]
    assert card["training"]["color_jitter"] == 0.5  # the plan's augmentation reaches the training run
    assert "aux_state_head" in card["training"]["model"] and card["data"]["train_cameras"] == ["topview", "corner2"]
    assert json.loads((out / "generalist" / "train_config.json").read_text())["color_jitter"] == 0.5
    text = (store / "tiny-test" / "README.md").read_text()
    assert "Held out" in text and "| reach | " in text and "robodual pretrain generalist --threads 1 --recipe tiny-test" in text
    assert "colour jitter 0.5" in text
    # running the recipe again changes nothing of the finished training
    before = (out / "generalist" / "train_summary.json").read_text()
    run_pretrain(out, plan(train_cameras=["topview", "corner2"], overrides={**TINY, "aux_state_dim": 4}), threads=1,
                 stages=("survey", "collect", "train"))
    assert (out / "generalist" / "train_summary.json").read_text() == before
    # a session about to end exports the resume state; a new machine continues from it
    state = export_resume_state(out, tmp_path / "resume")
    assert sorted(p.name for p in state.iterdir()) == ["expert_survey.json", "pretrain.json", "step-0000002",
                                                       "train_config.json"]
    fresh = tmp_path / "fresh"
    again = run_pretrain(fresh, plan(steps=3, train_cameras=["topview", "corner2"],
                                     overrides={**TINY, "aux_state_dim": 4}), threads=1, stages=("survey", "collect", "train"),
                         resume_from=state)
    run = json.loads((fresh / "generalist" / "train_summary.json").read_text())
    assert run["resumed_from"] == 2 and run["steps"] == 3 and again["policy"]


def test_train_cameras_must_be_recorded():
    assert PretrainPlan(train_cameras=["topview", "corner2"]).train_cameras == ["topview", "corner2"]
    for bad in (["gripperPOV"], []):
        with pytest.raises(ValueError, match="train_cameras .* subset of the recorded cameras"):
            PretrainPlan(train_cameras=bad)
