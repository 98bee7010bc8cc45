"""select_action never acts on garbage and never returns a non-finite action."""

import numpy as np
import pytest
import torch

from robodual.data.stats import NormStats
from robodual.policies.guard import NonFiniteActionError
from robodual.policies.specialist_policy import SpecialistPolicy, SpecialistPolicyConfig
from robodual.specialist.configuration import preset

CAM = "observation.images.rgb"


def policy() -> SpecialistPolicy:
    torch.manual_seed(0)
    spec = preset("cpu", sensor_names=[CAM], action_dim=4, proprio_dim=4, latent_dim=8, image_size=16,
                  layers=1, width=32, heads=2, use_latents=False)
    stats = {"action": NormStats.identity(4), "observation.state": NormStats.identity(4)}
    return SpecialistPolicy(SpecialistPolicyConfig(spec), stats).eval()


def obs(state) -> dict:
    return {CAM: np.zeros((16, 16, 3), np.uint8), "observation.state": np.asarray(state)}


def test_out_of_range_state_is_clipped_and_counted_and_garbage_is_refused():
    p = policy()
    a = p.select_action(obs(np.zeros(4, np.float32)), "x")
    assert a.shape == (4,) and np.isfinite(a).all() and p.clipped_states == 0
    p.reset()
    far = p.select_action(obs(np.array([1e20, 0, 0, 0])), "x")  # finite but far outside training's [-1, 1]
    p.reset()
    edge = p.select_action(obs(np.array([3.0, 0, 0, 0])), "x")  # the clip bound: min - range .. max + range
    assert p.clipped_states == 1 and np.isfinite(far).all() and np.allclose(far, edge)
    for bad in ([np.nan, 0, 0, 0], [1e300, 0, 0, 0], [np.inf, 0, 0, 0]):
        with pytest.raises(ValueError, match="observation.state"):
            p.select_action(obs(np.array(bad)), "x")
    with pytest.raises(ValueError, match="rgb"):
        p.select_action({CAM: np.zeros((0, 16, 3), np.uint8), "observation.state": np.zeros(4)}, "x")


@pytest.mark.slow
def test_a_non_finite_chunk_is_refused_before_it_reaches_the_aggregation_buffer():
    p = policy()
    p.select_action(obs(np.zeros(4, np.float32)), "x")
    with torch.no_grad():
        p.model.action_out.bias.fill_(float("nan"))
    with pytest.raises(NonFiniteActionError):
        p.select_action(obs(np.zeros(4, np.float32)), "x")
    assert len(p.aggregator._chunks) == 1  # only the good chunk of the first step is in the buffer
