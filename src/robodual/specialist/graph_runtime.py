"""The specialist's control step as one ONNX graph run by ONNX Runtime: the "ort" path of
`diffusion.sample` and the graph `robodual export` writes.

`ControlStep` is the traced function: normalised inputs -> the normalised chunk after every DDIM
step with classifier-free guidance, computed by specialist/inference.py's fast path. A graph
runtime runs it with fewer and fused kernels and no Python between ops, which at batch 1 is most
of a control step's time on a CPU (`bench specialist --inference ort` against `fast`).

`GraphSampler` is that graph compiled from one model's weights: what a `SpecialistPolicy` samples
with on a CPU ("auto" or "ort"; the policy compiles it on first use and again whenever its
weights change through it) and what `sample(..., inference="ort")` builds for one call. It
exports the graph per input signature on first use and keeps an ONNX Runtime session for each:

* the signature is the batch size, each input's shape, the guidance scale and interval, the scheduler's
  config and step count and the torch thread count; latent sequences are padded with masked
  tokens to the next power of two (>= 8), so instructions of different lengths share a graph;
* a sampler runs the weights it was compiled from and refuses to run once they changed (see
  `GraphSampler`): it is never found by a model's identity, so no call meets a stale graph;
* the exported file is kept on disk (`graph_cache_dir()`, at most `MAX_CACHED_GRAPHS` files),
  named by a hash of the weights' bytes, the signature and the torch and robodual versions, so
  a process that loads the same checkpoint again (an evaluation, a restarted server) skips the
  4-10 s export.

The graph computes the same function as the module code up to float rounding (graph passes
reorder sums): tests/test_graph_runtime.py bounds the difference at 1e-4 normalised units, the
tolerance `robodual export` checks, unguided, and at 5e-4 at guidance 3, which extrapolates each
step's rounding (on a randomized model; `robodual bench specialist` measured ~2e-6 on the presets).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
import threading
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..paths import user_cache_dir
from ..records import SpecialistCondition
from . import inference as _inference
from .configuration import SpecialistConfig, scheduler_class_name
from .guidance import denoising_loop, encode_branches, guided_steps, step_branches

OPSET = 18
#: Sessions kept per model (least recently used dropped first).
MAX_SESSIONS = 8
#: Exported graphs kept on disk (the least recently used removed first).
MAX_CACHED_GRAPHS = 32


def graph_cache_dir() -> Path | None:
    """Where exported graphs are kept: $ROBODUAL_GRAPH_CACHE ("" or "off": nowhere), else
    <user cache>/graphs (`robodual.paths.user_cache_dir`)."""
    env = os.environ.get("ROBODUAL_GRAPH_CACHE")
    if env is not None:
        return None if env.strip() in ("", "off") else Path(env)
    return user_cache_dir("graphs")


def graph_digest(weights: str, key: tuple) -> str:
    """A hash of everything an exported graph depends on: the weights' digest (`weights_digest`),
    the signature `key` (less the thread count, which is the session's, not the graph's) and the
    torch and robodual versions."""
    from .. import __version__

    return hashlib.sha256(f"robodual-graph-v2 {torch.__version__} {__version__} {weights} {key[:-1]!r}".encode()
                          ).hexdigest()


def _cached_export(step: nn.Module, args: tuple, digest: str, directory: Path | None):
    """The graph file for `digest`: the cached one, or exported now (and cached when it can be)."""
    if directory is not None:
        path = directory / f"{digest}.onnx"
        if path.is_file():
            os.utime(path)  # recently used
            return path, None
        try:
            directory.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=".export-", dir=directory))
        except OSError:
            directory = None  # not writable: export into a temporary directory only
    if directory is None:
        tmp = Path(tempfile.mkdtemp(prefix="robodual-graph-"))
    try:
        export_onnx(step, args, tmp / "control_step.onnx")
        if directory is None:
            return tmp / "control_step.onnx", tmp
        os.replace(tmp / "control_step.onnx", directory / f"{digest}.onnx")
    finally:
        if directory is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    graphs = sorted(directory.glob("*.onnx"), key=lambda p: p.stat().st_mtime)
    for old in graphs[:-MAX_CACHED_GRAPHS]:
        old.unlink(missing_ok=True)
    return directory / f"{digest}.onnx", None
#: Smallest latent bucket; longer sequences pad to the next power of two.
MIN_LATENT_BUCKET = 8

_log = logging.getLogger(__name__)


# --- the graph --------------------------------------------------------------------------------
class ControlStep(nn.Module):
    """The traced function: normalised inputs (in `input_names` order) -> normalised chunk.

    scheduler: the DDIM scheduler sampling uses; guidance_scale / num_inference_steps default to
    the config's (what an exported artefact bakes in); `sample_graph` passes the ones `sample`
    was called with.
    """

    def __init__(self, model: nn.Module, cfg: SpecialistConfig, scheduler, *, latents: bool, generalist_actions: bool,
                 guidance_scale: float | None = None, num_inference_steps: int | None = None):
        super().__init__()
        self.model, self.cfg = model, cfg
        self.sensors = [s.name for s in cfg.sensors] if cfg.use_sensors else []
        self.has_latents, self.has_gen = latents, generalist_actions
        self.guidance_scale = float(cfg.guidance_scale if guidance_scale is None else guidance_scale)
        # the same coefficients `sample` uses (DDIMSteps is bitwise diffusers' DDIM step)
        self.ddim = _inference.DDIMSteps(scheduler, num_inference_steps or cfg.num_inference_steps)
        # which steps are guided: fixed per graph (and part of its key), decided before tracing
        self.guided_steps = guided_steps(cfg, self.ddim.timesteps.tolist())

    @property
    def input_names(self) -> list[str]:
        names = ["proprio"] + [f"image_{i}" for i in range(len(self.sensors))]
        names += ["latents", "latents_mask"] if self.has_latents else []
        names += ["generalist_actions", "generalist_actions_mask"] if self.has_gen else []
        return names + ["noise"]

    def condition(self, proprio: torch.Tensor, *rest: torch.Tensor) -> tuple[SpecialistCondition, torch.Tensor]:
        it = iter(rest)
        cond = SpecialistCondition(proprio=proprio, images={k: next(it) for k in self.sensors})
        if self.has_latents:
            cond.latents, cond.latents_mask = next(it), next(it)
        if self.has_gen:
            cond.generalist_actions, cond.generalist_actions_mask = next(it), next(it)
        return cond, next(it)

    def forward(self, proprio: torch.Tensor, *rest: torch.Tensor) -> torch.Tensor:
        cond, x = self.condition(proprio, *rest)
        enc, use_cfg = encode_branches(self.model, cond, self.guidance_scale, fast=True)
        run = _inference.FastDenoiser(self.model, enc, self.ddim.timesteps, 2 if use_cfg else 1)
        # `sample`'s own loop (an unguided step traces the conditional rows alone)
        return denoising_loop(run, self.ddim.step, x, step_branches(use_cfg, self.guided_steps), self.guidance_scale)


def config_refusal(cfg: SpecialistConfig) -> str | None:
    """Why a specialist with this config has no graph (None: it can have one)."""
    if cfg.use_latents and cfg.latent_conditioning != "cross_attention":
        return (f"latent_conditioning is {cfg.latent_conditioning!r}; the graph covers the paper's cross-attention "
                "only")
    for s in cfg.sensors if cfg.use_sensors else []:
        if s.encoder != "vit":
            return (f"sensor {s.name!r} uses encoder={s.encoder!r} (a frozen Hugging Face model from "
                    f"{s.pretrained_path!r}), which is not traced into the graph; only encoder='vit' "
                    "sensors (trained with the specialist) are")
    if scheduler_class_name(cfg.noise_scheduler_type) != "DDIMScheduler":
        return (f"noise_scheduler_type is {cfg.noise_scheduler_type!r}; the graph unrolls the deterministic "
                "DDIM update (noise_scheduler_type 'DDIM'), and stochastic or multistep schedulers (DDPM, "
                "DPM-Solver, ...) are not traced")
    return None


def graph_refusal(model: nn.Module, scheduler=None) -> str | None:
    """Why this model (sampled with `scheduler`) has no graph (None: it can have one)."""
    cfg = getattr(model, "cfg", None)
    if not isinstance(cfg, SpecialistConfig):
        return f"{type(model).__name__} is not a SpecialistModel"
    reason = config_refusal(cfg)
    if reason is not None:
        return reason
    dtypes = {p.dtype for p in model.parameters()}
    if dtypes != {torch.float32}:
        return f"the model's weights are {sorted(str(d) for d in dtypes)}; the graph takes float32 weights"
    reason = _inference.supports(model, scheduler)
    if reason is not None:
        return f"the graph traces specialist/inference.py's fast path, which does not cover this model: {reason}"
    return None


def export_onnx(step: ControlStep, args: tuple, path: str | Path, exporter: str = "torchscript") -> None:
    """Write `step` traced on `args` to `path` (weights inside); a ValueError says what the
    exporter could not translate. exporter: "torchscript" (the tracer) or "dynamo" (torch.export,
    needs onnxscript)."""
    quiet = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript")]
    levels = [q.level for q in quiet]
    try:
        for q in quiet:
            q.setLevel(logging.ERROR)
        with warnings.catch_warnings(), torch.inference_mode(False), torch.no_grad():
            warnings.simplefilter("ignore")  # tracer and deprecation warnings: callers check the graph
            args = tuple(a.clone() for a in args)  # normal tensors even when the caller is in inference mode
            kwargs: dict[str, Any] = dict(input_names=step.input_names, output_names=["actions"],
                                          opset_version=OPSET, external_data=False)
            if exporter == "dynamo":
                # onnxscript's optimiser adds minutes and nothing onnxruntime's own graph passes miss
                torch.onnx.export(step, args, str(path), dynamo=True, optimize=False, verbose=False, **kwargs)
            else:
                torch.onnx.export(step, args, str(path), dynamo=False, **kwargs)
    except Exception as e:  # what the exporter cannot translate
        raise ValueError(f"torch.onnx ({exporter}) failed: {type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else ''}") from e
    finally:
        for q, lv in zip(quiet, levels):
            q.setLevel(lv)


def onnxruntime_available() -> bool:
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def new_session(path: str | Path, threads: int | None = None):
    """An ONNX Runtime CPU session with every graph optimisation, `threads` intra-op threads
    (default: torch's) and no spinning between runs (a control loop sleeps between ticks, and
    spinning threads would take the cores from the generalist worker beside it)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = int(threads or torch.get_num_threads())
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


