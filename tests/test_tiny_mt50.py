"""The pretrained generalists that ship with robodual (`tiny-mt50`, `tiny-mt50-aux`): loaded by
name, their config, statistics, card, and one action chunk from a fixed observation."""

import json

import numpy as np
import pytest
import torch

from robodual.policies import from_pretrained, resolve_policy_dir
from robodual.policies.shipped import read_card, shipped_names
from robodual.pretrain import HELD_OUT_TASKS


#: name -> (the cameras its view slot was trained on, its auxiliary state head's size)
SHIPPED = {"tiny-mt50": (["topview", "corner2", "corner"], 0), "tiny-mt50-aux": (["topview", "corner2"], 4)}


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_the_shipped_generalists_load_by_name_with_their_cards(name):
    assert name in shipped_names()
    d = resolve_policy_dir(name)  # verifies every file against the card's sha256
    g = from_pretrained(name)
    cfg = g.config
    assert g.kind == "generalist" and cfg.backend == "tiny"
    assert g.image_keys == ["observation.images.topview"] and cfg.image_size == 64 and g.image_size == 64
    assert (cfg.action_dim, cfg.chunk_size, cfg.n_bins) == (4, 8, 256)
    stats = g.action_stats
    assert stats.min.shape == (4,) and np.all(stats.max > stats.min)
    card = read_card(d)
    assert card["data"]["held_out_tasks"] == HELD_OUT_TASKS
    assert not set(card["data"]["tasks"]) & set(HELD_OUT_TASKS)
    assert card["data"]["cameras"] == ["topview", "corner2", "corner"]
    assert card["data"].get("train_cameras", card["data"]["cameras"]) == SHIPPED[name][0]
    assert cfg.aux_state_dim == SHIPPED[name][1]
    assert len(card["generalist_only"]["per_task_successes"]) >= 10
    assert (d / "README.md").read_text().startswith(f"# {name}:")
    assert sum(p.stat().st_size for p in d.iterdir()) < 25 * 2 ** 20


@pytest.mark.parametrize("name,first", [("tiny-mt50", [0.99609375, 0.99609375, 0.01953125, 0.99609375]),
                                        ("tiny-mt50-aux", [0.02734375, 0.08984375, -0.99609375, 0.99609375])])
def test_the_shipped_generalists_decode_the_same_chunk_from_a_fixed_observation(name, first):
    g = from_pretrained(name)
    rng = np.random.default_rng(0)
    images = {"observation.images.topview": rng.integers(0, 256, (1, 64, 64, 3), dtype=np.uint8)}
    torch.manual_seed(0)
    chunk = g.predict_chunk(images, ["open the drawer"])
    assert chunk.shape == (1, 8, 4) and np.isfinite(chunk).all()
    np.testing.assert_allclose(chunk[0, 0], first, atol=1e-5)
