"""The `hf` generalist: any Hugging Face transformers image-text-to-text model from a local directory.

    [pad..] [image tokens | prompt] a(0,0) .. a(0,A-1) SEP a(1,0) .. a(k_g-1,A-1) SEP
    `------- prompt (left-padded) --' `---------- k_g * (A + 1) decoded tokens ----------'

* loading: `AutoProcessor` (which must carry a tokenizer and an image processor) and
  `AutoModelForImageTextToText` (LLaVA, PaliGemma, Idefics3/SmolVLM, Qwen2-VL, ...); with
  `trust_remote_code` the class named by the checkpoint's `auto_map` (OpenVLA/Prismatic:
  `AutoModelForVision2Seq`, which transformers 5 no longer has) and last `AutoModelForCausalLM`;
* action tokens: the last `n_bins` ids of the tokenizer's *base* vocabulary (`tokenizer.vocab_size`,
  i.e. without added tokens such as `<image>` / `<pad>`; OpenVLA's convention), or of
  `config.action_vocab_size`; none of them may be a special token;
* separator: `config.separator_token`, by default the tokenizer's single token for " " ("▁" for
  SentencePiece vocabularies, which is OpenVLA's token 29871; "Ġ" for byte-level BPE);
* prompt: `config.prompt.format(instruction=...)`, preceded by one image placeholder per camera
  (`config.image_placeholder`, by default the processor's image token; none for processors that
  insert the image themselves, such as OpenVLA's) or with them where the prompt says `{images}`;
* training: next-token cross-entropy on the decoded tokens only (labels -100 on the prompt, on
  padding, and on the tokens of padded steps); LoRA through peft, or full fine-tuning;
* `generate`: greedy decoding through `model.generate` with a logits processor that allows only
  action ids at action positions and only the separator at separator positions; the latents are the
  hidden states (`config.latent_layer`) of the prompt tokens followed by those of the k_g * (A + 1)
  decoded tokens (each decoded token's state is the one computed when it is fed back, so generate
  runs one step more than it keeps), exactly the positions `teacher_forced_latents` produces.
"""

from __future__ import annotations

import inspect
import json
import os
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from transformers import LogitsProcessor, LogitsProcessorList

from ..records import GeneralistOutput
from .action_tokenizer import ActionTokenizer
from .base import Generalist
from .configuration import HFGeneralistConfig

ADAPTER_DIR = "adapter"  # LoRA: peft's adapter_config.json + adapter_model.safetensors
MODEL_DIR = "model"  # full fine-tuning: the whole model (safetensors) and its processor
TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "tokenizer.model", "vocab.json", "spiece.model",
                   "vocab.txt")
# remote-code models whose generate() only takes batch size 1 and which insert image patches
# right after the first (BOS) token instead of at placeholder tokens
PRISMATIC_TYPES = ("openvla", "prismatic")
# per-token processor outputs that must follow input_ids when tokens are appended, and their fill
# value for appended tokens (PaliGemma: token_type_ids 1 = "suffix", attended causally)
PER_TOKEN_KEYS = {"token_type_ids": 1, "mm_token_type_ids": 0}
DTYPES = {"bfloat16": torch.bfloat16, "float16": torch.float16, "float32": torch.float32}


def _resolve_dtype(name: str, device: torch.device) -> torch.dtype:
    if name == "auto":
        return torch.bfloat16 if device.type == "cuda" else torch.float32
    return DTYPES[name]


def _check_model_dir(path: str | os.PathLike | None) -> Path:
    if not path:
        raise ValueError("hf generalist: config.model_path is not set (a local model directory)")
    d = Path(path).expanduser()
    if not d.is_dir():
        raise FileNotFoundError(f"hf generalist: model directory {str(d)!r} does not exist (model_path must be a "
                                "local copy of the checkpoint; nothing is downloaded)")
    if not (d / "config.json").is_file():
        raise FileNotFoundError(f"hf generalist: {str(d)!r} has no config.json; is it a transformers model directory?")
    if not any((d / f).is_file() for f in TOKENIZER_FILES):
        raise ValueError(
            f"hf generalist: model directory {str(d)!r} has no tokenizer (none of {', '.join(TOKENIZER_FILES)}); "
            "save the tokenizer/processor next to the weights (processor.save_pretrained(dir))"
        )
    return d


