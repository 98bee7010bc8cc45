"""Export a specialist's control step for deployment: an ONNX graph plus what a small numpy
loader (`robodual_client.exported.ExportedPolicy`) needs to run it without torch.

The graph is the neural part of one control step at batch 1, fixed shapes:

    inputs   proprio (1, P) normalised state; image_<i> (1, C, S, S) float in [0, 1] per sensor,
             already at the sensor's size; latents (1, L, D) + latents_mask (1, L) bool when the
             model reads latents (the instruction's text embedding for a specialist-only policy,
             the generalist's latents for a dual one); generalist_actions (1, k_s, A) +
             generalist_actions_mask (1, k_s) bool for a dual policy (already shifted and in the
             specialist's normalisation); noise (1, k_s, A), the initial sample
    output   actions (1, k_s, A): the normalised chunk after all `num_inference_steps` DDIM steps
             with classifier-free guidance at the checkpoint's scale, the function
             `specialist.diffusion.sample` computes

Outside the graph, in the loader (numpy): state clipping and normalisation, uint8 -> float
images with the antialiased bilinear resize of `common.images.images_to_tensor`, the text latents
(a table exported here, keyed by instruction), the generalist's shifted window, un-normalisation
and temporal aggregation. An artefact directory holds::

    model.onnx               the graph (weights inside)
    config.json              {"format": "onnx", "artefact_version", "robodual_version", keys, sizes, ...}
    normalization.json       feature key -> NormStats.to_dict() (state, action, generalist.action)
    text_latents.npz         specialist-only: instructions (N,) str, latents (N, L, D), mask (N, L)

Refused, with a ValueError saying why: sensors with encoder "hf" (a frozen Hugging Face model,
not traced into the graph), schedulers other than DDIM (the graph unrolls DDIM's deterministic
update), and models the fast inference path does not cover (hooks, replaced modules).
"""

from __future__ import annotations

import copy
import importlib.util
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from .. import __version__
from ..atomic import atomic_directory, json_default
from ..specialist.diffusion import make_scheduler, sample
from ..specialist.graph_runtime import OPSET, ControlStep, config_refusal, export_onnx, graph_refusal, new_session
from .guard import check_instruction, state_bounds
from .pretrained import read_policy_config, resolve_policy_dir
from .specialist_policy import GENERALIST_ACTION_STATS, SpecialistPolicy, SpecialistPolicyConfig

FORMATS = ("onnx",)
#: "dynamo": torch.export-based (torch's default, needs onnxscript); "torchscript": the legacy
#: tracer (deprecated by torch, about 4x faster to export; the same graph for this model).
EXPORTERS = ("dynamo", "torchscript")
#: Bumped when the artefact layout changes; the loader refuses versions newer than it knows.
ARTEFACT_VERSION = 1
MODEL_NAME = "model.onnx"
CONFIG_NAME = "config.json"
STATS_NAME = "normalization.json"
TEXT_LATENTS_NAME = "text_latents.npz"
#: Largest |exported - eager| (normalised action units) accepted by the check after export.
DEFAULT_TOLERANCE = 1e-4


# --- what can be exported ---------------------------------------------------------------------
def export_refusal(policy: SpecialistPolicy) -> str | None:
    """Why `policy` cannot be exported (None: it can)."""
    return graph_refusal(policy.model, make_scheduler(policy.config.specialist))


def _refuse(reason: str | None) -> None:
    if reason is not None:
        raise ValueError(f"cannot export this specialist: {reason}")