# --- the compiled sampler ---------------------------------------------------------------------
def weights_version(model: nn.Module) -> tuple:
    """Changes whenever a parameter or buffer is replaced or modified in place through autograd's
    view of it (an optimiser step, `load_state_dict`); writes through `.data` do not change it."""
    return tuple((id(t), t._version) for t in (*model.parameters(), *model.buffers()))


def weights_digest(model: nn.Module) -> str:
    """A hash of every parameter's and buffer's bytes (with its name, dtype and shape)."""
    h = hashlib.sha256(b"robodual-weights-v1")
    for name, t in (*model.named_parameters(), *model.named_buffers()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name} {t.dtype} {tuple(t.shape)}".encode())
        h.update(t.view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def latent_bucket(n: int) -> int:
    b = MIN_LATENT_BUCKET
    while b < n:
        b *= 2
    return b


def _feeds(model: nn.Module, cond: SpecialistCondition, x: torch.Tensor) -> tuple[dict, list[torch.Tensor]]:
    """The graph's inputs for `cond` (latents padded to their bucket) and what decides the graph."""
    cfg = model.cfg
    B = cond.batch_size
    inputs = [cond.proprio.float()]
    for s in cfg.sensors if cfg.use_sensors else []:
        inputs.append(cond.images[s.name].float())
    has_latents = bool(cfg.use_latents and cond.latents is not None)
    if has_latents:
        lat = cond.latents.float()
        mask = cond.latents_mask if cond.latents_mask is not None else torch.ones(lat.shape[:2], dtype=torch.bool)
        L, bucket = lat.shape[1], latent_bucket(lat.shape[1])
        if bucket > L:
            lat = torch.cat([lat, lat.new_zeros(B, bucket - L, lat.shape[2])], dim=1)
            mask = torch.cat([mask.bool(), mask.new_zeros(B, bucket - L, dtype=torch.bool)], dim=1)
        inputs += [lat, mask.bool()]
    has_gen = bool(cfg.use_generalist_actions)
    if has_gen:  # an absent chunk is the model's own null: zeros, all masked
        k, A = cfg.chunk_size, cfg.action_dim
        if cond.generalist_actions is None:
            inputs += [torch.zeros(B, k, A), torch.zeros(B, k, dtype=torch.bool)]
        else:
            gmask = cond.generalist_actions_mask
            gmask = torch.ones(B, k, dtype=torch.bool) if gmask is None else gmask.bool()
            inputs += [cond.generalist_actions.float(), gmask]
    inputs.append(x.float())
    return {"latents": has_latents, "generalist_actions": has_gen}, inputs


def _scheduler_key(scheduler) -> str:
    """The scheduler's class and config: what decides the graph's step coefficients."""
    cls = type(scheduler)
    return f"{cls.__module__}.{cls.__qualname__} " + json.dumps(
        {k: v for k, v in dict(scheduler.config).items() if not k.startswith("_")}, sort_keys=True, default=str)


class GraphSampler:
    """The control step of one model, compiled from its weights as they are when this is made,
    run by ONNX Runtime: one session per input signature, least recently used dropped first.

    Every session runs the weights the sampler was compiled from, and nothing else:

    * making it hashes the weights' bytes (`weights_digest`); a later export for a new signature
      checks that hash first and refuses (ValueError) if the weights changed, so two signatures
      never run two different sets of weights;
    * `stale()` says whether a parameter or buffer was replaced or modified in place since (an
      optimiser step, `load_state_dict`); `sample` refuses a stale sampler.

    Its owner compiles a new one when it changes the weights: `SpecialistPolicy` does on
    `load_state_dict`, `set_sampling`, `to()` and `recompile()` (the last after writing weights
    through `.data`, which no version counter sees), and whenever `stale()`. A copy or a pickle of
    a sampler is an empty one for the same model, whose sessions are exported again (ONNX
    Runtime sessions and locks cannot be copied).

    Raises ValueError at construction when the model has no graph (`graph_refusal`).
    """

    def __init__(self, model: nn.Module, scheduler):
        reason = graph_refusal(model, scheduler)
        if reason is not None:
            raise ValueError(reason)
        if not onnxruntime_available():
            raise ValueError("onnxruntime is not installed (pip install onnxruntime)")
        self.model, self.scheduler = model, scheduler
        self.digest = weights_digest(model)
        self.version = weights_version(model)
        self.lock = threading.Lock()
        self.sessions: OrderedDict[tuple, Any] = OrderedDict()

    def __deepcopy__(self, memo) -> "GraphSampler":
        import copy

        return GraphSampler(copy.deepcopy(self.model, memo), copy.deepcopy(self.scheduler, memo))

    def __reduce__(self):
        return (GraphSampler, (self.model, self.scheduler))

    def stale(self) -> bool:
        """Whether a parameter or buffer changed (through autograd's view) since compiling."""
        return weights_version(self.model) != self.version

    def sample(self, cond: SpecialistCondition, x: torch.Tensor, *, guidance_scale: float | None = None,
               num_inference_steps: int | None = None) -> torch.Tensor:
        """The normalised chunk (B, k_s, A) from initial noise `x`.

        Raises ValueError when the graph cannot be built or run for this call (the caller decides
        whether to fall back), and when the weights changed since compiling.
        """
        if self.stale():
            raise ValueError("the specialist's weights changed since this graph sampler was compiled; "
                             "compile a new one")
        model, cfg = self.model, self.model.cfg
        scale = float(cfg.guidance_scale if guidance_scale is None else guidance_scale)
        steps = int(num_inference_steps or cfg.num_inference_steps)
        flags, inputs = _feeds(model, cond, x)
        threads = torch.get_num_threads()
        key = (tuple((tuple(t.shape), str(t.dtype)) for t in inputs), flags["latents"], flags["generalist_actions"],
               scale, tuple(cfg.guidance_interval), steps, _scheduler_key(self.scheduler), threads)
        with self.lock:
            sess = self.sessions.get(key)
            if sess is None:
                sess = self._session(key, flags, inputs, scale, steps, threads)
                self.sessions[key] = sess
                while len(self.sessions) > MAX_SESSIONS:
                    self.sessions.popitem(last=False)
            else:
                self.sessions.move_to_end(key)
        sess, names = sess
        wanted = {i.name for i in sess.get_inputs()}  # the tracer drops inputs the graph does not read
        feed = {n: t.detach().cpu().numpy() for n, t in zip(names, inputs) if n in wanted}
        out = sess.run(["actions"], feed)[0]
        return torch.from_numpy(out).to(x.dtype)

    def _session(self, key: tuple, flags: dict, inputs: list[torch.Tensor], scale: float, steps: int, threads: int):
        if weights_digest(self.model) != self.digest:
            raise ValueError("the specialist's weights were written (through .data) since this graph sampler was "
                             "compiled; compile a new one")
        step = ControlStep(self.model, self.model.cfg, self.scheduler, latents=flags["latents"],
                           generalist_actions=flags["generalist_actions"], guidance_scale=scale,
                           num_inference_steps=steps)
        # (not .eval(): that would switch the caller's model; the exporter traces in eval mode and
        # restores the mode, and `graph_refusal` has ruled out active dropout)
        args = tuple(t.detach() for t in inputs)
        path, scratch = _cached_export(step, args, graph_digest(self.digest, key), graph_cache_dir())
        try:
            sess = (new_session(path, threads), step.input_names)
        except Exception as e:  # onnxruntime's own errors are not ValueErrors
            path.unlink(missing_ok=True)  # a damaged cached file is exported again next time
            raise ValueError(f"onnxruntime could not load the graph: {type(e).__name__}: {e}") from e
        finally:
            if scratch is not None:
                shutil.rmtree(scratch, ignore_errors=True)
        _log.info("specialist graph exported for inputs %s", [tuple(t.shape) for t in inputs])
        return sess
