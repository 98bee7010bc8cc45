"""Run an exported specialist (`robodual export`) on the robot: onnxruntime + numpy, no torch.

    from robodual_client.exported import ExportedPolicy   # pip install 'robodual-client[onnx]'
    policy = ExportedPolicy("artefacts/push", threads=1)
    policy.reset()
    while True:
        action = policy.select_action({"observation.state": q, "observation.images.top": rgb},
                                      "push the block")

One `select_action` is one control step of `SpecialistPolicy.select_action`: the state is
checked (shape, finite, float32), clipped into the range training covered and normalised; each
camera's uint8 (H, W, 3) image becomes float (3, S, S) in [0, 1] with the same antialiased
bilinear resize as torch's `F.interpolate(..., antialias=True)`; the instruction's text latents
come from the artefact's table (an instruction not exported is refused); the graph runs the
guided DDIM loop from fresh Gaussian noise; the chunk is un-normalised, checked for NaN/inf and,
as in training, temporally aggregated (w_i = exp(-m i), w_0 the oldest prediction) or executed
open-loop.

A dual artefact holds the specialist only: pass the generalist's newest output
(`generalist_actions` (k_g, A) bin centres in [-1, 1], `generalist_latents` (L, D),
`generalist_latents_mask` (L,)) and its `age` in ticks to every call.
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path

import numpy as np

#: The newest artefact layout this loader reads (`config.json["artefact_version"]`).
ARTEFACT_VERSION = 1
_F32_MAX = float(np.finfo(np.float32).max)


class NonFiniteAction(ValueError):
    """The graph produced NaN or inf: the action must not be executed (hold position)."""


# --- normalisation (robodual.data.stats.NormStats, numpy only) ----------------------------------
class _Norm:
    """`robodual.data.stats.NormStats.normalize` / `unnormalize`, numpy only."""

    def __init__(self, d: dict):
        self.mode = d.get("mode", "min_max")
        if self.mode not in ("min_max", "mean_std"):
            raise ValueError(f"normalisation mode {self.mode!r} is not 'min_max' or 'mean_std'")
        eps = float(d.get("eps", 1e-8))
        mn, mx = (np.asarray(d[k], np.float64) for k in ("min", "max"))
        rng = mx - mn
        self.const = rng < eps
        p = {"min": mn, "range": np.where(self.const, 1.0, rng), "center": (mn + mx) / 2.0,
             "mean": np.asarray(d["mean"], np.float64), "std": np.maximum(np.asarray(d["std"], np.float64), eps)}
        self.p = {k: v.astype(np.float32) for k, v in p.items()}

    def normalize(self, x: np.ndarray) -> np.ndarray:
        p = self.p
        if self.mode == "mean_std":
            return (x - p["mean"]) / p["std"]
        return np.where(self.const, np.float32(0), np.float32(2) * (x - p["min"]) / p["range"] - np.float32(1))

    def unnormalize(self, y: np.ndarray) -> np.ndarray:
        p = self.p
        if self.mode == "mean_std":
            return y * p["std"] + p["mean"]
        return np.where(self.const, p["center"], (y + np.float32(1)) / np.float32(2) * p["range"] + p["min"])


# --- images ---------------------------------------------------------------------------------------
def _resize_weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) weights of torch's antialiased bilinear resize along one axis (align_corners
    False), computed in float32 as its CPU kernel does, so results match it to float rounding."""
    f32 = np.float32
    scale = f32(n_in) / f32(n_out)
    support = scale if scale >= 1 else f32(1.0)
    inv = f32(1.0 / np.float64(scale)) if scale >= 1 else f32(1.0)
    w_all = np.zeros((n_out, n_in), np.float32)
    for i in range(n_out):
        center = f32(np.float64(scale) * (i + 0.5))
        lo = max(int(np.float64(center - support) + 0.5), 0)
        hi = min(int(np.float64(center + support) + 0.5), n_in)
        arg = ((np.arange(lo, hi, dtype=np.float32) - center).astype(np.float64) + 0.5) * np.float64(inv)
        w = np.maximum(f32(0), f32(1) - np.abs(arg.astype(np.float32)))
        total = f32(0)
        for v in w:  # sequential float32 sum, as the kernel
            total = f32(total + v)
        if total != 0:
            w_all[i, lo:hi] = w / total
    return w_all


