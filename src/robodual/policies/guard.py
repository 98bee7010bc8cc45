"""Checks that keep garbage out of a policy and NaN out of a robot: the observation before it
reaches a model, the action (or chunk) before it is executed or aggregated.

Numpy only, duck-typed over the Policy protocol (`image_keys`, `proprio_dim`, `state_key`, and
normalisation stats in `policy.stats` or `policy.specialist.stats`), so the server, the
runtime and `select_action` can share them.

The state rule: each dimension d of the state must lie in

    [min_d - k * w_d, max_d + k * w_d],   w_d = max_d - min_d

of the policy's `observation.state` stats (its training data), k = `state_margin` (default 1:
the normalised input stays within [-3, 3] for min-max normalisation). A dimension that was
constant in the data (w_d < the stats' eps) gets w_d = max(1, |value|). NaN, inf and values
beyond float32 (which become inf in the model) are always rejected; `state_margin=math.inf`
keeps only that check.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..common.text import MAX_INSTRUCTION_CHARS  # noqa: F401  (the one cap, re-exported)
from ..common.text import check_instruction as _check_text

#: k of the state rule (see the module docstring).
DEFAULT_STATE_MARGIN = 1.0
#: The largest image side accepted (the models resize to their own size; this bounds the work).
MAX_IMAGE_SIDE = 4096

_F32_MAX = float(np.finfo(np.float32).max)


class NonFiniteActionError(ValueError):
    """The policy produced NaN or inf: the action must not be executed (hold position)."""


# ----------------------------------------------------------------------------------------------
# what the policy expects
# ----------------------------------------------------------------------------------------------
def state_key(policy) -> str | None:
    """The observation key of the state the policy reads (None: it reads none)."""
    if getattr(policy, "proprio_dim", None) is None:
        return None
    key = getattr(policy, "state_key", None)
    if key is None:
        inner = getattr(policy, "specialist", policy)
        key = getattr(getattr(inner, "config", None), "state_key", None)
    return key or "observation.state"


def _state_stats(policy, key: str):
    for owner in (policy, getattr(policy, "specialist", None)):
        stats = getattr(owner, "stats", None)
        if isinstance(stats, dict) and key in stats:
            return stats[key]
    return None


def state_bounds(policy, margin: float = DEFAULT_STATE_MARGIN) -> tuple[np.ndarray, np.ndarray] | None:
    """Per-dimension (low, high) the state must lie in, or None (no state, or no stats)."""
    key = state_key(policy)
    st = None if key is None else _state_stats(policy, key)
    if st is None:
        return None
    lo = np.asarray(st.min, dtype=np.float64).reshape(-1)
    hi = np.asarray(st.max, dtype=np.float64).reshape(-1)
    width = hi - lo
    const = width < float(getattr(st, "eps", 1e-8))
    width = np.where(const, np.maximum(1.0, np.abs((lo + hi) / 2.0)), width)
    if math.isinf(margin):
        return np.full_like(lo, -np.inf), np.full_like(hi, np.inf)
    return lo - margin * width, hi + margin * width


# ----------------------------------------------------------------------------------------------
# checks
# ----------------------------------------------------------------------------------------------
def _dtype_name(x: Any) -> str:
    return str(getattr(x, "dtype", type(x).__name__)).replace("torch.", "")


def _describe(x: Any) -> str:
    if x is None:
        return "nothing"
    shape = getattr(x, "shape", None)
    return f"{_dtype_name(x)} {tuple(shape)}" if shape is not None else type(x).__name__


def check_image(key: str, x: Any, max_side: int = MAX_IMAGE_SIDE) -> None:
    """One camera image: uint8 (H, W, 3), 1 <= H, W <= max_side."""
    shape = getattr(x, "shape", None)
    if shape is None or _dtype_name(x) != "uint8" or len(shape) != 3 or shape[-1] != 3:
        raise ValueError(f"obs[{key!r}] must be a uint8 array (H, W, 3), got {_describe(x)}")
    h, w = int(shape[0]), int(shape[1])
    if not (1 <= h <= max_side and 1 <= w <= max_side):
        raise ValueError(f"obs[{key!r}] must be a uint8 array (H, W, 3) with 1 <= H, W <= {max_side}, "
                         f"got shape {tuple(shape)}")


def check_state(policy, x: Any, margin: float = DEFAULT_STATE_MARGIN) -> None:
    """The state: numeric, shape (proprio_dim,), finite, within `state_bounds` (see module doc)."""
    key, p = state_key(policy), getattr(policy, "proprio_dim", None)
    if key is None or p is None:
        return
    kind = getattr(getattr(x, "dtype", None), "kind", None)
    if kind is None and getattr(x, "dtype", None) is not None:  # e.g. a torch tensor
        x = np.asarray(x)
        kind = x.dtype.kind
    if kind is None or kind not in "fiu" or tuple(getattr(x, "shape", ())) != (int(p),):
        raise ValueError(f"obs[{key!r}] must be a numeric array of shape ({int(p)},), got {_describe(x)}")
    v = np.asarray(x).astype(np.float64)
    if not np.isfinite(v).all():
        raise ValueError(f"obs[{key!r}] holds NaN or inf")
    big = np.abs(v) > _F32_MAX
    if big.any():
        i = int(np.argmax(big))
        raise ValueError(f"obs[{key!r}][{i}] = {v[i]:.6g} does not fit in float32 (the model would see inf)")
    bounds = state_bounds(policy, margin)
    if bounds is None or bounds[0].shape != v.shape:
        return
    lo, hi = bounds
    out = (v < lo) | (v > hi)
    if out.any():
        i = int(np.argmax(out))
        raise ValueError(
            f"obs[{key!r}][{i}] = {v[i]:.6g} is outside the range this policy accepts, "
            f"[{lo[i]:.6g}, {hi[i]:.6g}] (its training data's [min, max] widened by {margin:g} x that range "
            f"on each side)"
        )


def check_observation(policy, obs: Any, *, state_margin: float = DEFAULT_STATE_MARGIN,
                      max_image_side: int = MAX_IMAGE_SIDE) -> None:
    """Raise ValueError naming the key and what is expected if `obs` is not something the
    policy can act on safely: every camera in `policy.image_keys` (uint8 (H, W, 3), non-empty),
    and the state (shape, finite, within the policy's normalisation range, see the module doc)."""
    if not isinstance(obs, dict):
        raise ValueError("the observation must be a map of feature key -> array")
    for key in policy.image_keys:
        x = obs.get(key)
        if x is None:
            raise ValueError(f"obs is missing image {key!r} (uint8 array (H, W, 3))")
        check_image(key, x, max_image_side)
    key = state_key(policy)
    if key is not None:
        check_state(policy, obs.get(key), state_margin)


def check_instruction(instruction: Any, max_chars: int = MAX_INSTRUCTION_CHARS) -> str:
    """A non-empty string of at most `max_chars` characters (the text encoder's own cap)."""
    if not isinstance(instruction, str) or not instruction.strip():
        raise ValueError("the instruction must be a non-empty string")
    return _check_text(instruction, max_chars)


def check_action(action: Any) -> np.ndarray:
    """An action (action_dim,) or a chunk (..., action_dim) as float32; NonFiniteActionError
    (a ValueError) if any value is NaN or inf, or does not fit in float32."""
    if hasattr(action, "detach"):  # a torch tensor
        action = action.detach().cpu().numpy()
    a = np.asarray(action)
    if a.dtype.kind not in "fiub":
        raise NonFiniteActionError(f"the policy produced a non-numeric action (dtype {a.dtype})")
    with np.errstate(over="ignore", invalid="ignore"):
        out = a.astype(np.float32, copy=False)
    bad = ~np.isfinite(out)
    if bad.any():
        n = int(bad.sum())
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise NonFiniteActionError(
            f"the policy produced {n} non-finite value(s) in an action{' chunk' if a.ndim > 1 else ''} "
            f"(first at index {where}: {a[where]!r}); it must not be executed: hold position"
        )
    return out


def discard_history(policy) -> None:
    """After a bad step: forget what a bad chunk may have left behind (the specialist's temporal
    aggregation buffer or queued actions; a generalist-only policy's queue), so it cannot poison
    the next ticks. `policy` may be a policy or a DualRuntime (both have `specialist` when dual).
    The generalist's newest output is kept."""
    target = getattr(policy, "specialist", None) or policy
    reset = getattr(target, "reset", None)
    if callable(reset):
        reset()