def _load_processor(d: Path, trust_remote_code: bool):
    from transformers import AutoProcessor

    try:
        proc = AutoProcessor.from_pretrained(str(d), trust_remote_code=trust_remote_code)
    except Exception as e:  # noqa: BLE001 - re-raised with the directory named
        raise ValueError(f"hf generalist: could not load a processor from {str(d)!r}: {type(e).__name__}: {e}") from e
    tok = getattr(proc, "tokenizer", None)
    if tok is None or getattr(proc, "image_processor", None) is None:
        raise ValueError(
            f"hf generalist: {str(d)!r} has no image processor (AutoProcessor gave {type(proc).__name__}); the "
            "directory needs a processor/preprocessor config next to the tokenizer"
        )
    return proc, tok


def _load_model(d: Path, cfg: HFGeneralistConfig, dtype: torch.dtype):
    import transformers

    kw: dict = {"dtype": dtype, "trust_remote_code": cfg.trust_remote_code}
    if cfg.attn_implementation:
        kw["attn_implementation"] = cfg.attn_implementation
    errors = []
    for name in ("AutoModelForImageTextToText", "AutoModelForVision2Seq"):
        cls = getattr(transformers, name, None)  # AutoModelForVision2Seq is gone in transformers 5
        if cls is None:
            continue
        try:
            return cls.from_pretrained(str(d), **kw)
        except (ValueError, KeyError) as e:
            errors.append(f"{name}: {str(e).splitlines()[0]}")
    auto_map = json.loads((d / "config.json").read_text()).get("auto_map", {})
    if cfg.trust_remote_code and auto_map:
        from transformers.dynamic_module_utils import get_class_from_dynamic_module

        for key in ("AutoModelForVision2Seq", "AutoModelForImageTextToText", "AutoModelForCausalLM"):
            if key in auto_map:
                cls = get_class_from_dynamic_module(auto_map[key], str(d))
                return cls.from_pretrained(str(d), **kw)
    try:
        return transformers.AutoModelForCausalLM.from_pretrained(str(d), **kw)
    except (ValueError, KeyError) as e:
        errors.append(f"AutoModelForCausalLM: {str(e).splitlines()[0]}")
    hint = " (the checkpoint ships its own code: set trust_remote_code: true)" if auto_map else ""
    raise ValueError(f"hf generalist: no model class could load {str(d)!r}{hint}: " + "; ".join(errors))


def is_openvla(model_config) -> bool:
    """An OpenVLA checkpoint (not merely a Prismatic VLM): its config names the type or carries the
    action normalisation statistics OpenVLA saves."""
    return getattr(model_config, "model_type", "") == "openvla" or getattr(model_config, "norm_stats", None) is not None


def resolve_action_token_order(order: str | None, model_config, where) -> str:
    """OpenVLA maps bin 0 to the last action id; loading its checkpoint must use that order without a
    flag, and an explicit contrary order would silently scramble its pretrained actions: refused."""
    native = "descending" if is_openvla(model_config) else None
    if order is None:
        return native or "ascending"
    if native is not None and order != native:
        raise ValueError(f"hf generalist: {str(where)!r} is an OpenVLA checkpoint, whose action tokens are in "
                         f"{native} order; action_token_order={order!r} contradicts it (leave it unset)")
    return order


