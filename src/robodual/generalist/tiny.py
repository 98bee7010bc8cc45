"""The `tiny` generalist: a small VLA trained from scratch (on a CPU, in minutes).

    [image patch tokens | instruction tokens | BOS] a(0,0) .. a(0,A-1) SEP a(1,0) .. a(k_g-1,A-1)
    `------------------ prompt ----------------'  `--------------- decoded, OpenVLA style ----------'

* images: one small pre-norm ViT per camera (patch tokens), projected to the decoder width;
* instruction: the frozen all-MiniLM-L6-v2 token states (`TextEmbedder`), projected to the width;
  padding tokens are masked out as keys;
* a decoder-only (causal) transformer with learned absolute positions over the whole sequence;
* vocabulary: PAD, BOS, SEP and the last `n_bins` ids for the action bins
  (`ActionTokenizer(3 + n_bins, n_bins)`); the k_g time steps are separated by SEP.

Training is next-token cross-entropy on the decoded part only (action tokens and separators);
tokens of padded steps (past an episode's end) are masked, and so is the separator announcing one.
With `aux_state_dim > 0` a linear head on the BOS position's last hidden state also regresses the
robot's own (normalised) state, which is not an input: only the images show it (training only).
`generate` decodes greedily with a key/value cache, constrained to action ids at action positions
and to SEP at separator positions.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from ..common.images import images_to_tensor
from ..common.text import shared_text_embedder
from ..common.weights import load_weights, save_weights
from ..records import GeneralistOutput
from ..specialist.configuration import SensorConfig
from ..specialist.modeling import ViTEncoder
from .action_tokenizer import ActionTokenizer
from .base import Generalist
from .configuration import TINY_MODULE_GROUPS, TinyGeneralistConfig

WEIGHTS_NAME = "model.safetensors"
PAD_ID, BOS_ID, SEP_ID = 0, 1, 2
N_SPECIAL = 3
KV = tuple[torch.Tensor, torch.Tensor]


def prepare_images(images: dict, keys: list[str], size: int, device: torch.device) -> list[torch.Tensor]:
    """Each camera's images (see `images_to_tensor`) -> float (B, 3, size, size)."""
    missing = [k for k in keys if k not in images]
    if missing:
        raise KeyError(f"generalist input is missing images {missing}; it needs {keys}")
    return [images_to_tensor(images[k], size, device) for k in keys]


