"""Scene variations for evaluation: the same task in a scene that looks (or is laid out) a little
differently from the one the demonstrations were collected in.

The axes follow RoboDual's generalization experiments (position variation, visual distractors,
unseen background, novel object) and the perturbation suites of SimplerEnv / LIBERO:

* ``position``: object and goal positions drawn from a wider range than collection used
  (Meta-World: each x/y range of the task's ``_random_reset_space`` widened by
  :data:`POSITION_WIDEN_M` each side, kept :data:`POSITION_REACH_MARGIN_M` inside the hand's
  reach box).  The only variation that changes the physics: the scene is laid out differently.
* ``distractors``: :data:`N_DISTRACTORS` visual-only objects (boxes, cylinders, spheres; random
  size and colour) on the free table area.  They are added to the renderer's scene after
  ``update_scene`` (``mjv_initGeom``), so they exist in the images only: nothing collides with
  them and the physics is untouched.
* ``background``: the table, floor and wall colours from :data:`BACKGROUND_PALETTE`, colours the
  default scenes never use (flat colours: the surfaces' textures are dropped).
* ``object-appearance``: the task object's colours changed (each part's own colour: drawer case,
  drawer, handle...), the Meta-World analogue of the paper's novel object.
* ``lighting``: each light's position, direction, diffuse intensity and colour, and the
  headlight's intensity and colour, jittered within :data:`LIGHTING_RANGES`.
* ``camera``: the policy cameras' poses perturbed by :data:`CAMERA_POS_M` in position and
  :data:`CAMERA_ROT_DEG` about each of the camera's axes.

Every variation is drawn from the episode seed alone, from a random stream of its own
(``np.random.default_rng([seed, 7919, k])``, ``k`` the variation's index in :data:`VARIATIONS`):
the task's own randomness is untouched, and a variation draws the same values whatever other
variations it is combined with.  Model changes are undone at every reset (the defaults are kept
and written back before the episode's variations are applied), so episodes do not leak into
each other, and an environment built without variations never runs any of this code: what it
renders and simulates is bit-identical to an environment of a version without variations.
Variations are for evaluation only; ``collect`` never builds an environment with them.

This module imports nothing of robodual (``envs`` sits low in the layering).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

__all__ = [
    "VARIATIONS",
    "BACKGROUND_PALETTE",
    "N_DISTRACTORS",
    "SceneSpec",
    "SceneVariations",
    "check_supported",
    "describe",
    "parse_variations",
    "supported",
    "variation_rng",
]

#: name -> what it does.  The order fixes each variation's random stream: append, never reorder.
VARIATIONS: dict[str, str] = {
    "position": "object and goal positions drawn from a range widened by 5 cm each side in x and y",
    "distractors": "3 visual-only boxes, cylinders and spheres (random size and colour) on the free table area",
    "background": "table, floor and wall colours from a held-out palette",
    "object-appearance": "the task object's colours changed (the novel-object analogue)",
    "lighting": "light positions, directions, intensities and colours jittered",
    "camera": "the policy cameras' poses perturbed (+-2 cm, +-3 degrees per axis)",
}

_STREAM_SALT = 7919

#: env -> the variations it supports.
_SUPPORT: dict[str, frozenset[str]] = {
    "metaworld": frozenset(VARIATIONS),
    "aloha": frozenset({"distractors", "background", "lighting"}),
}
#: (env, variation) -> why the env does not support it.
_WHY_NOT: dict[tuple[str, str], str] = {
    ("aloha", "position"): "its object poses keep gym-aloha's sampling ranges, which its IK expert is tuned to",
    ("aloha", "object-appearance"): "its instructions name the objects' colours: the red cube, the blue socket",
    ("aloha", "camera"): "its cameras aim at a target body, so their orientation cannot be perturbed",
}

# ---------------------------------------------------------------------------------- ranges
#: position: each x/y range widened by this much each side (metres) ...
POSITION_WIDEN_M = 0.05
#: ... but kept this far inside the hand's reach box (Meta-World's hand_low / hand_high).
POSITION_REACH_MARGIN_M = 0.05

N_DISTRACTORS = 3
DISTRACTOR_SHAPES = ("box", "cylinder", "sphere")
DISTRACTOR_RADIUS_M = (0.025, 0.05)  # half side of a box, radius of a cylinder or sphere
DISTRACTOR_HALF_HEIGHT_M = (0.02, 0.06)  # boxes and cylinders
DISTRACTOR_RGB = (0.1, 0.95)  # each channel uniform in this range
DISTRACTOR_GAP_M = 0.02  # between two distractors, and between a distractor and a keep-out zone

#: Colours neither default scene uses (Meta-World: wood table, grey floor, metal walls; ALOHA: a
#: dark grey table), drawn without replacement, one per surface.
BACKGROUND_PALETTE: dict[str, tuple[float, float, float]] = {
    "navy": (0.12, 0.16, 0.45),
    "forest": (0.13, 0.40, 0.17),
    "plum": (0.45, 0.15, 0.40),
    "teal": (0.05, 0.45, 0.45),
    "mustard": (0.80, 0.65, 0.10),
    "sky": (0.45, 0.65, 0.90),
    "salmon": (0.95, 0.55, 0.45),
    "lime": (0.55, 0.80, 0.20),
    "lavender": (0.70, 0.60, 0.90),
    "orange": (0.95, 0.45, 0.05),
}

#: object-appearance: each part's new colour (HSV) and its least RGB distance from the old one.
OBJECT_SATURATION = (0.45, 0.95)
OBJECT_VALUE = (0.35, 0.95)
OBJECT_MIN_RGB_DISTANCE = 0.35

LIGHTING_RANGES: dict[str, Any] = {
    "pos_offset_m": 0.5,  # each axis uniform in +-this
    "dir_offset": 0.35,  # each component of the unit direction +- this, renormalized, kept pointing down
    "diffuse_scale": (0.3, 2.0),  # intensity factor per light
    "tint": (0.6, 1.4),  # colour: factor per RGB channel per light
    "headlight_scale": (0.5, 1.5),  # headlight ambient and diffuse factor ...
    "headlight_tint": (0.6, 1.4),  # ... and its colour: factor per RGB channel
}

CAMERA_POS_M = 0.02  # each axis uniform in +-this
CAMERA_ROT_DEG = 3.0  # roll, pitch and yaw about the camera's own axes, each uniform in +-this


def describe(names: list[str]) -> dict[str, dict]:
    """The stated ranges of `names` (JSON-able), as recorded in eval_info.json."""
    ranges = {
        "position": {"widen_cm_each_side_xy": POSITION_WIDEN_M * 100,
                     "reach_margin_cm": POSITION_REACH_MARGIN_M * 100},
        "distractors": {"n": N_DISTRACTORS, "shapes": list(DISTRACTOR_SHAPES),
                        "radius_cm": [v * 100 for v in DISTRACTOR_RADIUS_M],
                        "half_height_cm": [v * 100 for v in DISTRACTOR_HALF_HEIGHT_M],
                        "rgb": list(DISTRACTOR_RGB)},
        "background": {"palette": {k: list(v) for k, v in BACKGROUND_PALETTE.items()}},
        "object-appearance": {"saturation": list(OBJECT_SATURATION), "value": list(OBJECT_VALUE),
                              "min_rgb_distance": OBJECT_MIN_RGB_DISTANCE},
        "lighting": {k: (list(v) if isinstance(v, tuple) else v) for k, v in LIGHTING_RANGES.items()},
        "camera": {"pos_cm": CAMERA_POS_M * 100, "rot_deg": CAMERA_ROT_DEG},
    }
    return {n: ranges[n] for n in names}


# ---------------------------------------------------------------------------------- names
def parse_variations(spec: str | list[str] | tuple[str, ...] | None) -> list[str]:
    """``"lighting,camera"`` / ``["lighting", "camera"]`` / None -> canonical names, in the
    order given, duplicates dropped; an unknown name -> ``ValueError`` listing the valid ones."""
    if spec is None:
        return []
    items = str(spec).split(",") if isinstance(spec, str) else list(spec)
    out: list[str] = []
    for item in items:
        if not isinstance(item, str):
            raise ValueError(f"variation names must be strings, got {item!r}; valid variations: "
                             f"{', '.join(VARIATIONS)}")
        name = item.strip().lower().replace("_", "-")
        if not name:
            continue
        if name not in VARIATIONS:
            raise ValueError(f"unknown variation {item.strip()!r}; valid variations: {', '.join(VARIATIONS)}")
        if name not in out:
            out.append(name)
    return out


def supported(env_name: str) -> set[str]:
    """The variations simulator `env_name` supports (an unknown env: none)."""
    return set(_SUPPORT.get(str(env_name).strip().lower(), ()))


def check_supported(env_name: str, names: list[str]) -> None:
    """``ValueError`` for the first of `names` that `env_name` does not support, saying why."""
    env = str(env_name).strip().lower()
    ok = supported(env)
    for name in names:
        if name not in ok:
            why = _WHY_NOT.get((env, name))
            raise ValueError(
                f"variation {name!r} is not supported by the {env_name} env"
                + (f" ({why})" if why else "")
                + f"; {env_name} supports: {', '.join(n for n in VARIATIONS if n in ok) or 'none'}")


def variation_rng(seed: int, name: str) -> np.random.Generator:
    """The random stream of variation `name` in the episode of `seed` (apart from the task's)."""
    return np.random.default_rng([int(seed), _STREAM_SALT, list(VARIATIONS).index(name)])


# ---------------------------------------------------------------------------------- helpers
def _round(x, nd: int = 4):
    return np.round(np.asarray(x, dtype=np.float64), nd).tolist()


def _effective_rgba(model, g: int) -> np.ndarray:
    """The colour MuJoCo draws geom `g` with: its material's unless its rgba is not the default."""
    rgba = np.asarray(model.geom_rgba[g], dtype=np.float64)
    mat = int(model.geom_matid[g])
    if mat >= 0 and np.allclose(rgba, [0.5, 0.5, 0.5, 1.0]):
        return np.asarray(model.mat_rgba[mat], dtype=np.float64)
    return rgba


def visible_geoms(model, geoms) -> list[int]:
    """The geoms of `geoms` a renderer with default options draws (groups 0-2, not transparent)."""
    return [int(g) for g in geoms if int(model.geom_group[g]) <= 2 and _effective_rgba(model, int(g))[3] > 0]


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _axis_quat(axis: int, deg: float) -> np.ndarray:
    h = math.radians(deg) / 2
    q = np.zeros(4)
    q[0], q[1 + axis] = math.cos(h), math.sin(h)
    return q


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


def path_keep_out(points, radius: float, step: float = 0.03) -> list[tuple[float, float, float]]:
    """Keep-out circles of `radius` every `step` metres along the polyline through `points` (x, y)."""
    pts = [np.asarray(p, dtype=np.float64)[:2] for p in points]
    out = []
    for a, b in zip(pts, pts[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        for k in range(n + 1):
            p = a + (b - a) * k / n
            out.append((float(p[0]), float(p[1]), float(radius)))
    return out


# ---------------------------------------------------------------------------------- the scene
@dataclass
class SceneSpec:
    """What the variations need to know of one simulator's scene.

    Args:
        background: surface name ("table", "floor", "wall") -> its visible geom ids.
        object_geoms: the visible geoms of the task's object(s) (not the robot, not the table).
        cameras: the ids of the policy's cameras.
        table: the free table area (x_min, x_max, y_min, y_max, z of the table top), metres.
        keep_out: state ``data`` after reset -> circles (x, y, r) no distractor may overlap (the
            objects, the goal, the hand and the paths between them).
    """

    background: dict[str, list[int]]
    object_geoms: list[int]
    cameras: list[int]
    table: tuple[float, float, float, float, float]
    keep_out: Callable[[Any], list[tuple[float, float, float]]] = lambda data: []
    geom_names: dict[int, str] = field(default_factory=dict)


class SceneVariations:
    """Applies variations `names` to one MuJoCo scene (`model`) from each episode's seed.

    Per episode: :meth:`begin` (before the simulator resets: every model field a variation
    touches is written back to its default, then the model-level variations are applied and the
    position sampler is installed), the simulator's reset, then :meth:`finish` (after the state
    of the new episode is computed: distractors are placed around the objects; returns the
    drawn parameters).  :meth:`decorate` adds the distractors to a renderer's scene.

    `reset_env`: the Meta-World task object (``_random_reset_space``, ``hand_low`` /
    ``hand_high``, ``_get_state_rand_vec``), needed by ``position`` only.
    """

    MODEL_LEVEL = ("background", "object-appearance", "lighting", "camera")

    def __init__(self, names: list[str], model, spec: SceneSpec, *, seed: int = 0, reset_env=None):
        self.names = list(names)
        self.model, self.spec = model, spec
        self.params: dict[str, dict] = {}
        self._fallback = np.random.default_rng([int(seed), _STREAM_SALT, 1_000_003])
        self._distractors: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        m = model
        self._defaults: dict[str, np.ndarray] = {}
        if "background" in self.names or "object-appearance" in self.names:
            self._defaults["geom_rgba"] = m.geom_rgba.copy()
            self._defaults["geom_matid"] = m.geom_matid.copy()
        if "lighting" in self.names:
            for k in ("light_pos", "light_dir", "light_diffuse"):
                self._defaults[k] = getattr(m, k).copy()
            self._headlight = (np.array(m.vis.headlight.ambient), np.array(m.vis.headlight.diffuse))
        if "camera" in self.names:
            self._defaults["cam_pos"] = m.cam_pos.copy()
            self._defaults["cam_quat"] = m.cam_quat.copy()
        self._reset_env = reset_env
        if "position" in self.names:
            if reset_env is None:
                raise ValueError("variation 'position' needs the simulator's reset sampler")
            self._position_ranges()

    # ------------------------------------------------------------------ per episode
    def next_seed(self) -> int:
        """A seed for an episode reset without one (drawn from the constructor's seed)."""
        return int(self._fallback.integers(0, 2**31 - 1))

    def restore(self) -> None:
        """Write every field a variation touches back to its default."""
        m = self.model
        for k, v in self._defaults.items():
            getattr(m, k)[:] = v
        if "lighting" in self.names:
            m.vis.headlight.ambient[:] = self._headlight[0]
            m.vis.headlight.diffuse[:] = self._headlight[1]
        self._distractors = []

    def begin(self, seed: int) -> None:
        self.restore()
        self.seed = int(seed)
        self.params = {}
        apply = {"background": self._background, "object-appearance": self._object_appearance,
                 "lighting": self._lighting, "camera": self._camera}
        for name in self.names:
            if name in apply:
                self.params[name] = apply[name](variation_rng(self.seed, name))
        if "position" in self.names:
            self._install_position(variation_rng(self.seed, "position"))

    def finish(self, data) -> dict[str, dict]:
        if "position" in self.names:
            self.params["position"] = self._position_params()
        if "distractors" in self.names:
            self.params["distractors"] = self._place_distractors(variation_rng(self.seed, "distractors"), data)
        return {n: self.params[n] for n in self.names}

    # ------------------------------------------------------------------ position
    def _position_ranges(self) -> None:
        env = self._reset_env
        space = env._random_reset_space
        lo0 = np.asarray(space.low, dtype=np.float64).copy()
        hi0 = np.asarray(space.high, dtype=np.float64).copy()
        if lo0.size % 3:
            raise ValueError(f"variation 'position': the reset space has {lo0.size} values, not xyz triplets")
        reach_lo = np.asarray(env.hand_low, dtype=np.float64)[:2] + POSITION_REACH_MARGIN_M
        reach_hi = np.asarray(env.hand_high, dtype=np.float64)[:2] - POSITION_REACH_MARGIN_M
        lo, hi = lo0.copy(), hi0.copy()
        for i in range(0, lo0.size, 3):
            for j in (0, 1):  # x and y; heights are kept
                lo[i + j] = min(lo0[i + j], max(lo0[i + j] - POSITION_WIDEN_M, reach_lo[j]))
                hi[i + j] = max(hi0[i + j], min(hi0[i + j] + POSITION_WIDEN_M, reach_hi[j]))
        self.collection_low, self.collection_high = lo0, hi0
        self.position_low, self.position_high = lo, hi

    def _install_position(self, rng: np.random.Generator) -> None:
        env, lo, hi = self._reset_env, self.position_low, self.position_high

        def draw() -> np.ndarray:  # called by the task's reset, as often as it rejects a layout
            v = rng.uniform(lo, hi)
            env._last_rand_vec = v
            return v

        env._get_state_rand_vec = draw  # shadows the method for this environment only

    def _position_params(self) -> dict:
        v = np.asarray(self._reset_env._last_rand_vec, dtype=np.float64)
        lo0, hi0 = self.collection_low, self.collection_high
        outside = bool(np.any((v < lo0 - 1e-9) | (v > hi0 + 1e-9)))
        return {"widen_cm_each_side_xy": POSITION_WIDEN_M * 100,
                "range_low_cm": _round(self.position_low * 100, 2), "range_high_cm": _round(self.position_high * 100, 2),
                "collection_low_cm": _round(lo0 * 100, 2), "collection_high_cm": _round(hi0 * 100, 2),
                "drawn_cm": _round(v * 100, 2), "outside_collection_range": outside}

    # ------------------------------------------------------------------ model-level
    def _background(self, rng: np.random.Generator) -> dict:
        m = self.model
        names = list(BACKGROUND_PALETTE)
        surfaces = [s for s, gs in self.spec.background.items() if gs]
        picks = rng.permutation(len(names))[: len(surfaces)]
        out = {}
        for surface, k in zip(surfaces, picks):
            rgb = np.asarray(BACKGROUND_PALETTE[names[k]])
            for g in self.spec.background[surface]:
                alpha = _effective_rgba(m, g)[3]
                m.geom_matid[g] = -1
                m.geom_rgba[g] = [*rgb, alpha]
            out[surface] = {"colour": names[k], "rgb": _round(rgb, 3)}
        return out

    def _object_appearance(self, rng: np.random.Generator) -> dict:
        m = self.model
        parts: dict[tuple, list[int]] = {}
        for g in self.spec.object_geoms:  # one new colour per part: same material or colour
            key = (int(m.geom_matid[g]),) + tuple(np.round(_effective_rgba(m, g), 3).tolist())
            parts.setdefault(key, []).append(g)
        out = []
        for key, gs in parts.items():
            old = np.asarray(key[1:4])
            for _ in range(100):
                rgb = _hsv_to_rgb(rng.uniform(0, 1), rng.uniform(*OBJECT_SATURATION), rng.uniform(*OBJECT_VALUE))
                if np.linalg.norm(rgb - old) >= OBJECT_MIN_RGB_DISTANCE:
                    break
            for g in gs:
                m.geom_matid[g] = -1
                m.geom_rgba[g] = [*rgb, key[4]]
            mat = key[0]
            out.append({"part": m.mat(mat).name if mat >= 0 else self.spec.geom_names.get(gs[0], f"geom{gs[0]}"),
                        "geoms": len(gs), "from_rgb": _round(old, 3), "rgb": _round(rgb, 3)})
        return {"parts": out}

    def _lighting(self, rng: np.random.Generator) -> dict:
        m, r = self.model, LIGHTING_RANGES
        lights = []
        for i in range(m.nlight):
            off = rng.uniform(-r["pos_offset_m"], r["pos_offset_m"], 3)
            d = self._defaults["light_dir"][i] + rng.uniform(-r["dir_offset"], r["dir_offset"], 3)
            d[2] = min(d[2], -0.2)  # still shining down on the table
            d /= np.linalg.norm(d)
            scale = rng.uniform(*r["diffuse_scale"])
            tint = rng.uniform(*r["tint"], 3)
            m.light_pos[i] = self._defaults["light_pos"][i] + off
            m.light_dir[i] = d
            m.light_diffuse[i] = np.clip(self._defaults["light_diffuse"][i] * scale * tint, 0.0, 1.0)
            lights.append({"pos_offset_m": _round(off, 3), "dir": _round(d, 3), "diffuse_scale": round(float(scale), 3),
                           "tint": _round(tint, 3), "diffuse": _round(m.light_diffuse[i], 3)})
        h = rng.uniform(*r["headlight_scale"])
        h_tint = rng.uniform(*r["headlight_tint"], 3)
        m.vis.headlight.ambient[:] = np.clip(self._headlight[0] * h * h_tint, 0.0, 1.0)
        m.vis.headlight.diffuse[:] = np.clip(self._headlight[1] * h * h_tint, 0.0, 1.0)
        return {"lights": lights, "headlight_scale": round(float(h), 3), "headlight_tint": _round(h_tint, 3)}

    def _camera(self, rng: np.random.Generator) -> dict:
        m = self.model
        out = {}
        for c in self.spec.cameras:
            dpos = rng.uniform(-CAMERA_POS_M, CAMERA_POS_M, 3)
            rot = rng.uniform(-CAMERA_ROT_DEG, CAMERA_ROT_DEG, 3)
            q = np.asarray(self._defaults["cam_quat"][c], dtype=np.float64)
            for axis in range(3):  # about the camera's own x (pitch), y (yaw), z (roll) axes
                q = _quat_mul(q, _axis_quat(axis, rot[axis]))
            m.cam_pos[c] = self._defaults["cam_pos"][c] + dpos
            m.cam_quat[c] = q / np.linalg.norm(q)
            out[m.cam(c).name] = {"dpos_cm": _round(dpos * 100, 2), "rot_deg_xyz": _round(rot, 2)}
        return out

    # ------------------------------------------------------------------ distractors
    def _place_distractors(self, rng: np.random.Generator, data) -> dict:
        import mujoco

        x0, x1, y0, y1, z = self.spec.table
        keep = list(self.spec.keep_out(data))
        placed: list[tuple[float, float, float]] = []
        out = []
        types = {"box": mujoco.mjtGeom.mjGEOM_BOX, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
                 "sphere": mujoco.mjtGeom.mjGEOM_SPHERE}
        for _ in range(N_DISTRACTORS):
            shape = DISTRACTOR_SHAPES[int(rng.integers(len(DISTRACTOR_SHAPES)))]
            r = float(rng.uniform(*DISTRACTOR_RADIUS_M))
            h = r if shape == "sphere" else float(rng.uniform(*DISTRACTOR_HALF_HEIGHT_M))
            rgb = rng.uniform(*DISTRACTOR_RGB, 3)
            yaw = float(rng.uniform(0, np.pi))
            foot = r * math.sqrt(2) if shape == "box" else r  # radius of the footprint
            spot = None
            for _ in range(200):
                x, y = rng.uniform(x0 + foot, x1 - foot), rng.uniform(y0 + foot, y1 - foot)
                if all(math.hypot(x - kx, y - ky) >= kr + foot + DISTRACTOR_GAP_M for kx, ky, kr in keep) and \
                        all(math.hypot(x - px, y - py) >= pr + foot + DISTRACTOR_GAP_M for px, py, pr in placed):
                    spot = (float(x), float(y))
                    break
            if spot is None:
                continue  # no free spot: fewer distractors, and params["n"] says so
            placed.append((spot[0], spot[1], foot))
            c, s = math.cos(yaw), math.sin(yaw)
            mat = np.array([c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0])
            self._distractors.append((int(types[shape]), np.array([r, r, h]), np.array([spot[0], spot[1], z + h]),
                                      mat, np.array([*rgb, 1.0], dtype=np.float32)))
            out.append({"shape": shape, "pos": _round([spot[0], spot[1], z + h], 4),
                        "size_cm": _round(np.array([r, r, h]) * 100, 2), "yaw_deg": round(math.degrees(yaw), 1),
                        "rgb": _round(rgb, 3)})
        return {"n": len(out), "requested": N_DISTRACTORS, "objects": out}

    def decorate(self, scene) -> None:
        """Add this episode's distractors to a renderer's `scene` (after ``update_scene``)."""
        import mujoco

        for gtype, size, pos, mat, rgba in self._distractors:
            if scene.ngeom >= scene.maxgeom:
                break
            mujoco.mjv_initGeom(scene.geoms[scene.ngeom], gtype, size, pos, mat, rgba)
            scene.ngeom += 1
