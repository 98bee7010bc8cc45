"""The frozen pretrained RGB encoder path (the paper's DINO), on a tiny ViT made here."""

import pytest
import torch
from transformers import ViTConfig, ViTModel

from robodual.records import SpecialistCondition
from robodual.specialist.configuration import SensorConfig, SpecialistConfig
from robodual.specialist.modeling import SpecialistModel


@pytest.fixture(scope="module")
def vit_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("tiny_dino")
    cfg = ViTConfig(image_size=32, patch_size=8, hidden_size=24, num_hidden_layers=1, num_attention_heads=2,
                    intermediate_size=48)
    torch.manual_seed(0)
    ViTModel(cfg, add_pooling_layer=False).save_pretrained(path)
    return path


def test_hf_encoder_is_frozen_and_feeds_the_resampler(vit_dir):
    sensors = [SensorConfig(name="observation.images.rgb", encoder="hf", pretrained_path=str(vit_dir), width=32,
                            heads=2, image_size=32)]
    cfg = SpecialistConfig(action_dim=3, proprio_dim=2, layers=1, heads=2, width=32, latent_dim=8, sensors=sensors)
    model = SpecialistModel(cfg)
    parts = model.parameter_breakdown()
    enc = parts["encoder[observation.images.rgb]"]
    assert enc > 0 and parts["trainable"] == parts["total"] - enc  # the pretrained encoder is frozen
    model.train()
    assert not model.sensors["observation__images__rgb"].encoder.model.training
    cond = SpecialistCondition(proprio=torch.randn(2, 2), images={"observation.images.rgb": torch.rand(2, 3, 48, 48)})
    tokens = model.encode_sensors(cond.images)
    assert tokens.shape == (2, 8, 32)  # 8 resampled tokens per sensor, at any input size
    out = model(torch.randn(2, 8, 3), torch.tensor([1, 50]), cond)
    out.sum().backward()
    assert all(p.grad is None for p in model.sensors["observation__images__rgb"].encoder.parameters())


def test_hf_encoder_needs_a_local_model(tmp_path):
    with pytest.raises(ValueError, match="pretrained_path"):
        SensorConfig(name="x", encoder="hf").validate()
    sensors = [SensorConfig(name="x", encoder="hf", pretrained_path=str(tmp_path))]
    with pytest.raises(FileNotFoundError, match="no config.json"):
        SpecialistModel(SpecialistConfig(sensors=sensors))
