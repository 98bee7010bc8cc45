"""The specialist as a user-facing policy: normalisation, the one condition builder that training
and inference share, text conditioning, sampling, temporal aggregation, and save/load (through
`PreTrainedPolicy`)."""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from diffusers import DDIMScheduler
from torch import nn

from ..common.images import images_to_tensor
from ..common.text import TEXT_POOLINGS, TextEmbedder, pool_text_states, shared_text_embedder
from ..common.weights import load_weights, save_weights
from ..data.stats import NormStats
from ..records import GeneralistOutput, SpecialistCondition
from ..specialist.aggregation import TemporalAggregator
from ..specialist.configuration import SpecialistConfig
from ..specialist.diffusion import INFERENCE_MODES, make_scheduler, resolve_inference, sample, training_loss
from ..specialist.graph_runtime import GraphSampler, weights_version
from ..specialist.modeling import SpecialistModel
from ..specialist.sampling import SamplingOptions
from .conditioning import shifted_window
from .guard import check_action, check_observation, state_bounds
from .pretrained import WEIGHTS_NAME, PreTrainedPolicy



@dataclass
class SpecialistPolicyConfig:
    """What a specialist checkpoint holds besides the model's own config.

    Args:
        specialist: the DiT's config (`specialist.configuration`).
        state_key: dataset feature of the proprio state.
        action_key: dataset feature of the action.
        text_encoder_path: specialist-only: the frozen text encoder whose token states stand in for
            the generalist's latents (None: the bundled all-MiniLM-L6-v2).
        text_max_tokens: instruction tokens kept.
        text_pooling: specialist-only: what of the encoder's output the latents are (`common.text.
            TEXT_POOLINGS`): "tokens" (its token states), "mean" (its sentence embedding, one
            token) or "tokens+mean" (both); a dual policy's latents are the generalist's.
        temporal_aggregation: average the overlapping chunks of the last steps (paper, section 3.2)
            instead of executing each chunk open-loop.
        generalist_path: dual system: the generalist the specialist was trained with (a policy
            directory, never copied: a real VLA is many GB).
        generalist_fingerprint: a fingerprint of that generalist's files, checked on load.
        latency_max: the largest latency offset tau seen in training (None: no generalist).
        extra: free-form provenance (dataset, preset, data image size).
    """

    specialist: SpecialistConfig
    state_key: str = "observation.state"
    action_key: str = "action"
    text_encoder_path: str | None = None
    text_max_tokens: int = 32
    text_pooling: str = "tokens"
    temporal_aggregation: bool = True
    generalist_path: str | None = None
    generalist_fingerprint: str | None = None
    latency_max: int | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.specialist, SpecialistConfig):
            raise ValueError(f"specialist policy config: specialist must be a SpecialistConfig, got "
                             f"{type(self.specialist).__name__}")
        if self.text_max_tokens <= 0:
            raise ValueError(f"specialist policy config: text_max_tokens must be > 0, got {self.text_max_tokens}")
        if self.text_pooling not in TEXT_POOLINGS:
            raise ValueError(f"specialist policy config: text_pooling must be one of {TEXT_POOLINGS}, got "
                             f"{self.text_pooling!r}")
        if self.latency_max is not None and self.latency_max < 0:
            raise ValueError(f"specialist policy config: latency_max must be >= 0, got {self.latency_max}")

    @property
    def is_dual(self) -> bool:
        return self.generalist_path is not None

    @property
    def image_keys(self) -> list[str]:
        return [s.name for s in self.specialist.sensors]

    def to_dict(self) -> dict:
        return {
            "specialist": self.specialist.to_dict(),
            "state_key": self.state_key,
            "action_key": self.action_key,
            "text_encoder_path": self.text_encoder_path,
            "text_max_tokens": self.text_max_tokens,
            "text_pooling": self.text_pooling,
            "temporal_aggregation": self.temporal_aggregation,
            "generalist_path": self.generalist_path,
            "generalist_fingerprint": self.generalist_fingerprint,
            "latency_max": self.latency_max,
            "extra": self.extra,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "SpecialistPolicyConfig":
        d = {k: v for k, v in d.items() if k not in ("policy_type", "robodual_version", "format_version")}
        d["specialist"] = SpecialistConfig.from_dict(d["specialist"])
        return cls(**d)


class ControlState:
    """One episode's control state: the temporal-aggregation buffer, the open-loop queue, and the
    generator of the sampling noise (None: torch's global RNG). `SpecialistPolicy.select_actions`
    takes one per environment, so environments stepped together never share any of it."""

    def __init__(self, chunk_size: int, m: float):
        self.aggregator = TemporalAggregator(chunk_size, m)
        self.queue: list[np.ndarray] = []
        self.generator: torch.Generator | None = None

    def reset(self) -> None:
        """Forget the episode's actions (the noise generator runs on)."""
        self.aggregator.reset()
        self.queue = []

    def seed(self, seed: int | None, device: torch.device | str = "cpu") -> None:
        """Draw this episode's sampling noise from a generator seeded with `seed` (None: torch's
        global RNG), so an episode's actions do not depend on what ran before it."""
        self.generator = None if seed is None else torch.Generator(device=device).manual_seed(int(seed))


class BoundSpecialist:
    """A SpecialistPolicy acting on one `ControlState` (one of several environments): what a
    runtime of its own steps; everything else is the policy's."""

    def __init__(self, policy: "SpecialistPolicy", state: ControlState):
        self.policy, self.control_state = policy, state

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def reset(self) -> None:
        self.control_state.reset()

    def select_action(self, obs, instruction, generalist=None, age=0) -> np.ndarray:
        return self.policy.select_actions([obs], [instruction], [self.control_state], [generalist], [age])[0]


class _Compiled:
    """A policy's compiled graph (`GraphSampler`) and why building one failed, if it did (with the
    weights' version it failed for). Empty in a copy or a pickle: ONNX Runtime sessions cannot be
    copied, and a copy's weights may change apart from the original's."""

    def __init__(self):
        self.graph: GraphSampler | None = None
        self.failure: tuple[tuple, str] | None = None

    def __deepcopy__(self, memo) -> "_Compiled":
        return _Compiled()

    def __reduce__(self):
        return (_Compiled, ())


#: normalisation-stats key of the generalist's action space (its bins live in [-1, 1] of these).
GENERALIST_ACTION_STATS = "generalist.action"


class SpecialistPolicy(PreTrainedPolicy, nn.Module):
    """config + normalisation stats (feature key -> NormStats) + the DiT.

    inference: how sampling runs ("auto": on a CPU the control step as one ONNX graph in ONNX
    Runtime, else the fast path of `specialist.inference` when it covers the model and scheduler,
    else the plain module code; "ort"; "fast"; "eager": always the plain code). See
    `specialist.diffusion.sample`.

    The graph is a `GraphSampler` this policy compiles from its weights on first use. It is
    compiled again after `load_state_dict`, `set_sampling`, `to()` / dtype changes and any
    optimiser step or in-place change of a parameter; after writing weights through `.data`
    (which nothing can see), call `recompile()`. A copy or a pickle of the policy compiles its own.
    """

    policy_types = ("specialist", "dual")

    def __init__(self, config: SpecialistPolicyConfig, stats: dict[str, NormStats], inference: str = "auto"):
        nn.Module.__init__(self)
        for key in (config.action_key, config.state_key):
            if key not in stats:
                raise ValueError(f"normalisation stats are missing {key!r}")
        if inference not in INFERENCE_MODES:
            raise ValueError(f"inference must be one of {INFERENCE_MODES}, got {inference!r}")
        self.config = config
        self.stats = stats
        self.model = SpecialistModel(config.specialist)
        self._compiled = _Compiled()
        self.set_sampling(SamplingOptions(inference=inference))
        self._text: TextEmbedder | None = None
        self.control_state = self.new_state()  # what select_action acts on (one environment)
        self.clipped_states = 0  # control steps whose state was clipped into the trained range

    # --- the Policy protocol ------------------------------------------------------------------
    @property
    def kind(self) -> str:
        return "dual" if self.config.is_dual else "specialist"

    def policy_type(self) -> str:
        return self.kind

    @property
    def image_keys(self) -> list[str]:
        return self.config.image_keys

    @property
    def action_dim(self) -> int:
        return self.config.specialist.action_dim

    @property
    def proprio_dim(self) -> int | None:
        return self.config.specialist.proprio_dim

    @property
    def chunk_size(self) -> int:
        return int(self.config.specialist.chunk_size)

    @property
    def state_key(self) -> str:
        return self.config.state_key

    @property
    def image_size(self) -> int:
        """Camera image size the policy was trained on (what the simulator should render)."""
        return int(self.config.extra.get("image_size") or self.config.specialist.sensors[0].image_size)

    @property
    def device(self) -> torch.device:
        return self.model.register.device

    @property
    def guidance_scale(self) -> float:
        """The scale sampling uses (the checkpoint's unless `set_sampling` overrode it)."""
        return float(self.model.cfg.guidance_scale)

    def set_sampling(self, options: SamplingOptions) -> None:
        """Sample with `options` from now on (deploy time: evaluation, serving, export): their set
        fields override the checkpoint's, which `config` keeps unchanged (it is what is saved).
        The model samples from a copy of its config with the options applied."""
        if not isinstance(options, SamplingOptions):
            raise ValueError(f"set_sampling takes SamplingOptions, got {type(options).__name__}")
        cfg = options.apply_to(self.config.specialist)  # validated before anything changes
        self.sampling = options
        self.model.cfg = cfg
        self.scheduler = make_scheduler(cfg)
        self.recompile()

    # --- the compiled graph -------------------------------------------------------------------
    def recompile(self) -> None:
        """Drop the compiled graph; the next control step compiles it from the current weights."""
        self._compiled = _Compiled()

    def load_state_dict(self, *args, **kwargs):
        out = super().load_state_dict(*args, **kwargs)
        self.recompile()
        return out

    def _apply(self, fn, *args, **kwargs):  # .to(), .float(), .cuda(), ...
        out = super()._apply(fn, *args, **kwargs)
        if "_compiled" in self.__dict__:
            self.recompile()
        return out

    def _graph_sample(self, cond: SpecialistCondition, generator, noise) -> torch.Tensor | None:
        """The chunk through the compiled graph, or None when this call takes another path."""
        if resolve_inference(self.model, self.scheduler, self.inference, cond) != "ort":
            return None
        c = self._compiled
        if c.failure is not None and c.failure[0] == weights_version(self.model):
            return None  # the graph could not be built for these weights: the fast path, warned once
        try:
            if c.graph is None or c.graph.stale():
                c.graph = GraphSampler(self.model, self.scheduler)
            cfg = self.model.cfg
            x = noise if noise is not None else torch.randn(
                cond.batch_size, cfg.chunk_size, cfg.action_dim, generator=generator, device=cond.proprio.device)
            return c.graph.sample(cond, x)
        except ValueError as e:
            if self.inference == "ort":
                raise
            c.graph, c.failure = None, (weights_version(self.model), str(e))
            warnings.warn(f"specialist sampling runs specialist/inference.py's fast path: the ONNX graph could "
                          f"not be built ({e}). Pass inference='fast' to choose it explicitly.", stacklevel=3)
            return None

    @property
    def inference(self) -> str:
        return self.sampling.inference

    @inference.setter
    def inference(self, mode: str) -> None:
        self.set_sampling(dataclasses.replace(self.sampling, inference=mode))

    # --- conditioning: the one builder of training and inference ------------------------------
    def generalist_actions_to_specialist(self, actions: torch.Tensor) -> torch.Tensor:
        """Generalist bin centres (normalised by the generalist's stats) -> the specialist's action
        normalisation, so the two may be trained on data with different ranges."""
        g = self.stats.get(GENERALIST_ACTION_STATS)
        if g is None:
            return actions
        return self.stats[self.config.action_key].normalize(g.unnormalize(actions.float()))

    @property
    def text(self) -> TextEmbedder:
        if self._text is None:
            self._text = shared_text_embedder(self.config.text_encoder_path, self.config.text_max_tokens)
        return self._text

    def text_latents(self, instructions: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        lat, mask = pool_text_states(*self.text.encode(instructions), self.config.text_pooling)
        return lat.to(self.device), mask.to(self.device)

    def build_condition(
        self,
        state: torch.Tensor,
        images: dict[str, torch.Tensor | np.ndarray],
        instructions: list[str] | None = None,
        generalist: GeneralistOutput | None = None,
        age: int | torch.Tensor = 0,
    ) -> SpecialistCondition:
        """The specialist's condition, for a control step and for a training batch alike.

        state: raw (B, P); images: key -> uint8 (B, H, W, C), or float (B, C, S, S) in [0, 1]
        (augmented in training); instructions: B strings, encoded as latents when there is no
        generalist; generalist: its output for the frame it saw, `age` ticks (an int, or (B,) per
        sample in training) before this one; its actions enter through the shifted window.
        """
        cfg = self.config.specialist
        if state.shape[-1] != cfg.proprio_dim:
            raise ValueError(f"{self.config.state_key} has dim {state.shape[-1]}, the policy expects {cfg.proprio_dim}")
        imgs = {}
        for s in cfg.sensors if cfg.use_sensors else []:
            if s.name not in images:
                raise KeyError(f"observation is missing {s.name!r}; the policy needs {self.image_keys}")
            imgs[s.name] = images_to_tensor(images[s.name], s.image_size, self.device)
        cond = SpecialistCondition(
            proprio=self.stats[self.config.state_key].normalize(state.to(self.device).float()), images=imgs
        )
        if generalist is not None:
            cond.latents, cond.latents_mask = generalist.latents.to(self.device), generalist.latents_mask.to(self.device)
            acts = self.generalist_actions_to_specialist(generalist.actions.to(self.device))
            acts, mask = shifted_window(acts, age, cfg.chunk_size)
            cond.generalist_actions, cond.generalist_actions_mask = acts, mask
        elif cfg.use_latents and instructions is not None:
            cond.latents, cond.latents_mask = self.text_latents(instructions)
        return cond

    # --- training -----------------------------------------------------------------------------
    def compute_loss(
        self, batch: dict, generator: torch.Generator | None = None, model: nn.Module | None = None
    ) -> tuple[torch.Tensor, dict]:
        """Denoising loss of a batch: "state" (B, P) raw, "actions" (B, k_s, A) raw, "action_mask"
        (B, k_s), "images" (as `build_condition` takes them), and "instructions" (B strings) or
        "generalist" (a GeneralistOutput) with "age" ((B,) ticks). `model`: the module to call
        (the DiT, or a DistributedDataParallel wrapper of it)."""
        cond = self.build_condition(batch["state"], batch["images"], batch.get("instructions"),
                                    batch.get("generalist"), batch.get("age", 0))
        actions = self.stats[self.config.action_key].normalize(batch["actions"].to(self.device))
        loss = training_loss(
            model or self.model, self.config.specialist, self.scheduler, actions, cond, batch.get("action_mask"), generator
        )
        return loss, {}

    # --- inference ----------------------------------------------------------------------------
    def new_state(self) -> ControlState:
        """A fresh control state for one environment (see `select_actions`)."""
        return ControlState(self.config.specialist.chunk_size, self.config.specialist.aggregation_m)

    def bind(self, state: ControlState | None = None) -> BoundSpecialist:
        """This policy on its own control state (default: a new one)."""
        return BoundSpecialist(self, state or self.new_state())

    @property
    def aggregator(self) -> TemporalAggregator:
        return self.control_state.aggregator

    def reset(self) -> None:
        self.control_state.reset()

    def seed_noise(self, seed: int | None) -> None:
        """Seed the sampling noise of `select_action` (None: torch's global RNG, the default)."""
        self.control_state.seed(seed, self.device)

    @torch.no_grad()
    def predict_chunk(self, cond: SpecialistCondition, generator: torch.Generator | None = None,
                      noise: torch.Tensor | None = None) -> torch.Tensor:
        """Un-normalised action chunk (B, k_s, A); `noise`: the initial sample (B, k_s, A)."""
        x = self._graph_sample(cond, generator, noise)
        if x is None:
            inference = "auto" if self.inference == "ort" else self.inference
            x = sample(self.model, self.scheduler, cond, generator=generator, inference=inference, noise=noise)
        return self.stats[self.config.action_key].unnormalize(x.float())

    @torch.no_grad()
    def select_action(
        self, obs: dict[str, np.ndarray], instruction: str,
        generalist: GeneralistOutput | None = None, age: int = 0,
    ) -> np.ndarray:
        return self.select_actions([obs], [instruction], [self.control_state], [generalist], [age])[0]

    def _state_row(self, obs: dict[str, np.ndarray]) -> torch.Tensor:
        # refused: missing or malformed cameras, a state that is NaN/inf or beyond float32; clipped
        # (and counted in `clipped_states`): a finite state outside the range training covered
        check_observation(self, obs, state_margin=math.inf)
        state = np.asarray(obs[self.config.state_key], dtype=np.float64)
        bounds = state_bounds(self)
        if bounds is not None and bounds[0].shape == state.shape:
            clipped = np.clip(state, *bounds)
            self.clipped_states += int(not np.array_equal(clipped, state))
            state = clipped
        return torch.as_tensor(state.astype(np.float32))

    @torch.no_grad()
    def select_actions(
        self, observations: list[dict[str, np.ndarray]], instructions: list[str], states: list[ControlState],
        generalists: list[GeneralistOutput | None] | None = None, ages: list[int] | None = None,
    ) -> list[np.ndarray]:
        """One control step of several environments at once, one `ControlState` each (their
        buffers and noise generators stay separate): the chunks of all environments that need one
        are sampled as one batch. Each environment's initial noise comes from its own state's
        generator, so its actions equal those of `select_action` on that environment alone up to
        float rounding of the batched model (schedulers that draw noise in their steps, unlike
        DDIM, sample each environment on its own). `generalists` / `ages`: per environment."""
        n = len(observations)
        generalists = generalists or [None] * n
        ages = ages or [0] * n
        if not len(instructions) == len(states) == len(generalists) == len(ages) == n:
            raise ValueError("select_actions: one instruction, state, generalist output and age per observation")
        actions: list[np.ndarray | None] = [None] * n
        todo = []
        for i, st in enumerate(states):
            if not self.config.temporal_aggregation and st.queue:
                actions[i] = st.queue.pop(0)
            else:
                todo.append(i)
        if not todo:
            return actions
        if (generalists[todo[0]] is not None) != all(generalists[i] is not None for i in todo):
            raise ValueError("select_actions: either every environment has a generalist output or none")
        rows = [todo] if isinstance(self.scheduler, DDIMScheduler) or len(todo) == 1 else [[i] for i in todo]
        for idx in rows:
            state = torch.stack([self._state_row(observations[i]) for i in idx])
            images = {k: np.stack([np.asarray(observations[i][k]) for i in idx]) for k in self.image_keys}
            gen = _cat_outputs([generalists[i] for i in idx]) if generalists[idx[0]] is not None else None
            age = ages[idx[0]] if len(idx) == 1 else torch.as_tensor([ages[i] for i in idx])
            cond = self.build_condition(state, images, [instructions[i] for i in idx], gen, age)
            gens = [states[i].generator for i in idx]
            noise = None
            if any(g is not None for g in gens) or len(idx) > 1:
                dtype = next(self.model.parameters()).dtype
                cfg = self.config.specialist
                noise = torch.cat([torch.randn(1, cfg.chunk_size, cfg.action_dim, generator=g, device=self.device,
                                               dtype=dtype) for g in gens])
            extra = {} if noise is None else {"noise": noise}  # None: the one-environment call, as before
            chunks = self.predict_chunk(cond, generator=gens[0] if len(idx) == 1 else None, **extra).cpu().numpy()
            for j, i in enumerate(idx):
                # a non-finite chunk is refused before it reaches the aggregation buffer
                chunk = check_action(chunks[j])
                if self.config.temporal_aggregation:
                    states[i].aggregator.add(chunk)
                    actions[i] = states[i].aggregator.pop()
                else:
                    states[i].queue = list(chunk[1:])
                    actions[i] = chunk[0]
        return actions

    # --- persistence --------------------------------------------------------------------------
    def config_dict(self) -> dict:
        return self.config.to_dict()

    def _save_weights(self, directory: Path, state_dict: dict[str, torch.Tensor] | None) -> None:
        save_weights(state_dict if state_dict is not None else self.model, directory / WEIGHTS_NAME)

    @classmethod
    def _from_checkpoint(cls, d: Path, raw: dict, stats: dict[str, NormStats], device,
                         inference: str = "auto") -> "SpecialistPolicy":
        config = SpecialistPolicyConfig.from_dict(raw)
        policy = cls(config, stats, inference=inference)
        load_weights(policy.model, d / WEIGHTS_NAME)
        return policy.to(device).eval()


def _cat_outputs(outs: list[GeneralistOutput]) -> GeneralistOutput:
    """Batch-of-one generalist outputs -> one batch (latents padded to the longest, masked)."""
    if len(outs) == 1:
        return outs[0]
    width = max(o.latents.shape[1] for o in outs)

    def pad(x: torch.Tensor, value) -> torch.Tensor:
        extra = width - x.shape[1]
        if not extra:
            return x
        return torch.cat([x, x.new_full((x.shape[0], extra, *x.shape[2:]), value)], dim=1)

    return GeneralistOutput(
        actions=torch.cat([o.actions for o in outs]),
        latents=torch.cat([pad(o.latents, 0) for o in outs]),
        latents_mask=torch.cat([pad(o.latents_mask, False) for o in outs]),
        tick=outs[0].tick,
    )