class _Resizer:
    """`robodual.common.images.images_to_tensor` (torch's antialiased bilinear resize), numpy only."""

    def __init__(self):
        self._w: dict[tuple[int, int], np.ndarray] = {}

    def weights(self, n_in: int, n_out: int) -> np.ndarray:
        key = (n_in, n_out)
        if key not in self._w:
            if len(self._w) > 64:
                self._w.clear()
            self._w[key] = _resize_weights(n_in, n_out)
        return self._w[key]

    def __call__(self, image: np.ndarray, size: int) -> np.ndarray:
        """uint8 (H, W, C) -> float32 (C, size, size) in [0, 1] (width resized first, then height)."""
        x = np.ascontiguousarray(image.transpose(2, 0, 1)).astype(np.float32) / np.float32(255)
        h, w = x.shape[1:]
        if w != size:
            x = x @ self.weights(w, size).T
        if h != size:
            x = self.weights(h, size) @ x
        return np.ascontiguousarray(x, dtype=np.float32)


# --- temporal aggregation (robodual.specialist.aggregation.TemporalAggregator) ------------------
class _Aggregator:
    """`robodual.specialist.aggregation.TemporalAggregator`, numpy only."""

    def __init__(self, chunk_size: int, m: float):
        self.chunk_size, self.m = chunk_size, m
        self._chunks: deque[tuple[int, np.ndarray]] = deque()
        self.step = 0

    def reset(self) -> None:
        self._chunks.clear()
        self.step = 0

    def add(self, chunk: np.ndarray) -> None:
        self._chunks.append((self.step, chunk))

    def pop(self) -> np.ndarray:
        while self._chunks and self._chunks[0][0] + len(self._chunks[0][1]) <= self.step:
            self._chunks.popleft()
        preds = np.stack([c[self.step - s] for s, c in self._chunks])  # oldest first
        w = np.exp(-self.m * np.arange(len(preds)))
        self.step += 1
        return (w[:, None] * preds).sum(0) / w.sum()