def _example_inputs(step: ControlStep, latent_tokens: int | None, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Fixed, non-trivial inputs: some latent tokens and generalist steps masked out."""
    cfg = step.cfg
    g = torch.Generator().manual_seed(seed)
    k, A = cfg.chunk_size, cfg.action_dim
    args = [torch.randn(1, cfg.proprio_dim, generator=g).clamp(-1, 1)]
    args += [torch.rand(1, s.channels, s.image_size, s.image_size, generator=g)
             for s in (cfg.sensors if cfg.use_sensors else [])]
    if step.has_latents:
        L = int(latent_tokens)
        mask = torch.zeros(1, L, dtype=torch.bool)
        mask[:, : max(1, (2 * L) // 3)] = True
        args += [torch.randn(1, L, cfg.latent_dim, generator=g), mask]
    if step.has_gen:
        mask = torch.zeros(1, k, dtype=torch.bool)
        mask[:, : max(1, k // 2)] = True
        args += [(torch.rand(1, k, A, generator=g) * 2 - 1) * mask[..., None], mask]
    return (*args, torch.randn(1, k, A, generator=g))


def _onnx_export(step: ControlStep, args: tuple, path: Path, exporter: str) -> None:
    try:
        export_onnx(step, args, path, exporter)
    except ValueError as e:
        raise ValueError(f"cannot export this specialist: {e}") from e


def _check_graph(path: Path, step: ControlStep, args: tuple, tolerance: float) -> float:
    """Run the exported graph on `args` and compare with the plain module code (eager sampling)."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        raise ValueError("checking the export needs onnxruntime: pip install 'robodual[export]'") from None
    sess = new_session(path)
    feed = {n: a.numpy() for n, a in zip(step.input_names, args)}
    got = sess.run(["actions"], feed)[0]
    cond, noise = step.condition(*args)
    ref = sample(step.model, make_scheduler(step.cfg), cond, noise=noise, inference="eager").numpy()
    err = float(np.abs(got - ref).max())
    if not err <= tolerance:
        raise ValueError(f"the exported graph's chunk differs from the eager policy's by {err:.3g} (normalised) on "
                         f"the check inputs, above the tolerance {tolerance:g}; refusing to write the artefact")
    return err


# --- instructions -----------------------------------------------------------------------------
def read_instructions(path: str | Path) -> list[str]:
    """A JSON list of instruction strings (the `--instructions` file)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"instructions file {str(path)!r} does not exist") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"instructions file {path}: not JSON ({e})") from None
    if not isinstance(data, list) or not all(isinstance(t, str) for t in data):
        raise ValueError(f"instructions file {path}: expected a JSON list of strings")
    return data


def default_instructions(config: SpecialistPolicyConfig) -> list[str] | None:
    """The tasks of the dataset the checkpoint was trained on (`extra["dataset"]`), if it is here."""
    root = config.extra.get("dataset")
    if not root or not Path(root).is_dir():
        return None
    from ..data import LeRobotDataset

    try:
        return list(LeRobotDataset(root).tasks)
    except Exception:  # a moved or partial dataset: the caller asks for --instructions
        return None


def _text_table(policy: SpecialistPolicy, instructions: list[str]) -> dict[str, np.ndarray]:
    texts = list(dict.fromkeys(check_instruction(t) for t in instructions))
    lat, mask = policy.text_latents(texts)
    return {"instructions": np.asarray(texts, dtype=str), "latents": lat.float().cpu().numpy(),
            "mask": mask.bool().cpu().numpy()}


def _generalist_latent_tokens(config: SpecialistPolicyConfig) -> int:
    """The latent length of the dual policy's generalist, measured with one `generate` (tiny
    backend only: its length is fixed; an hf VLA's depends on the prompt)."""
    ask = ("a dual export needs latent_tokens (--latent-tokens N): the longest generalist latent sequence the "
           "artefact accepts (shorter ones are padded with masked tokens)")
    try:
        from .generalist_policy import GeneralistPolicy

        gdir = resolve_policy_dir(config.generalist_path)
        if read_policy_config(gdir).get("backend", "tiny") != "tiny":
            raise ValueError("not the tiny backend")
        gen = GeneralistPolicy.from_pretrained(gdir).generalist.eval()
        s = int(gen.config.image_size)
        images = {k: torch.zeros(1, s, s, 3, dtype=torch.uint8) for k in gen.config.image_keys}
        with torch.no_grad():
            return int(gen.generate(images, ["pick up the object"]).latents.shape[1])
    except Exception as e:
        raise ValueError(f"{ask}; it could not be measured from the generalist ({type(e).__name__}: {e})") from None


# --- export -----------------------------------------------------------------------------------
def export_policy(
    policy,
    out: str | Path,
    *,
    format: str = "onnx",
    instructions: list[str] | None = None,
    latent_tokens: int | None = None,
    exporter: str = "dynamo",
    tolerance: float = DEFAULT_TOLERANCE,
    source: str | Path | None = None,
) -> Path:
    """Write the deployment artefact of a specialist-only or dual SpecialistPolicy (or a DualPolicy's
    specialist) to `out`, atomically. Returns `out`.

    instructions: specialist-only policies that read latents: the instructions whose text latents
    the artefact holds (default: the training dataset's tasks); others are refused at run time.
    latent_tokens: dual policies: the generalist latent length of the graph (default: measured
    from a tiny generalist). After export the graph is run on fixed inputs and compared with eager
    sampling; a difference above `tolerance` (normalised units) refuses the artefact.
    """
    if format not in FORMATS:
        raise ValueError(f"export format {format!r} is not supported; supported: {list(FORMATS)}")
    if exporter not in EXPORTERS:
        raise ValueError(f"exporter must be one of {EXPORTERS}, got {exporter!r}")
    missing = [m for m in ("onnx", "onnxruntime") + (("onnxscript",) if exporter == "dynamo" else ())
               if importlib.util.find_spec(m) is None]
    if missing:
        raise ValueError(f"export needs {', '.join(missing)}: pip install 'robodual[export]'")
    policy = getattr(policy, "specialist", policy)
    if not isinstance(policy, SpecialistPolicy):
        raise ValueError(f"export takes a specialist or dual policy, got a {type(policy).__name__}; a generalist-only "
                         "policy (a VLA) is not exported")
    _refuse(export_refusal(policy))
    pcfg = policy.config
    cfg = copy.deepcopy(pcfg.specialist)
    has_latents = cfg.use_latents
    has_gen = pcfg.is_dual and cfg.use_generalist_actions
    table = None
    if has_latents and not pcfg.is_dual:
        instructions = default_instructions(pcfg) if instructions is None else instructions
        if not instructions:
            raise ValueError("a specialist-only export needs the instructions whose text latents the artefact holds "
                             "(--instructions FILE, a JSON list); the training dataset's tasks were not found")
        table = _text_table(policy, instructions)
        latent_tokens = int(table["latents"].shape[1])
    elif has_latents:
        latent_tokens = _generalist_latent_tokens(pcfg) if latent_tokens is None else int(latent_tokens)
        if latent_tokens < 1:
            raise ValueError(f"latent_tokens must be >= 1, got {latent_tokens}")
    else:
        latent_tokens = None

    model = copy.deepcopy(policy.model).float().cpu().eval()
    step = ControlStep(model, cfg, make_scheduler(cfg), latents=has_latents, generalist_actions=has_gen).eval()
    args = _example_inputs(step, latent_tokens)
    stats_keys = [pcfg.state_key, pcfg.action_key] + ([GENERALIST_ACTION_STATS] if
                                                      GENERALIST_ACTION_STATS in policy.stats else [])
    bounds = state_bounds(policy)
    out = Path(out)
    t0 = time.perf_counter()
    with atomic_directory(out) as tmp:
        _onnx_export(step, args, tmp / MODEL_NAME, exporter)
        err = _check_graph(tmp / MODEL_NAME, step, args, tolerance)
        inputs = [{"name": n, "shape": list(a.shape), "dtype": "bool" if a.dtype == torch.bool else "float32"}
                  for n, a in zip(step.input_names, args)]
        config = {
            "format": format,
            "artefact_version": ARTEFACT_VERSION,
            "robodual_version": __version__,
            "exporter": exporter,
            "opset": OPSET,
            "torch_version": torch.__version__,
            "policy_type": policy.kind,
            "source": None if source is None else str(source),
            "model_file": MODEL_NAME,
            "inputs": inputs,
            "outputs": [{"name": "actions", "shape": [1, cfg.chunk_size, cfg.action_dim], "dtype": "float32"}],
            "state_key": pcfg.state_key,
            "action_key": pcfg.action_key,
            "action_dim": cfg.action_dim,
            "proprio_dim": cfg.proprio_dim,
            "chunk_size": cfg.chunk_size,
            "camera_image_size": policy.image_size,
            "sensors": [{"key": s.name, "input": f"image_{i}", "channels": s.channels, "image_size": s.image_size}
                        for i, s in enumerate(cfg.sensors if cfg.use_sensors else [])],
            "latents": None if not has_latents else {
                "source": "generalist" if pcfg.is_dual else "text", "tokens": latent_tokens, "dim": cfg.latent_dim},
            "text_latents_file": TEXT_LATENTS_NAME if table is not None else None,
            "text_encoder_path": pcfg.text_encoder_path,
            "text_max_tokens": pcfg.text_max_tokens,
            "text_pooling": pcfg.text_pooling,
            "generalist_actions": has_gen,
            "generalist_action_stats": GENERALIST_ACTION_STATS if GENERALIST_ACTION_STATS in policy.stats else None,
            "generalist_path": pcfg.generalist_path,
            "generalist_fingerprint": pcfg.generalist_fingerprint,
            "latency_max": pcfg.latency_max,
            "guidance_scale": float(cfg.guidance_scale),
            "guidance_interval": list(cfg.guidance_interval),
            "guided_conditions": list(cfg.guided_conditions),
            "num_inference_steps": cfg.num_inference_steps,
            "noise_scheduler_type": cfg.noise_scheduler_type,
            "timestep_spacing": cfg.timestep_spacing,
            "prediction_type": cfg.prediction_type,
            "temporal_aggregation": bool(pcfg.temporal_aggregation),
            "aggregation_m": float(cfg.aggregation_m),
            "state_clip": None if bounds is None or any(not math.isfinite(v) for v in (*bounds[0], *bounds[1]))
            else {"low": bounds[0].tolist(), "high": bounds[1].tolist()},
            "check": {"max_abs_diff": err, "tolerance": tolerance,
                      "against": "specialist.diffusion.sample(inference='eager') on fixed random inputs"},
            "export_seconds": round(time.perf_counter() - t0, 1),
        }
        (tmp / CONFIG_NAME).write_text(json.dumps(config, indent=2, default=json_default))
        (tmp / STATS_NAME).write_text(json.dumps({k: policy.stats[k].to_dict() for k in stats_keys}, indent=2))
        if table is not None:
            np.savez(tmp / TEXT_LATENTS_NAME, **table)
    return out


def export_checkpoint(path: str | Path, out: str | Path, **kwargs) -> Path:
    """`export_policy` of a saved specialist or dual policy (a policy directory or training run).
    The config is checked before any weights load, so e.g. an hf-encoder checkpoint is refused
    without loading its vision model."""
    d = resolve_policy_dir(path)
    raw = read_policy_config(d)
    if raw["policy_type"] not in SpecialistPolicy.policy_types:
        raise ValueError(f"{d} holds a {raw['policy_type']!r} policy; export takes a specialist or dual policy "
                         "(a generalist-only VLA is not exported)")
    _refuse(config_refusal(SpecialistPolicyConfig.from_dict(raw).specialist))
    policy = SpecialistPolicy.from_pretrained(d, inference="eager")
    return export_policy(policy, out, source=d, **kwargs)


def artefact_summary(path: str | Path) -> dict:
    """What `robodual export` prints: where, what, the graph's inputs and the parity check."""
    path = Path(path)
    cfg = json.loads((path / CONFIG_NAME).read_text())
    n = 0
    if cfg.get("text_latents_file"):
        with np.load(path / cfg["text_latents_file"], allow_pickle=False) as t:
            n = len(t["instructions"])
    return {"out": str(path), "format": cfg["format"], "policy_type": cfg["policy_type"],
            "exporter": cfg["exporter"], "inputs": {i["name"]: i["shape"] for i in cfg["inputs"]},
            "instructions": n, "check": cfg["check"],
            "model_mb": round((path / cfg["model_file"]).stat().st_size / 2**20, 2)}
