"""The `hf` generalist backend on tiny randomly initialised LLaVA models built here (no downloads).

The model directory holds what a real checkpoint holds: config.json + safetensors weights, and a
LlavaProcessor (CLIP image processor + a word-level tokenizer made with `tokenizers`), so that
AutoProcessor / AutoModelForImageTextToText load it as they would a real one.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

pytest.importorskip("peft")
transformers = pytest.importorskip("transformers")

from robodual.data.stats import NormStats  # noqa: E402
from robodual.generalist.configuration import HFGeneralistConfig  # noqa: E402
from robodual.policies.generalist_policy import GeneralistPolicy  # noqa: E402
from robodual.generalist.hf import HFGeneralist  # noqa: E402

CAM, CAM2 = "observation.images.cam", "observation.images.wrist"
A, K = 3, 2  # action_dim, chunk_size
N_IMAGE_TOKENS = 4  # 16x16 image, 8x8 patches, CLS dropped
WORDS = ["<pad>", "<s>", "</s>", "<unk>", "▁", "▁In:", "▁What", "▁action", "▁should", "▁the", "▁robot",
         "▁take", "▁to", "▁push", "▁block", "▁open", "▁big", "▁red", "▁drawer", "▁Out:"]


def build_tiny_llava(root, n_filler: int = 300, seed: int = 0):
    """A tiny LLaVA (CLIP vision tower, Llama text model) with a tokenizer of len(WORDS) + n_filler
    base tokens plus an added <image> token, saved like a hub checkpoint."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors

    vocab = {w: i for i, w in enumerate(WORDS)}
    for i in range(n_filler):
        vocab[f"▁w{i}"] = len(vocab)
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="▁", prepend_scheme="first")
    tok.decoder = decoders.Metaspace(replacement="▁", prepend_scheme="first")
    tok.post_processor = processors.TemplateProcessing(single="<s> $A", special_tokens=[("<s>", 1)])
    fast = transformers.PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<s>", eos_token="</s>",
                                                unk_token="<unk>", pad_token="<pad>")
    fast.add_special_tokens({"additional_special_tokens": ["<image>"]})
    image_processor = transformers.CLIPImageProcessor(size={"shortest_edge": 16}, crop_size={"height": 16, "width": 16})
    processor = transformers.LlavaProcessor(image_processor=image_processor, tokenizer=fast, patch_size=8,
                                            vision_feature_select_strategy="default", num_additional_image_tokens=1)
    config = transformers.LlavaConfig(
        vision_config=transformers.CLIPVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                                                    num_attention_heads=2, image_size=16, patch_size=8),
        text_config=transformers.LlamaConfig(vocab_size=len(fast), hidden_size=32, intermediate_size=64,
                                             num_hidden_layers=2, num_attention_heads=2, num_key_value_heads=2,
                                             max_position_embeddings=128),
        image_token_index=fast.convert_tokens_to_ids("<image>"), vision_feature_layer=-1,
        vision_feature_select_strategy="default", initializer_range=0.2,  # larger than 0.02: learns in few steps
    )
    torch.manual_seed(seed)
    model = transformers.LlavaForConditionalGeneration(config)
    model.save_pretrained(root)
    processor.save_pretrained(root)
    return root


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    return build_tiny_llava(tmp_path_factory.mktemp("tiny_llava"))


def make_config(model_dir, **kw) -> HFGeneralistConfig:
    base = dict(model_path=str(model_dir), action_dim=A, chunk_size=K, image_keys=[CAM],
                prompt="In: What action should the robot take to {instruction}? Out:", lora_rank=4, lora_alpha=8,
                latent_layer=-1)
    base.update(kw)
    return HFGeneralistConfig(**base)


def batch(b: int = 2, seed: int = 0, keys=(CAM,)):
    g = torch.Generator().manual_seed(seed)
    images = {k: torch.randint(0, 256, (b, 20, 24, 3), dtype=torch.uint8, generator=g) for k in keys}
    instructions = ["push the block", "open the big red drawer", "push the red block"][:b]
    actions = torch.rand(b, K, A, generator=g) * 2 - 1
    return images, instructions, actions


def loss_of(gen, images, instructions, actions, mask=None):
    return gen.compute_loss({"images": images, "instructions": instructions, "actions": actions,
                             "action_mask": mask})[0]


def train(gen, steps: int, lr: float = 1e-2):
    images, instructions, actions = batch()
    opt = torch.optim.AdamW(gen.trainable_parameters(), lr=lr)
    losses = []
    gen.train()
    for _ in range(steps):
        loss = loss_of(gen, images, instructions, actions)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