def _to_pil(x) -> list:
    """One camera: uint8 (B, H, W, 3) / (H, W, 3), or float (B, 3, H, W) in [0, 1] -> B PIL images."""
    from PIL import Image

    if isinstance(x, torch.Tensor):
        if x.is_floating_point() and x.ndim == 4 and x.shape[1] == 3:
            x = x.detach().clamp(0, 1).mul(255).round().to(torch.uint8).permute(0, 2, 3, 1)
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"hf generalist: images must be uint8 (B, H, W, 3), got shape {tuple(x.shape)}")
    if x.dtype != np.uint8:
        x = np.clip(x * 255.0 if x.max() <= 1.0 else x, 0, 255).astype(np.uint8)
    return [Image.fromarray(im) for im in x]


def _insert_after_first(t: torch.Tensor, n: int, value) -> torch.Tensor:
    """Prismatic-style models put n image patches right after position 0; mirror that in a (B, T) mask."""
    fill = torch.full((t.shape[0], n), value, dtype=t.dtype, device=t.device)
    return torch.cat([t[:, :1], fill, t[:, 1:]], dim=1)


def _fit_mask(mask: torch.Tensor, length: int) -> torch.Tensor:
    """A (B, T) token mask -> one per hidden state, when the model inserted `length - T` image states."""
    if length == mask.shape[1]:
        return mask
    if length > mask.shape[1]:
        return _insert_after_first(mask, length - mask.shape[1], 1)
    raise ValueError(f"hf generalist: model returned {length} hidden states for {mask.shape[1]} input tokens")


class _ChunkConstraint(LogitsProcessor):
    """Decoded position j (from the prompt's end): the separator when j % (A + 1) == A (and past the
    chunk), otherwise an action id."""

    def __init__(self, prompt_len: int, action_dim: int, n_tokens: int, first_id: int, end_id: int, sep_id: int):
        self.prompt_len, self.action_dim, self.n_tokens = prompt_len, action_dim, n_tokens
        self.first_id, self.end_id, self.sep_id = first_id, end_id, sep_id

    def __call__(self, input_ids: torch.LongTensor, scores: torch.FloatTensor) -> torch.FloatTensor:
        j = input_ids.shape[1] - self.prompt_len
        allowed = torch.zeros(scores.shape[-1], dtype=torch.bool, device=scores.device)
        if j < self.n_tokens and j % (self.action_dim + 1) != self.action_dim:
            allowed[self.first_id:self.end_id] = True
        else:
            allowed[self.sep_id] = True
        return scores.masked_fill(~allowed, float("-inf"))