class Block(nn.Module):
    """Pre-norm causal self-attention + MLP, with an optional key/value cache."""

    def __init__(self, width: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.norm2 = nn.LayerNorm(width)
        hidden = int(width * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, width))

    def forward(self, x: torch.Tensor, mask: torch.Tensor, past: KV | None = None) -> tuple[torch.Tensor, KV]:
        """x: (B, L, W); mask: bool (B, 1, L, L_past + L), True = may attend."""
        B, L, W = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(B, L, 3, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        if past is not None:
            k, v = torch.cat([past[0], k], 2), torch.cat([past[1], v], 2)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        x = x + self.proj(y.transpose(1, 2).reshape(B, L, W))
        x = x + self.mlp(self.norm2(x))
        return x, (k, v)


class TinyGeneralist(Generalist):
    """images: key -> uint8 (B, H, W, 3) (or float (B, 3, S, S) in [0, 1]); actions normalised to [-1, 1]."""

    def __init__(self, config: TinyGeneralistConfig):
        super().__init__()
        if not isinstance(config, TinyGeneralistConfig):
            raise ValueError(f"TinyGeneralist needs a TinyGeneralistConfig, got {type(config).__name__}")
        self.config = config
        self.tokenizer = ActionTokenizer(N_SPECIAL + config.n_bins, config.n_bins)
        self.vocab_size = self.tokenizer.vocab_size
        W = config.width
        self.vision = nn.ModuleList(
            ViTEncoder(SensorConfig(name=k, image_size=config.image_size, layers=config.vision_layers,
                                    heads=config.heads, width=W, mlp_ratio=config.mlp_ratio,
                                    patch_size=config.patch_size))
            for k in config.image_keys
        )
        self.vision_proj = nn.Sequential(nn.LayerNorm(W), nn.Linear(W, W))
        self.text_proj = nn.Linear(config.text_dim, W)
        self.embed = nn.Embedding(self.vocab_size, W)
        self.pos = nn.Parameter(torch.zeros(1, self.max_len, W))
        self.blocks = nn.ModuleList(Block(W, config.heads, config.mlp_ratio) for _ in range(config.layers))
        self.norm = nn.LayerNorm(W)
        self.head = nn.Linear(W, self.vocab_size)
        # training only: the robot's state regressed from what the prompt has read (config docs)
        self.state_head = nn.Linear(W, config.aux_state_dim) if config.aux_state_dim else None
        self._text = None
        self._init_weights()

    # --- layout -------------------------------------------------------------------------------
    @property
    def n_image_tokens(self) -> int:
        return len(self.config.image_keys) * (self.config.image_size // self.config.patch_size) ** 2

    @property
    def prompt_len(self) -> int:
        """Image + text + BOS tokens."""
        return self.n_image_tokens + self.config.text_max_tokens + 1

    @property
    def decode_len(self) -> int:
        """k_g steps of action_dim tokens, separated by k_g - 1 SEP tokens."""
        return self.config.chunk_size * (self.config.action_dim + 1) - 1

    @property
    def max_len(self) -> int:
        return self.prompt_len + self.decode_len

    def separator_positions(self) -> torch.Tensor:
        """bool (decode_len,): True where the decoded token is SEP."""
        j = torch.arange(self.decode_len)
        return (j % (self.config.action_dim + 1)) == self.config.action_dim

    @property
    def latent_dim(self) -> int:
        return self.config.width

    @property
    def augment_size(self) -> int:
        return self.config.image_size

    @property
    def device(self) -> torch.device:
        return self.pos.device

    def _init_weights(self) -> None:
        for name, m in self.named_modules():
            if name.startswith("vision."):
                continue  # the ViT keeps the specialist encoder's initialisation
            if isinstance(m, (nn.Linear, nn.Embedding)):
                nn.init.normal_(m.weight, std=0.02)
                if getattr(m, "bias", None) is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.pos, std=0.02)

    def parameter_breakdown(self) -> dict[str, int]:
        def n(mods) -> int:
            return sum(p.numel() for m in mods for p in (m.parameters() if isinstance(m, nn.Module) else [m]))

        out = {
            "vision": n([self.vision, self.vision_proj]),
            "text_proj": n([self.text_proj]),
            "embeddings": n([self.embed, self.pos]),
            "decoder": n([self.blocks, self.norm]),
            "head": n([self.head]),
        }
        if self.state_head is not None:
            out["aux_state_head"] = n([self.state_head])
        out["total"] = sum(p.numel() for p in self.parameters())
        out["trainable"] = sum(p.numel() for p in self.parameters() if p.requires_grad)
        return out

    # --- text ---------------------------------------------------------------------------------
    @property
    def text(self):
        if self._text is None:
            self._text = shared_text_embedder(self.config.text_model_path, self.config.text_max_tokens)
            if self._text.dim != self.config.text_dim:
                raise ValueError(f"text encoder has width {self._text.dim}, the config says text_dim={self.config.text_dim}")
        return self._text

    def warmup(self) -> None:
        self.encode_text(["warm up"])  # loads the text encoder (seconds) before the first real call

    def encode_text(self, instructions: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        states, mask = self.text.encode(list(instructions))
        return states.to(self.device), mask.to(self.device)

    # --- the network --------------------------------------------------------------------------
    def embed_prompt(
        self, images: dict, text_states: torch.Tensor, text_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> prompt embeddings (B, prompt_len, W) with positions, and key validity (B, prompt_len)."""
        imgs = prepare_images(images, self.config.image_keys, self.config.image_size, self.device)
        vis = torch.cat([enc(x) for enc, x in zip(self.vision, imgs)], 1)
        B = vis.shape[0]
        if text_states.shape[0] != B:
            raise ValueError(f"{B} images but {text_states.shape[0]} instructions")
        txt = self.text_proj(text_states.to(vis.dtype))
        bos = self.embed.weight[BOS_ID].expand(B, 1, -1)
        x = torch.cat([self.vision_proj(vis), txt, bos], 1)
        x = x + self.pos[:, : x.shape[1]]
        valid = torch.cat(
            [torch.ones(B, vis.shape[1], dtype=torch.bool, device=x.device), text_mask.to(x.device).bool(),
             torch.ones(B, 1, dtype=torch.bool, device=x.device)], 1,
        )
        return x, valid

    def _layer_index(self) -> int:
        n = self.config.layers + 1  # hidden states: embeddings, after each block (the last normed)
        return self.config.latent_layer % n

    def run(
        self, x: torch.Tensor, key_valid: torch.Tensor, past: list[KV] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, list[KV]]:
        """x: (B, L, W) new embeddings (positions added); key_valid: (B, L_past + L).

        Returns (logits (B, L, V), hidden states at latent_layer (B, L, W), the new cache)."""
        h, latent, cache = self.trunk(x, key_valid, past)
        return self.head(h), latent, cache

    def trunk(
        self, x: torch.Tensor, key_valid: torch.Tensor, past: list[KV] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, list[KV]]:
        """`run` without the vocabulary head: (the last layer's normed hidden states (B, L, W),
        the hidden states at latent_layer, the new cache)."""
        B, L, _ = x.shape
        Lk = key_valid.shape[1]
        causal = torch.ones(L, Lk, dtype=torch.bool, device=x.device).tril(Lk - L)
        mask = (causal[None] & key_valid[:, None, :])[:, None]
        want = self._layer_index()
        latent = x if want == 0 else None
        cache = []
        for i, blk in enumerate(self.blocks):
            x, kv = blk(x, mask, None if past is None else past[i])
            cache.append(kv)
            if i + 1 == want and want < self.config.layers:
                latent = x
        x = self.norm(x)
        if latent is None:
            latent = x
        return x, latent, cache

    def target_tokens(self, actions: torch.Tensor, action_mask: torch.Tensor | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """actions (B, k_g, A) normalised -> decoded ids (B, decode_len) and their loss mask."""
        B, k, A = actions.shape
        if (k, A) != (self.config.chunk_size, self.config.action_dim):
            raise ValueError(f"actions have shape (B, {k}, {A}); the generalist decodes ({self.config.chunk_size}, "
                             f"{self.config.action_dim})")
        m = torch.ones(B, k, dtype=torch.bool, device=actions.device) if action_mask is None else action_mask.bool()
        ids = torch.cat([self.tokenizer.encode(actions), torch.full((B, k, 1), SEP_ID, device=actions.device)], 2)
        # an action token counts if its step is real; a separator if the step it announces is
        sep_m = torch.cat([m[:, 1:], torch.zeros(B, 1, dtype=torch.bool, device=m.device)], 1)
        lm = torch.cat([m[:, :, None].expand(B, k, A), sep_m[:, :, None]], 2)
        return ids.reshape(B, -1)[:, :-1], lm.reshape(B, -1)[:, :-1]

    def forward(
        self, images: dict, text_states: torch.Tensor, text_mask: torch.Tensor, actions: torch.Tensor,
        action_mask: torch.Tensor | None = None, return_accuracy: bool = False, first_step_weight: float = 1.0,
        state: torch.Tensor | None = None,
    ):
        """Teacher-forced loss (the module call, so that DDP sees it). With `return_accuracy`, also
        {"token_accuracy": greedy argmax over the action ids on the real action tokens,
        "first_step_accuracy": the same on the chunk's first action only}. Teacher forcing feeds
        each step the demonstration's previous one, and consecutive actions are alike, so a model
        that copies the previous step scores a high token accuracy while decoding its own chunks
        badly; the first step has nothing to copy, and says how well the image and instruction
        are read. `first_step_weight` weighs the first step's tokens in the loss (the mean is over
        the weights). `state` (B, aux_state_dim), normalised: the auxiliary head's target (its
        mean squared error, times `aux_state_weight`, is added to the loss; "state_aux_loss" in
        the metrics); without it the loss is the token loss alone (as a benchmark measures it).
        Refused when the model has no head: training would silently not do what it was asked."""
        if state is not None and self.state_head is None:
            raise ValueError("generalist forward: `state` given, but the model has no auxiliary state head "
                             "(aux_state_dim = 0)")
        prefix, valid = self.embed_prompt(images, text_states, text_mask)
        ids, lm = self.target_tokens(actions, action_mask)
        P, D = prefix.shape[1], ids.shape[1]
        tok = self.embed(ids[:, :-1]) + self.pos[:, P: P + D - 1]
        x = torch.cat([prefix, tok], 1)
        kv = torch.cat([valid, torch.ones_like(ids[:, :-1], dtype=torch.bool)], 1)
        hidden = self.trunk(x, kv)[0]
        logits = self.head(hidden[:, P - 1:])  # position P-1 (BOS) predicts the first decoded token
        ce = F.cross_entropy(logits.float().reshape(-1, self.vocab_size), ids.reshape(-1), reduction="none")
        w = lm.float()
        if first_step_weight != 1:
            w[:, : self.config.action_dim] *= first_step_weight
        w = w.reshape(-1)
        loss = (ce * w).sum() / w.sum().clamp_min(1.0)
        aux = {}
        if state is not None:
            want = (prefix.shape[0], self.config.aux_state_dim)
            if tuple(state.shape) != want:
                raise ValueError(f"generalist forward: state has shape {tuple(state.shape)}, expected {want}")
            se = F.mse_loss(self.state_head(hidden[:, P - 1]).float(), state.to(hidden.device).float())
            loss = loss + self.config.aux_state_weight * se
            aux["state_aux_loss"] = se.detach()
        if not return_accuracy:
            return loss
        with torch.no_grad():
            act = lm & ~self.separator_positions().to(lm.device)[None]
            pred = logits[..., self.tokenizer.first_id:].argmax(-1) + self.tokenizer.first_id
            hit = (pred == ids) & act
            acc = hit.sum().float() / act.sum().clamp_min(1)
            A = self.config.action_dim
            first = hit[:, :A].sum().float() / act[:, :A].sum().clamp_min(1)
        return loss, {"token_accuracy": acc, "first_step_accuracy": first, **aux}

    def compute_loss(self, batch: dict, model: nn.Module | None = None) -> tuple[torch.Tensor, dict]:
        """See `Generalist.compute_loss`; the instruction goes through the frozen text encoder."""
        states, mask = self.encode_text(batch["instructions"])
        return (model or self)(batch["images"], states, mask, batch["actions"].to(self.device),
                               batch.get("action_mask"), return_accuracy=True,
                               first_step_weight=batch.get("first_step_weight", 1.0), state=batch.get("state"))

    # --- inference ----------------------------------------------------------------------------
    @torch.no_grad()
    def generate(self, images: dict, instructions: list[str], use_cache: bool = True) -> GeneralistOutput:
        """Greedy decoding. use_cache=False recomputes the whole sequence at every step (reference)."""
        states, mask = self.encode_text(instructions)
        return self.generate_from_text(images, states, mask, use_cache=use_cache)

    @torch.no_grad()
    def generate_from_text(self, images: dict, text_states: torch.Tensor, text_mask: torch.Tensor,
                           use_cache: bool = True) -> GeneralistOutput:
        prefix, valid = self.embed_prompt(images, text_states, text_mask)
        B, P, _ = prefix.shape
        sep = self.separator_positions().tolist()
        first = self.tokenizer.first_id
        logits, lat, cache = self.run(prefix, valid)
        prompt_lat = lat[:, : P - 1]  # image + text tokens (BOS excluded)
        next_logits = logits[:, -1]
        tokens, act_lat = [], []
        ones = torch.ones(B, 1, dtype=torch.bool, device=prefix.device)
        for j in range(self.decode_len):
            if sep[j]:
                tok = torch.full((B,), SEP_ID, dtype=torch.long, device=prefix.device)
            else:
                tok = next_logits[:, first:].argmax(-1) + first
            tokens.append(tok)
            e = self.embed(tok)[:, None] + self.pos[:, P + j: P + j + 1]
            valid = torch.cat([valid, ones], 1)
            if use_cache:
                logits, lat, cache = self.run(e, valid, cache)
                next_logits, h = logits[:, -1], lat[:, -1]
            else:
                seq = torch.cat([prefix, self.embed(torch.stack(tokens, 1)) + self.pos[:, P: P + j + 1]], 1)
                logits, lat, _ = self.run(seq, valid)
                next_logits, h = logits[:, -1], lat[:, -1]
            if not sep[j]:
                act_lat.append(h)
        ids = torch.stack(tokens, 1)
        action_ids = ids[:, ~self.separator_positions().to(ids.device)]
        actions = self.tokenizer.decode(action_ids).view(B, self.config.chunk_size, self.config.action_dim)
        latents = torch.cat([prompt_lat, torch.stack(act_lat, 1)], 1)
        latents_mask = torch.cat([valid[:, : P - 1], torch.ones(B, action_ids.shape[1], dtype=torch.bool,
                                                                device=ids.device)], 1)
        self.last_token_ids = ids
        return GeneralistOutput(actions=actions.float(), latents=latents.float(), latents_mask=latents_mask)

    def reinitialize(self, groups: list[str], seed: int = 0) -> int:
        """Give the `TINY_MODULE_GROUPS` named in `groups` the weights a fresh model of this config gets
        from `seed` (fine-tuning a pretrained generalist with some of its parts started anew);
        returns the number of parameters replaced."""
        unknown = sorted(set(groups) - set(TINY_MODULE_GROUPS))
        if unknown:
            raise ValueError(f"unknown module group(s) {unknown}; the groups are {sorted(TINY_MODULE_GROUPS)}")
        prefixes = tuple(p for g in groups for p in TINY_MODULE_GROUPS[g])
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            fresh = type(self)(self.config).state_dict()
        own = self.state_dict()
        replaced = {k: fresh[k].to(own[k].device, own[k].dtype) for k in own
                    if any(k == p or k.startswith(p + ".") for p in prefixes)}
        self.load_state_dict({**own, **replaced})
        return sum(v.numel() for v in replaced.values())

    # --- persistence (the policy directory belongs to GeneralistPolicy) ----------------------
    def save_weights(self, directory: Path, state_dict: dict[str, torch.Tensor] | None = None) -> dict:
        save_weights(state_dict if state_dict is not None else self, Path(directory) / WEIGHTS_NAME)
        return {}

    @classmethod
    def load(cls, config: TinyGeneralistConfig, directory: Path, saved: dict, device="cpu",
             trainable: bool = False) -> "TinyGeneralist":
        model = cls(config)
        load_weights(model, Path(directory) / WEIGHTS_NAME)
        return model.to(device)


MODEL_CLASS = TinyGeneralist
