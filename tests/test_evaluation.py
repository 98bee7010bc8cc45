import json

import numpy as np
import pytest

from robodual.evaluation.rollout import DEFAULT_EVAL_SEED_START, EpisodeResult, load_instructions, parse_seeds, summarize


def test_parse_seeds():
    assert parse_seeds("3-5", 3) == [3, 4, 5]
    assert parse_seeds("7,9", 2) == [7, 9]
    assert parse_seeds(None, 2) == [DEFAULT_EVAL_SEED_START, DEFAULT_EVAL_SEED_START + 1]
    for bad in ("5-3", "a-b", "1,x"):
        with pytest.raises(ValueError, match="--seeds"):
            parse_seeds(bad, 1)


def test_instructions_file(tmp_path):
    f = tmp_path / "i.json"
    f.write_text(json.dumps({"drawer-open": ["pull the drawer out", "open it"]}))
    assert load_instructions(f, ["drawer-open"]) == {"drawer-open": ["pull the drawer out", "open it"]}
    with pytest.raises(ValueError, match="not being evaluated"):
        load_instructions(f, ["handle-press"])
    f.write_text(json.dumps({"drawer-open": "not a list"}))
    with pytest.raises(ValueError, match="list of strings"):
        load_instructions(f, ["drawer-open"])


def test_summary_uses_lerobot_names():
    rs = [EpisodeResult("a", 0, True, 10, 1.0, "x"), EpisodeResult("a", 1, False, 50, 0.0, "x"),
          EpisodeResult("b", 0, True, 5, 2.0, "y")]
    info = summarize(rs, 1.0)
    assert info["per_task"]["a"]["pc_success"] == 50.0 and info["per_task"]["a"]["n_episodes"] == 2
    assert info["overall"]["n_episodes"] == 3
    np.testing.assert_allclose(info["overall"]["pc_success"], 200 / 3)