def test_lora_training_reduces_loss_and_trains_only_lora(model_dir):
    gen = HFGeneralist(make_config(model_dir), device="cpu")
    assert gen.finetune == "lora" and gen.dtype == torch.float32
    named = [(n, p) for n, p in gen.named_parameters() if p.requires_grad]
    assert named and all("lora_" in n for n, _ in named)
    frozen_before = {n: p.detach().clone() for n, p in gen.named_parameters() if not p.requires_grad}
    losses = train(gen, 40)
    assert losses[-1] < 0.5 * losses[0], losses
    for n, p in gen.named_parameters():
        if not p.requires_grad:
            assert torch.equal(p, frozen_before[n]), n
    # the fitted batch is decoded back (greedy), bin for bin, for most action tokens
    images, instructions, actions = batch()
    out = gen.generate(images, instructions)
    hit = (out.actions == gen.tokenizer.discretize(actions)).float().mean().item()
    assert hit >= 0.75, hit
    gen.eval()
    with torch.no_grad():
        loss, acc = gen(images, instructions, actions, return_accuracy=True)  # the module call (DDP)
    assert acc.item() >= 0.75 and loss.item() < losses[0]


def test_loss_only_on_action_tokens_and_masked_steps(model_dir):
    gen = HFGeneralist(make_config(model_dir), device="cpu")
    images, instructions, actions = batch()
    inputs, labels = gen._teacher_inputs(images, instructions, actions, None)
    n = K * (A + 1)
    # left padding: every row ends with its k_g * (A + 1) target tokens, labels -100 elsewhere
    assert (labels[:, :-n] == -100).all()
    assert torch.equal(labels[:, -n:], gen.encode_actions(actions))
    assert (inputs["input_ids"][:, -n:].view(2, K, A + 1)[:, :, A] == gen.sep_id).all()
    # a padded step contributes nothing (its action tokens nor its separator)
    mask = torch.tensor([[True, False], [True, True]])
    _, labels_m = gen._teacher_inputs(images, instructions, actions, mask)
    assert (labels_m[0, -(A + 1):] == -100).all() and (labels_m[0, -n:-(A + 1)] != -100).all()
    other = actions.clone()
    other[0, 1] = -other[0, 1]
    gen.eval()
    with torch.no_grad():
        la = loss_of(gen, images, instructions, actions, mask)
        lb = loss_of(gen, images, instructions, other, mask)
    assert torch.allclose(la, lb)
    gen.train()
    zero = loss_of(gen, images, instructions, actions, torch.zeros(2, K, dtype=torch.bool))
    assert zero.item() == 0.0 and zero.requires_grad


def test_generate_chunk_layout_latents_and_mask(model_dir):
    gen = HFGeneralist(make_config(model_dir), device="cpu")
    train(gen, 3)
    images, instructions, _ = batch()
    enc = gen.encode_inputs(images, instructions)
    T = enc["input_ids"].shape[1]
    out = gen.generate(images, instructions)
    n = K * (A + 1)
    assert out.actions.shape == (2, K, A)
    ids = gen.last_token_ids.view(2, K, A + 1)
    assert (ids[:, :, A] == gen.sep_id).all()
    assert ((ids[:, :, :A] >= gen.first_action_id) & (ids[:, :, :A] < gen.end_action_id)).all()
    centers = gen.tokenizer.centers
    assert torch.isclose(out.actions.reshape(-1, 1), centers[None]).any(1).all()
    assert out.latents.shape == (2, T + n, gen.latent_dim) and out.latents.dtype == torch.float32
    assert out.latents_mask.shape == (2, T + n) and out.latents_mask.dtype == torch.bool
    assert torch.equal(out.latents_mask[:, :T], enc["attention_mask"].bool())
    assert out.latents_mask[:, T:].all()
    assert not out.latents_mask[0].all() or not out.latents_mask[1].all()  # instructions differ in length
    # the prompt includes N_IMAGE_TOKENS image tokens per camera
    assert (enc["input_ids"] == gen.processor.image_token_id).sum(1).tolist() == [N_IMAGE_TOKENS] * 2
    # the states of the generated tokens are those a forward pass over prompt + decoded tokens gives
    tf = gen.teacher_forced_latents(images, instructions, out.actions)
    assert torch.equal(tf.actions, out.actions) and torch.equal(tf.latents_mask, out.latents_mask)
    m = out.latents_mask
    assert torch.allclose(tf.latents[m], out.latents[m], atol=1e-4)
    # batch of one gives the same as the row in the batch (padding is masked)
    one = gen.generate({CAM: images[CAM][1:]}, instructions[1:])
    assert torch.equal(one.actions, out.actions[1:])
    L1 = one.latents.shape[1]
    assert torch.allclose(one.latents[0], out.latents[1, -L1:], atol=1e-4)