# --- the policy -----------------------------------------------------------------------------------
class ExportedPolicy:
    """An artefact directory written by `robodual export`.

    threads: onnxruntime intra-op threads (default: onnxruntime's); seed: of the numpy generator
    that draws each step's initial noise; providers: onnxruntime execution providers (default CPU).
    """

    def __init__(self, path: str | Path, *, threads: int | None = None, seed: int | None = None,
                 providers: list[str] | None = None):
        self.path = Path(path)
        cfg_file = self.path / "config.json"
        if not cfg_file.is_file():
            raise FileNotFoundError(f"{str(self.path)!r} is not an exported policy (no config.json)")
        try:
            cfg = json.loads(cfg_file.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"corrupt {cfg_file}: {e}") from None
        if not isinstance(cfg, dict) or "artefact_version" not in cfg:
            raise ValueError(f"{cfg_file} is not an exported policy's config (no 'artefact_version'); "
                             "a policy checkpoint is exported with `robodual export`")
        if cfg.get("format") != "onnx":
            raise ValueError(f"{self.path}: format {cfg.get('format')!r}; this loader runs 'onnx' artefacts")
        if int(cfg["artefact_version"]) > ARTEFACT_VERSION:
            raise ValueError(f"{self.path}: artefact version {cfg['artefact_version']} is newer than this loader's "
                             f"{ARTEFACT_VERSION}; update robodual-client")
        self.config = cfg
        try:
            import onnxruntime as ort
        except ImportError:
            raise ImportError("ExportedPolicy needs onnxruntime: pip install 'robodual-client[onnx]'") from None
        so = ort.SessionOptions()
        so.log_severity_level = 3
        if threads is not None:
            so.intra_op_num_threads = int(threads)
            so.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(self.path / cfg["model_file"]), so,
                                            providers=providers or ["CPUExecutionProvider"])
        stats = json.loads((self.path / "normalization.json").read_text())
        self._state_norm = _Norm(stats[cfg["state_key"]])
        self._action_norm = _Norm(stats[cfg["action_key"]])
        g = cfg.get("generalist_action_stats")
        self._gen_norm = _Norm(stats[g]) if g else None
        clip = cfg.get("state_clip")
        self._clip = None if clip is None else (np.asarray(clip["low"], np.float64), np.asarray(clip["high"], np.float64))
        self._inputs = {i["name"]: i for i in cfg["inputs"]}
        self._text: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
        if cfg.get("text_latents_file"):
            with np.load(self.path / cfg["text_latents_file"], allow_pickle=False) as t:
                self._text = {str(s): (lat.astype(np.float32), m.astype(bool))
                              for s, lat, m in zip(t["instructions"], t["latents"], t["mask"])}
        self._resize = _Resizer()
        self.rng = np.random.default_rng(seed)
        self._aggregator = _Aggregator(cfg["chunk_size"], cfg["aggregation_m"])
        self._queue: list[np.ndarray] = []
        self.clipped_states = 0

    # --- what the policy expects ------------------------------------------------------------------
    @property
    def image_keys(self) -> list[str]:
        return [s["key"] for s in self.config["sensors"]]

    @property
    def state_key(self) -> str:
        return self.config["state_key"]

    @property
    def action_dim(self) -> int:
        return int(self.config["action_dim"])

    @property
    def proprio_dim(self) -> int:
        return int(self.config["proprio_dim"])

    @property
    def chunk_size(self) -> int:
        return int(self.config["chunk_size"])

    @property
    def image_size(self) -> int:
        """Camera image size the policy was trained on."""
        return int(self.config["camera_image_size"])

    @property
    def is_dual(self) -> bool:
        return self.config["policy_type"] == "dual"

    @property
    def instructions(self) -> list[str] | None:
        """The instructions the artefact holds text latents of (None: it reads none)."""
        return None if self._text is None else list(self._text)

    # --- one control step -------------------------------------------------------------------------
    def reset(self) -> None:
        self._aggregator.reset()
        self._queue = []

    def _state(self, obs: dict) -> np.ndarray:
        key, p = self.state_key, self.proprio_dim
        x = obs.get(key)
        kind = getattr(getattr(x, "dtype", None), "kind", None)
        if kind is None or kind not in "fiu" or tuple(np.shape(x)) != (p,):
            raise ValueError(f"obs[{key!r}] must be a numeric array of shape ({p},), got "
                             f"{getattr(x, 'dtype', type(x).__name__)} {tuple(np.shape(x)) if x is not None else ''}")
        v = np.asarray(x, dtype=np.float64)
        if not np.isfinite(v).all():
            raise ValueError(f"obs[{key!r}] holds NaN or inf")
        if (np.abs(v) > _F32_MAX).any():
            raise ValueError(f"obs[{key!r}] holds a value that does not fit in float32")
        if self._clip is not None:
            clipped = np.clip(v, *self._clip)
            self.clipped_states += int(not np.array_equal(clipped, v))
            v = clipped
        return self._state_norm.normalize(v.astype(np.float32))[None].astype(np.float32)

    def _image(self, obs: dict, sensor: dict) -> np.ndarray:
        key, c = sensor["key"], int(sensor["channels"])
        x = obs.get(key)
        if x is None:
            raise ValueError(f"obs is missing image {key!r} (uint8 array (H, W, {c}))")
        x = np.asarray(x)
        if x.dtype != np.uint8 or x.ndim != 3 or x.shape[-1] != c or min(x.shape[:2]) < 1 or max(x.shape[:2]) > 4096:
            raise ValueError(f"obs[{key!r}] must be a uint8 array (H, W, {c}) with 1 <= H, W <= 4096, "
                             f"got {x.dtype} {x.shape}")
        return self._resize(x, int(sensor["image_size"]))[None]

    def _latents(self, instruction, generalist_latents, generalist_latents_mask) -> tuple[np.ndarray, np.ndarray]:
        spec = self._inputs["latents"]["shape"]
        L, D = int(spec[1]), int(spec[2])
        if self._text is not None:
            if not isinstance(instruction, str) or instruction not in self._text:
                known = list(self._text)
                shown = ", ".join(repr(t) for t in known[:8]) + (", ..." if len(known) > 8 else "")
                raise ValueError(f"instruction {instruction!r} was not exported with this policy (its text encoder "
                                 f"is not in the artefact); it knows {len(known)}: {shown}. Re-export with "
                                 "`robodual export --instructions FILE` to add instructions")
            lat, mask = self._text[instruction]
        else:
            if generalist_latents is None:
                raise ValueError("a dual artefact needs the generalist's output: pass generalist_latents (L, D), "
                                 "generalist_latents_mask (L,) and generalist_actions (k_g, A)")
            lat = np.asarray(generalist_latents, dtype=np.float32)
            mask = np.ones(lat.shape[:1], bool) if generalist_latents_mask is None else \
                np.asarray(generalist_latents_mask, dtype=bool)
            if lat.ndim != 2 or lat.shape[1] != D or mask.shape != lat.shape[:1]:
                raise ValueError(f"generalist_latents must be (L, {D}) with a (L,) mask, got {lat.shape}, {mask.shape}")
            if lat.shape[0] > L:
                raise ValueError(f"generalist_latents has {lat.shape[0]} tokens; this artefact was exported for at "
                                 f"most {L} (re-export with --latent-tokens)")
            if lat.shape[0] < L:  # masked padding: attention gives it weight exactly 0
                lat = np.concatenate([lat, np.zeros((L - lat.shape[0], D), np.float32)])
                mask = np.concatenate([mask, np.zeros(L - mask.shape[0], bool)])
        return lat[None], mask[None]

    def _generalist_window(self, actions, age: int) -> tuple[np.ndarray, np.ndarray]:
        """The shifted window (robodual.policies.conditioning.shifted_window), in the specialist's
        action normalisation."""
        if actions is None:
            raise ValueError("a dual artefact needs generalist_actions (k_g, A), bin centres in [-1, 1]")
        k, A = self.chunk_size, self.action_dim
        a = np.asarray(actions, dtype=np.float32)
        if a.ndim != 2 or a.shape[1] != A or a.shape[0] < 1:
            raise ValueError(f"generalist_actions must be (k_g, {A}), got {a.shape}")
        if int(age) < 0:
            raise ValueError(f"age must be >= 0 ticks, got {age}")
        if self._gen_norm is not None:
            a = self._action_norm.normalize(self._gen_norm.unnormalize(a)).astype(np.float32)
        idx = int(age) + np.arange(k)
        mask = idx < a.shape[0]
        picked = a[np.minimum(idx, a.shape[0] - 1)] * mask[:, None].astype(np.float32)
        return picked[None].astype(np.float32), mask[None]

    def predict_chunk(self, obs: dict, instruction: str | None = None, *, generalist_actions=None,
                      generalist_latents=None, generalist_latents_mask=None, age: int = 0,
                      noise: np.ndarray | None = None, normalized: bool = False) -> np.ndarray:
        """The (k_s, A) chunk of this observation (un-normalised unless `normalized`).
        noise: the initial sample (k_s, A) (default: drawn from `self.rng`)."""
        if not isinstance(obs, dict):
            raise ValueError("the observation must be a map of feature key -> array")
        feed = {"proprio": self._state(obs)}
        for s in self.config["sensors"]:
            feed[s["input"]] = self._image(obs, s)
        if "latents" in self._inputs:
            feed["latents"], feed["latents_mask"] = self._latents(instruction, generalist_latents,
                                                                  generalist_latents_mask)
        if "generalist_actions" in self._inputs:
            feed["generalist_actions"], feed["generalist_actions_mask"] = self._generalist_window(generalist_actions, age)
        k, A = self.chunk_size, self.action_dim
        if noise is None:
            noise = self.rng.standard_normal((k, A), dtype=np.float32)
        noise = np.asarray(noise, dtype=np.float32).reshape(1, k, A)
        feed["noise"] = noise
        chunk = self.session.run(["actions"], feed)[0][0]
        if not normalized:
            chunk = self._action_norm.unnormalize(chunk.astype(np.float32)).astype(np.float32)
        if not np.isfinite(chunk).all():
            raise NonFiniteAction("the exported policy produced a non-finite action chunk; it must not be executed: "
                                  "hold position")
        return chunk

    def select_action(self, obs: dict, instruction: str | None = None, *, generalist_actions=None,
                      generalist_latents=None, generalist_latents_mask=None, age: int = 0,
                      noise: np.ndarray | None = None) -> np.ndarray:
        """The action (A,) for this tick (see the module doc). A dual artefact takes the
        generalist's newest output and its age in ticks."""
        if not self.config["temporal_aggregation"] and self._queue:
            return self._queue.pop(0)
        chunk = self.predict_chunk(obs, instruction, generalist_actions=generalist_actions,
                                   generalist_latents=generalist_latents,
                                   generalist_latents_mask=generalist_latents_mask, age=age, noise=noise)
        if self.config["temporal_aggregation"]:
            self._aggregator.add(chunk)
            return self._aggregator.pop()
        self._queue = list(chunk[1:])
        return chunk[0]
