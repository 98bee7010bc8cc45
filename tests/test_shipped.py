"""Policies shipped with robodual as package data, loaded by name, refused when their files do not
match their card."""

import json

import numpy as np
import pytest
import torch

from helpers import CAM, write_synthetic_dataset
from robodual.policies import from_pretrained, resolve_policy_dir
from robodual.policies import shipped
from robodual.training import train_generalist as tg
from robodual.training.config import GeneralistTrainConfig

TINY = {"width": 32, "layers": 2, "heads": 2, "vision_layers": 1, "text_max_tokens": 8}


@pytest.fixture(scope="module")
def generalist(tmp_path_factory):
    root = tmp_path_factory.mktemp("shipped")
    ds = write_synthetic_dataset(root / "ds")
    tc = GeneralistTrainConfig(dataset=str(ds), out=str(root / "run"), steps=2, batch_size=4, save_every=2,
                               logger="none", chunk_size=3, overrides=dict(TINY))
    return tg.train_generalist(tc, progress=False)


@pytest.fixture
def store(tmp_path, monkeypatch, generalist):
    root = tmp_path / "store"
    shipped.write_shipped(generalist, "tiny-test", {"tasks": ["push"], "steps": 2}, "# tiny-test\n", root=root)
    monkeypatch.setattr(shipped, "SHIPPED_DIR", root)
    shipped._verified.cache_clear()
    return root


def test_a_shipped_policy_loads_by_name_and_acts_as_its_source(store, generalist):
    assert shipped.shipped_names() == ["tiny-test"]
    assert resolve_policy_dir("tiny-test") == store / "tiny-test"
    card = json.loads((store / "tiny-test" / shipped.CARD_JSON).read_text())
    assert set(card["files"]) >= {"config.json", "model.safetensors", "normalization.json"}
    by_name, by_path = from_pretrained("tiny-test"), from_pretrained(generalist)
    obs = {CAM: np.full((16, 16, 3), 90, np.uint8), "observation.state": np.zeros(4, np.float32)}
    torch.manual_seed(0)
    a = by_name.select_action(obs, "push the block")
    torch.manual_seed(0)
    assert np.array_equal(a, by_path.select_action(obs, "push the block"))


def test_a_shipped_file_whose_hash_differs_from_its_card_is_refused(store):
    w = store / "tiny-test" / "model.safetensors"
    data = bytearray(w.read_bytes())
    data[-1] ^= 0xFF
    w.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="model.safetensors has sha256.*not loaded"):
        resolve_policy_dir("tiny-test")
    with pytest.raises(ValueError, match="not loaded"):
        from_pretrained("tiny-test")


def test_an_unknown_name_lists_the_shipped_ones(store):
    with pytest.raises(FileNotFoundError, match=r"'tiny-mt5' is neither a policy directory.*shipped: tiny-test"):
        resolve_policy_dir("tiny-mt5")
    with pytest.raises(ValueError, match="no shipped policy named 'nope'; shipped: tiny-test"):
        shipped.shipped_policy_dir("nope")


def test_fine_tuning_starts_from_a_shipped_generalist_by_name(store, tmp_path):
    ds = write_synthetic_dataset(tmp_path / "target", episodes=2, seed=3)
    tc = GeneralistTrainConfig(dataset=str(ds), out=str(tmp_path / "ft"), steps=2, batch_size=4, save_every=2,
                               logger="none", init_from="tiny-test")
    task = tg.build_task(tc, torch.device("cpu"))
    base = from_pretrained("tiny-test")
    assert all(torch.equal(v, base.generalist.state_dict()[k]) for k, v in task.model.state_dict().items())
    final = tg.train_generalist(tc, progress=False)
    assert from_pretrained(final).extra["init_from"] == "tiny-test"


def test_an_experiment_fine_tuning_a_shipped_generalist_hashes_its_weights(store, generalist):
    """A generalist row with init_from = a shipped name: its step's hash covers the shipped
    weights, so new weights rerun it and everything downstream."""
    import tomllib

    from experiment_fixtures import TINY_TOML
    from robodual.experiment import Plan, parse_config

    raw = tomllib.loads(TINY_TOML)
    gen = next(p for p in raw["policy"] if p["kind"] == "generalist")
    gen["train"] = {"steps": 2, "batch_size": 4, "save_every": 2, "logger": "none", "init_from": "tiny-test"}

    def hashes():
        shipped._verified.cache_clear()
        return {s.title: s.hash for s in Plan(parse_config(raw)).steps}

    before = hashes()
    card = {"tasks": ["push"], "steps": 3}  # new weights: a further-trained generalist
    from robodual.training.config import GeneralistTrainConfig as G

    tc = G(dataset=str(generalist.parents[3] / "ds"), out=str(store.parent / "more"), steps=3, batch_size=4,
           save_every=3, logger="none", init_from=str(generalist))
    shipped.write_shipped(tg.train_generalist(tc, progress=False), "tiny-test", card, "# tiny-test\n", root=store)
    after = hashes()
    changed = {t for t in before if before[t] != after[t]}
    assert any(t.startswith("train generalist") for t in changed)
    assert any(t.startswith("eval dual") for t in changed) and not any(t.startswith("collect") for t in changed)
    gen["train"]["init_from"] = "nope"
    with pytest.raises(ValueError, match="init_from 'nope'.*shipped: tiny-test"):
        Plan(parse_config(raw))