def test_two_cameras_and_descending_order(model_dir):
    gen = HFGeneralist(make_config(model_dir, image_keys=[CAM, CAM2], action_token_order="descending",
                                   latent_layer=1, gradient_checkpointing=True), device="cpu")
    images, instructions, actions = batch(keys=(CAM, CAM2))
    enc = gen.encode_inputs(images, instructions)
    assert (enc["input_ids"] == gen.processor.image_token_id).sum(1).tolist() == [2 * N_IMAGE_TOKENS] * 2
    ids = gen.encode_actions(actions).view(2, K, A + 1)
    assert torch.equal(gen.decode_actions(ids[:, :, :A]), gen.tokenizer.discretize(actions))
    lo = gen.encode_actions(torch.full((1, K, A), -1.0)).view(1, K, A + 1)[0, 0, 0]
    assert lo.item() == gen.end_action_id - 1  # OpenVLA's order: the lowest bin is the last id
    out = gen.generate(images, instructions)
    assert out.latents.shape[:2] == (2, enc["input_ids"].shape[1] + K * (A + 1))
    gen.train()
    loss = loss_of(gen, images, instructions, actions)
    loss.backward()
    assert torch.isfinite(loss)
    assert all(p.grad is not None for p in gen.trainable_parameters())


def test_save_load_round_trip_lora(model_dir, tmp_path):
    stats = {"action": NormStats.identity(A)}
    gen = HFGeneralist(make_config(model_dir), device="cpu")
    policy = GeneralistPolicy(gen, stats)
    train(gen, 5)
    images, instructions, _ = batch(seed=1)
    before = gen.generate(images, instructions)
    out_dir = policy.save_pretrained(tmp_path / "gen")
    cfg = json.loads((out_dir / "config.json").read_text())
    assert cfg["policy_type"] == "generalist" and cfg["backend"] == "hf" and cfg["weights"] == "lora"
    assert cfg["model_path"] == str(model_dir.resolve())
    assert (out_dir / "adapter" / "adapter_model.safetensors").is_file()
    assert not (out_dir / "model").exists()  # LoRA checkpoints do not copy the base model
    assert json.loads((out_dir / "normalization.json").read_text())["action"]["max"] == [1.0] * A
    policy.save_pretrained(out_dir)  # overwriting in place works and leaves no temp dirs behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gen"]
    loaded_policy = GeneralistPolicy.from_pretrained(out_dir, device="cpu")
    loaded = loaded_policy.generalist
    assert not loaded.training and not loaded.trainable_parameters()
    after = loaded.generate(images, instructions)
    assert torch.equal(before.actions, after.actions)
    assert torch.equal(before.latents, after.latents) and torch.equal(before.latents_mask, after.latents_mask)
    assert loaded_policy.stats["action"].max.tolist() == [1.0] * A
    # the base model moved: name its new place
    moved = shutil.copytree(model_dir, tmp_path / "elsewhere")
    again = GeneralistPolicy.from_pretrained(out_dir, device="cpu", model_path=str(moved)).generalist
    assert torch.equal(again.generate(images, instructions).actions, before.actions)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        GeneralistPolicy.from_pretrained(out_dir, device="cpu", model_path=str(tmp_path / "gone"))
    resumed = GeneralistPolicy.from_pretrained(out_dir, device="cpu", trainable=True).generalist
    assert resumed.trainable_parameters() and all(
        "lora_" in n for n, p in resumed.named_parameters() if p.requires_grad)
    # an explicit state dict (the trainer's EMA weights) is what gets saved: zeroed LoRA = the base model
    sd = {k: (torch.zeros_like(v) if "lora_B" in k else v) for k, v in gen.state_dict().items()}
    policy.save_pretrained(tmp_path / "ema", state_dict=sd)
    base = HFGeneralist(make_config(model_dir), device="cpu").generate(images, instructions)
    ema = GeneralistPolicy.from_pretrained(tmp_path / "ema", device="cpu").generalist.generate(images, instructions)
    assert torch.equal(base.actions, ema.actions) and not torch.equal(base.actions, before.actions)