class HFGeneralist(Generalist):
    """images: key -> uint8 (B, H, W, 3) (or float (B, 3, H, W) in [0, 1]); actions normalised to [-1, 1].

    `device=None` picks CUDA when available. Weights: bf16 on CUDA, fp32 on CPU (`config.dtype`).
    """

    def __init__(self, config: HFGeneralistConfig, device: str | torch.device | None = None,
                 *, _weights_dir: str | Path | None = None, _adapter_dir: str | Path | None = None,
                 _trainable: bool = True):
        super().__init__()
        if not isinstance(config, HFGeneralistConfig):
            raise ValueError(f"HFGeneralist needs an HFGeneralistConfig, got {type(config).__name__}")
        self.config = config
        dev = torch.device(device if device is not None else ("cuda" if torch.cuda.is_available() else "cpu"))
        self.dtype = _resolve_dtype(config.dtype, dev)

        # a fully fine-tuned checkpoint carries its own model and processor; otherwise model_path is loaded
        load_dir = _check_model_dir(_weights_dir if _weights_dir is not None else config.model_path)
        self.processor, self.text_tokenizer = _load_processor(load_dir, config.trust_remote_code)
        self.text_tokenizer.padding_side = "left"
        if self.text_tokenizer.pad_token is None:
            if self.text_tokenizer.eos_token is None:
                raise ValueError(f"hf generalist: the tokenizer in {str(load_dir)!r} has neither a pad nor an eos token")
            self.text_tokenizer.pad_token = self.text_tokenizer.eos_token
        core = _load_model(load_dir, config, self.dtype)
        self.model_type = getattr(core.config, "model_type", "")
        self._prismatic = self.model_type in PRISMATIC_TYPES
        config.action_token_order = resolve_action_token_order(config.action_token_order, core.config, load_dir)

        self._setup_tokens(load_dir, core)
        self._image_placeholder = self._default_placeholder() if config.image_placeholder is None \
            else config.image_placeholder
        if len(config.image_keys) > 1 and not self._image_placeholder:
            raise ValueError(
                f"hf generalist: {len(config.image_keys)} cameras but the processor of {str(load_dir)!r} has no image "
                "placeholder token (it takes one image per prompt); use one camera or set image_placeholder"
            )

        # --- fine-tuning mode --------------------------------------------------------------------
        self.finetune = "full" if config.full_finetune else ("lora" if config.lora_rank > 0 else "frozen")
        if _adapter_dir is not None:
            from peft import PeftModel

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", FutureWarning)
                model = PeftModel.from_pretrained(core, str(_adapter_dir), is_trainable=_trainable)
        elif self.finetune == "lora":
            from peft import LoraConfig, get_peft_model

            lcfg = LoraConfig(r=config.lora_rank, lora_alpha=config.lora_alpha, lora_dropout=config.lora_dropout,
                              target_modules=config.lora_target_modules, bias="none")
            with warnings.catch_warnings():  # peft calls transformers' deprecated is_gradient_checkpointing
                warnings.simplefilter("ignore", FutureWarning)
                model = get_peft_model(core, lcfg)
        else:
            model = core
            model.requires_grad_(self.finetune == "full" and _trainable)
        self.model = model  # the peft wrapper, or the transformers model itself (the only submodule)
        if config.gradient_checkpointing:
            if hasattr(core, "activation_checkpointing_enable"):  # transformers >= 5.x name
                core.activation_checkpointing_enable(activation_checkpointing_kwargs={"use_reentrant": False})
            else:  # older transformers and remote-code models
                core.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        self._fwd_params = set(inspect.signature(core.forward).parameters)
        self.to(dev)

    # --- tokens -------------------------------------------------------------------------------------
    def _setup_tokens(self, d: Path, core) -> None:
        cfg, tok = self.config, self.text_tokenizer
        vocab = cfg.action_vocab_size if cfg.action_vocab_size is not None else tok.vocab_size
        try:
            self.tokenizer = ActionTokenizer(vocab, cfg.n_bins)
        except ValueError as e:
            raise ValueError(f"hf generalist: the tokenizer of {str(d)!r} has a vocabulary of {vocab} tokens, too small "
                             f"for {cfg.n_bins} action ids plus other tokens ({e})") from None
        rows = core.get_input_embeddings().num_embeddings
        head = core.get_output_embeddings()
        rows = min(rows, getattr(head, "out_features", rows))
        if vocab > rows:
            raise ValueError(f"hf generalist: action ids reach {vocab - 1} but the model in {str(d)!r} has only {rows} "
                             "token embeddings/logits")
        self.first_action_id, self.end_action_id = vocab - cfg.n_bins, vocab
        special = set(tok.all_special_ids)
        special |= {i for i, t in getattr(tok, "added_tokens_decoder", {}).items() if getattr(t, "special", False)}
        image_id = getattr(self.processor, "image_token_id", None)
        if isinstance(image_id, int):
            special.add(image_id)
        clash = sorted(i for i in special if self.first_action_id <= i < vocab)
        if clash:
            raise ValueError(
                f"hf generalist: the last {cfg.n_bins} ids of the vocabulary ({self.first_action_id}..{vocab - 1}) "
                f"include special tokens {tok.convert_ids_to_tokens(clash[:5])}; set action_vocab_size to move them"
            )
        self.sep_id = self._resolve_separator(d)
        if self.first_action_id <= self.sep_id < vocab:
            raise ValueError(f"hf generalist: separator id {self.sep_id} lies among the action ids "
                             f"{self.first_action_id}..{vocab - 1}; choose another separator_token")
        if self.sep_id in special:
            raise ValueError(f"hf generalist: separator {tok.convert_ids_to_tokens(self.sep_id)!r} is a special token")

    def _resolve_separator(self, d: Path) -> int:
        tok, want = self.text_tokenizer, self.config.separator_token
        vocab = tok.get_vocab()
        if want is not None:
            if want in vocab:
                return vocab[want]
            ids = tok.encode(want, add_special_tokens=False)
            if len(ids) == 1:
                return ids[0]
            raise ValueError(f"hf generalist: separator_token {want!r} is not one token of {str(d)!r} (-> {ids})")
        ids = tok.encode(" ", add_special_tokens=False)
        if len(ids) == 1:
            return ids[0]
        for cand in ("▁", "Ġ", " "):  # SentencePiece, byte-level BPE, plain
            if cand in vocab:
                return vocab[cand]
        raise ValueError(f"hf generalist: the tokenizer of {str(d)!r} has no single token for ' '; set separator_token")

    def _default_placeholder(self) -> str:
        tok = getattr(self.processor, "image_token", None)
        if not isinstance(tok, str) or not tok:
            return ""  # e.g. OpenVLA's processor: the model inserts the image itself
        if tok == "<|image_pad|>":  # Qwen2-VL family: the image pad is wrapped in vision start/end tokens
            start = getattr(self.processor, "vision_start_token", "<|vision_start|>")
            end = getattr(self.processor, "vision_end_token", "<|vision_end|>")
            return f"{start}{tok}{end}"
        return tok

    def encode_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, k_g, A) normalised -> (B, k_g * (A + 1)) ids: A action ids then the separator per step."""
        b = self.tokenizer.bins(actions)
        if self.config.action_token_order == "descending":
            b = self.config.n_bins - 1 - b
        ids = b + self.first_action_id
        sep = torch.full((*ids.shape[:2], 1), self.sep_id, dtype=ids.dtype, device=ids.device)
        return torch.cat([ids, sep], dim=-1).flatten(1)

    def decode_actions(self, ids: torch.Tensor) -> torch.Tensor:
        """(B, k_g, A) action ids -> bin centres."""
        if not bool(((ids >= self.first_action_id) & (ids < self.end_action_id)).all()):
            raise ValueError("hf generalist: decode got ids outside the action-token range")
        b = ids - self.first_action_id
        if self.config.action_token_order == "descending":
            b = self.config.n_bins - 1 - b
        return self.tokenizer.centers.to(ids.device)[b]

    @property
    def decode_len(self) -> int:
        return self.config.chunk_size * (self.config.action_dim + 1)

    # --- properties ---------------------------------------------------------------------------------
    @property
    def core(self):
        """The transformers model (with LoRA, peft injected its layers into it in place)."""
        from peft import PeftModel

        return self.model.get_base_model() if isinstance(self.model, PeftModel) else self.model

    @property
    def latent_dim(self) -> int:
        return self.core.get_input_embeddings().embedding_dim

    @property
    def device(self) -> torch.device:
        return self.core.get_input_embeddings().weight.device

    def trainable_parameters(self) -> list[torch.nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    # --- inputs -------------------------------------------------------------------------------------
    def prompts(self, instructions: list[str]) -> list[str]:
        ph = self._image_placeholder * len(self.config.image_keys)
        if "{images}" in self.config.prompt:
            return [self.config.prompt.format(instruction=i, images=ph) for i in instructions]
        return [ph + self.config.prompt.format(instruction=i) for i in instructions]

    def encode_inputs(self, images: dict, instructions: list[str]) -> dict[str, torch.Tensor]:
        """Processor outputs for a batch, left-padded, on the model's device (floats in its dtype)."""
        per_cam = []
        for k in self.config.image_keys:
            if k not in images:
                raise KeyError(f"generalist input is missing image {k!r}; it needs {self.config.image_keys}")
            per_cam.append(_to_pil(images[k]))
        B = len(instructions)
        if any(len(c) != B for c in per_cam):
            raise ValueError(f"hf generalist: {B} instructions but image batches of {[len(c) for c in per_cam]}")
        imgs = per_cam[0] if len(per_cam) == 1 else [list(x) for x in zip(*per_cam)]
        enc = self.processor(text=self.prompts(instructions), images=imgs, return_tensors="pt", padding=True)
        enc = {k: v for k, v in enc.items() if k != "labels" and isinstance(v, torch.Tensor)}
        dev = self.device
        enc = {k: (v.to(dev, self.dtype) if v.is_floating_point() else v.to(dev)) for k, v in enc.items()}
        if self.config.separator_after_prompt:
            sep = torch.full((B, 1), self.sep_id, dtype=torch.long, device=dev)
            enc, _ = self._append(enc, sep, None, side="left")
        return enc

    def _append(self, enc: dict, suffix: torch.Tensor, suffix_labels: torch.Tensor | None, side: str):
        """Append (B, N) tokens right after each row's real prompt tokens and re-pad on `side`.

        Returns the new inputs and (B, L) labels (-100 on the prompt and padding)."""
        ids, am = enc["input_ids"], enc["attention_mask"].bool()
        B, N = suffix.shape
        lens = am.sum(1) + N
        L = int(lens.max())
        pad = self.text_tokenizer.pad_token_id
        out_ids = torch.full((B, L), pad, dtype=ids.dtype, device=ids.device)
        out_am = torch.zeros((B, L), dtype=enc["attention_mask"].dtype, device=ids.device)
        out_lab = torch.full((B, L), -100, dtype=torch.long, device=ids.device)
        extra = {k: torch.zeros((B, L), dtype=enc[k].dtype, device=ids.device) for k in PER_TOKEN_KEYS if k in enc}
        lab = suffix_labels if suffix_labels is not None else torch.full_like(suffix, -100)
        for b in range(B):
            n = int(lens[b])
            sl = slice(L - n, L) if side == "left" else slice(0, n)
            out_ids[b, sl] = torch.cat([ids[b][am[b]], suffix[b]])
            out_am[b, sl] = 1
            out_lab[b, sl] = torch.cat([torch.full((n - N,), -100, dtype=torch.long, device=ids.device), lab[b]])
            for k, t in extra.items():
                fill = torch.full((N,), PER_TOKEN_KEYS[k], dtype=t.dtype, device=ids.device)
                t[b, sl] = torch.cat([enc[k][b][am[b]], fill])
        new = dict(enc)
        new.update(input_ids=out_ids, attention_mask=out_am, **extra)
        return new, out_lab

    def _teacher_inputs(self, images, instructions, actions, action_mask):
        enc = self.encode_inputs(images, instructions)
        actions = actions.to(self.device)
        targets = self.encode_actions(actions)
        labels = targets.clone()
        if action_mask is not None:
            step_mask = action_mask.to(self.device).bool().repeat_interleave(self.config.action_dim + 1, dim=1)
            labels[~step_mask] = -100
        # Prismatic inserts its patches after position 0, which must then be BOS: pad on the right there
        side = "right" if self._prismatic else "left"
        return self._append(enc, targets, labels, side=side)

    def _forward(self, inputs: dict, **kw):
        inputs = {k: v for k, v in inputs.items() if k in self._fwd_params or "kwargs" in self._fwd_params}
        return self.core(**inputs, **kw)

    # --- training -----------------------------------------------------------------------------------
    def forward(self, images: dict, instructions: list[str], actions: torch.Tensor,
                action_mask: torch.Tensor | None = None, return_accuracy: bool = False):
        """Teacher-forced loss (the module call, so that DDP sees it); with `return_accuracy`, also the
        greedy argmax accuracy over the action ids on the real action tokens (separators excluded)."""
        inputs, labels = self._teacher_inputs(images, instructions, actions, action_mask)
        kw = {"use_cache": False}
        if not self._prismatic and "logits_to_keep" in self._fwd_params:
            kw["logits_to_keep"] = self.decode_len + 1  # left-padded: the decoded tokens are the last ones
        logits = self._forward(inputs, **kw).logits
        K = logits.shape[1]
        labels = labels[:, -K:] if K <= labels.shape[1] else _insert_after_first(labels, K - labels.shape[1], -100)
        logits, targets = logits[:, :-1], labels[:, 1:]
        valid = targets != -100
        if not bool(valid.any()):
            loss = logits.sum() * 0.0  # every step padded: a zero that still has a graph
        else:
            loss = F.cross_entropy(logits.float().reshape(-1, logits.shape[-1]), targets.reshape(-1),
                                   ignore_index=-100)
        if not return_accuracy:
            return loss
        with torch.no_grad():
            is_action = valid & (targets != self.sep_id)
            pred = logits[..., self.first_action_id:self.end_action_id].argmax(-1) + self.first_action_id
            acc = (pred == targets)[is_action].float().mean() if bool(is_action.any()) else loss.new_zeros(())
        return loss, acc

    def compute_loss(self, batch: dict, model: torch.nn.Module | None = None) -> tuple[torch.Tensor, dict]:
        """See `Generalist.compute_loss`; the VLM tokenizes the instruction itself."""
        images = {k: torch.as_tensor(v) for k, v in batch["images"].items()}
        loss, acc = (model or self)(images, batch["instructions"], batch["actions"].to(self.device),
                                    batch.get("action_mask"), return_accuracy=True)
        return loss, {"token_accuracy": acc}

    # --- inference ----------------------------------------------------------------------------------
    def _layer(self, hidden: tuple) -> torch.Tensor:
        i = self.config.latent_layer
        if not -len(hidden) <= i < len(hidden):
            raise ValueError(f"latent_layer {i} is out of range for {len(hidden)} hidden-state layers")
        return hidden[i]

    def _generate_batch(self, enc: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        from transformers import GenerationConfig

        T, N = enc["input_ids"].shape[1], self.decode_len
        lp = _ChunkConstraint(T, self.config.action_dim, N, self.first_action_id, self.end_action_id, self.sep_id)
        gcfg = GenerationConfig(max_new_tokens=N + 1, do_sample=False, num_beams=1, use_cache=True,
                                pad_token_id=self.text_tokenizer.pad_token_id, output_hidden_states=True,
                                return_dict_in_generate=True)
        out = self.core.generate(**enc, generation_config=gcfg, logits_processor=LogitsProcessorList([lp]))
        seq = out.sequences[:, T:T + N]
        # step 0: the prompt's states; step s >= 1: the state of decoded token s - 1 as it is fed back
        hs = [self._layer(out.hidden_states[0])] + [self._layer(h) for h in out.hidden_states[1:N + 1]]
        latents = torch.cat(hs, dim=1)
        prompt_mask = _fit_mask(enc["attention_mask"].bool(), hs[0].shape[1])
        mask = torch.cat([prompt_mask, torch.ones_like(seq, dtype=torch.bool)], dim=1)
        return seq, latents, mask

    @torch.no_grad()
    def generate(self, images: dict, instructions: list[str]) -> GeneralistOutput:
        was_training = self.training
        self.eval()
        try:
            enc = self.encode_inputs(images, instructions)
            if not self._prismatic:
                seq, latents, mask = self._generate_batch(enc)
            else:  # generate() of Prismatic/OpenVLA takes one example at a time
                rows = []
                for b in range(enc["input_ids"].shape[0]):
                    one = {k: v[b:b + 1] for k, v in enc.items()}
                    real = one["attention_mask"][0].bool()
                    one["input_ids"], one["attention_mask"] = one["input_ids"][:, real], one["attention_mask"][:, real]
                    rows.append(self._generate_batch(one))
                seq, latents, mask = _stack_left_padded(rows)
        finally:
            self.train(was_training)
        A = self.config.action_dim
        steps = seq.view(seq.shape[0], self.config.chunk_size, A + 1)
        if not bool((steps[:, :, A] == self.sep_id).all()):
            raise RuntimeError("hf generalist: decoding put a non-separator at a separator position")
        self.last_token_ids = seq
        return GeneralistOutput(actions=self.decode_actions(steps[:, :, :A]).float(), latents=latents.float(),
                                latents_mask=mask)

    @torch.no_grad()
    def teacher_forced_latents(self, images: dict, instructions: list[str], actions: torch.Tensor,
                               action_mask: torch.Tensor | None = None) -> GeneralistOutput:
        """NOT what the specialist sees at run time: one forward pass over the prompt and the
        ground-truth action tokens (their bin centres as `actions`), for ablations / fast caching.
        Same layout as `generate` (left-padded prompt then k_g * (A + 1) tokens)."""
        was_training = self.training
        self.eval()
        try:
            inputs, _ = self._teacher_inputs(images, instructions, actions, action_mask)
            if self._prismatic:  # re-pad on the left for the generate() layout
                inputs, _ = self._append(inputs, inputs["input_ids"][:, :0], None, side="left")
            out = self._forward(inputs, use_cache=False, output_hidden_states=True)
        finally:
            self.train(was_training)
        latents = self._layer(out.hidden_states)
        mask = _fit_mask(inputs["attention_mask"].bool(), latents.shape[1])
        A = self.config.action_dim
        ids = self.encode_actions(actions.to(self.device)).view(actions.shape[0], self.config.chunk_size, A + 1)
        return GeneralistOutput(actions=self.decode_actions(ids[:, :, :A]).float(), latents=latents.float(),
                                latents_mask=mask)

    # --- persistence (the policy directory belongs to GeneralistPolicy) --------------------------
    def save_weights(self, directory: Path, state_dict: dict[str, torch.Tensor] | None = None) -> dict:
        """The LoRA adapter in adapter/, or the full weights and processor in model/, or nothing for a
        frozen model. `state_dict`: this module's keys (e.g. EMA weights)."""
        directory = Path(directory)
        sd = None
        if state_dict is not None:
            sd = {k[len("model."):]: v for k, v in state_dict.items() if k.startswith("model.")}
        if self.finetune == "lora":
            self.model.save_pretrained(str(directory / ADAPTER_DIR), state_dict=sd, safe_serialization=True)
        elif self.finetune == "full":
            self.core.save_pretrained(str(directory / MODEL_DIR), state_dict=sd, safe_serialization=True)
            self.processor.save_pretrained(str(directory / MODEL_DIR))
        # "lora": adapter/, "full": model/, "frozen": model_path as is
        return {"model_path": str(Path(self.config.model_path).expanduser().resolve()), "weights": self.finetune}

    @classmethod
    def load(cls, config: HFGeneralistConfig, directory: Path, saved: dict, device="cpu",
             trainable: bool = False) -> "HFGeneralist":
        """LoRA checkpoints need the base model at config.model_path; full ones are self-contained."""
        d = Path(directory)
        weights = saved["weights"]
        kw: dict = {"_trainable": trainable}
        if weights == "lora":
            if not (d / ADAPTER_DIR / "adapter_config.json").is_file():
                raise ValueError(f"checkpoint {d} says LoRA but has no {ADAPTER_DIR}/adapter_config.json")
            kw["_adapter_dir"] = d / ADAPTER_DIR
        elif weights == "full":
            kw["_weights_dir"] = d / MODEL_DIR
        elif weights != "frozen":
            raise ValueError(f"checkpoint {d}: unknown weights kind {weights!r}")
        return cls(config, device=device, **kw).eval()


def _stack_left_padded(rows: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]):
    seq = torch.cat([r[0] for r in rows])
    L = max(r[1].shape[1] for r in rows)
    lat = torch.cat([F.pad(r[1], (0, 0, L - r[1].shape[1], 0)) for r in rows])
    mask = torch.cat([F.pad(r[2], (L - r[2].shape[1], 0), value=False) for r in rows])
    return seq, lat, mask


MODEL_CLASS = HFGeneralist