def test_save_load_round_trip_full_finetune(model_dir, tmp_path):
    gen = HFGeneralist(make_config(model_dir, full_finetune=True), device="cpu")
    assert gen.finetune == "full"
    assert len(gen.trainable_parameters()) == len(list(gen.parameters()))
    losses = train(gen, 5, lr=1e-2)
    assert losses[-1] < losses[0]
    images, instructions, _ = batch(seed=2)
    before = gen.generate(images, instructions)
    policy = GeneralistPolicy(gen, {"action": NormStats.identity(A)})
    out_dir = policy.save_pretrained(tmp_path / "full")
    assert json.loads((out_dir / "config.json").read_text())["weights"] == "full"
    assert list((out_dir / "model").glob("*.safetensors"))
    moved = tmp_path / "moved_base"  # a full checkpoint does not need the base model any more
    shutil.copytree(model_dir, moved)
    gen.config.model_path = str(moved)
    out_dir = policy.save_pretrained(tmp_path / "full")
    shutil.rmtree(moved)
    loaded = GeneralistPolicy.from_pretrained(out_dir, device="cpu").generalist
    assert not loaded.trainable_parameters()
    after = loaded.generate(images, instructions)
    assert torch.equal(before.actions, after.actions) and torch.equal(before.latents, after.latents)


def test_clear_errors(model_dir, tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        HFGeneralist(make_config(tmp_path / "nowhere"), device="cpu")
    no_tok = tmp_path / "no_tokenizer"
    no_tok.mkdir()
    for f in ("config.json", "model.safetensors"):
        shutil.copy(model_dir / f, no_tok / f)
    with pytest.raises(ValueError, match="no tokenizer"):
        HFGeneralist(make_config(no_tok), device="cpu")
    small = build_tiny_llava(tmp_path / "small_vocab", n_filler=0)
    with pytest.raises(ValueError, match="too small for 256 action ids"):
        HFGeneralist(make_config(small), device="cpu")
    # counting the added <image> token as vocabulary would make it an action id
    with pytest.raises(ValueError, match="special tokens"):
        HFGeneralist(make_config(model_dir, action_vocab_size=len(WORDS) + 301), device="cpu")
    with pytest.raises(ValueError, match="not one token"):
        HFGeneralist(make_config(model_dir, separator_token="two words"), device="cpu")
    with pytest.raises(ValueError, match="needs model_path"):
        HFGeneralistConfig()
    gen = HFGeneralist(make_config(model_dir), device="cpu")
    with pytest.raises(KeyError, match="missing image"):
        gen.generate({}, ["push the block"])


def test_train_generalist_drives_the_hf_backend_with_grad_accumulation(model_dir, tmp_path):
    from helpers import write_synthetic_dataset
    from robodual.policies import from_pretrained
    from robodual.training.config import GeneralistTrainConfig
    from robodual.training.train_generalist import train_generalist

    ds = write_synthetic_dataset(tmp_path / "ds", episodes=2, length=10, size=16)
    tc = GeneralistTrainConfig(dataset=str(ds), out=str(tmp_path / "run"), backend="hf", model_path=str(model_dir),
                               lora_rank=4, chunk_size=2, steps=2, batch_size=2, save_every=2, logger="none", lr=1e-3,
                               ema_decay=0.0, overrides={"grad_accum": 2})
    train_generalist(tc, progress=False)
    policy = from_pretrained(tmp_path / "run")
    obs = {CAM: np.zeros((16, 16, 3), np.uint8), "observation.state": np.zeros(4, np.float32)}
    assert policy.select_action(obs, "push the block").shape == (4,)


def test_an_openvla_checkpoint_gets_openvla_token_order_without_a_flag(model_dir, tmp_path):
    """OpenVLA maps bin 0 to the last action id. A checkpoint that is OpenVLA's (here: the tiny
    model's config carrying OpenVLA's norm_stats) is read in that order by default, and a contrary
    explicit order is refused; other models keep ascending."""
    assert HFGeneralist(make_config(model_dir), device="cpu").config.action_token_order == "ascending"
    ovla = shutil.copytree(model_dir, tmp_path / "openvla_like")
    cfg = json.loads((ovla / "config.json").read_text())
    cfg["norm_stats"] = {"bridge_orig": {"action": {"q01": [0.0] * A, "q99": [1.0] * A}}}
    (ovla / "config.json").write_text(json.dumps(cfg))
    gen = HFGeneralist(make_config(ovla), device="cpu")
    assert gen.config.action_token_order == "descending"
    lo = gen.encode_actions(torch.full((1, K, A), -1.0)).view(1, K, A + 1)[0, 0, 0]
    assert lo.item() == gen.end_action_id - 1
    with pytest.raises(ValueError, match="OpenVLA checkpoint"):
        HFGeneralist(make_config(ovla, action_token_order="ascending"), device="cpu")
    # the resolved order is what a saved policy records
    policy = GeneralistPolicy(gen, {"action": NormStats.identity(A)})
    saved = json.loads((policy.save_pretrained(tmp_path / "p") / "config.json").read_text())
    assert saved["generalist"]["action_token_order"] == "descending"
