"""Fast offscreen rendering shared by the MuJoCo simulators.

One `mujoco.Renderer` per environment, created on first use, at the requested size with
multisampling, shadows, reflections and skybox off (several times faster on CPU than MuJoCo's
defaults). Live renderers are closed before MuJoCo's EGL display is torn down at interpreter
exit (otherwise Renderer.__del__ prints EGL errors at shutdown).

``scene_hook`` (None by default: nothing else runs) is called with the renderer's ``mjvScene``
after ``update_scene`` and before drawing: evaluation's visual-only distractors
(``envs.variations``) are added there, so the physics never sees them.
"""

from __future__ import annotations

import atexit
import weakref

import numpy as np

_LIVE: "weakref.WeakSet[FastRenderer]" = weakref.WeakSet()
_ATEXIT_REGISTERED = False


def _close_live() -> None:
    for r in list(_LIVE):
        try:
            r.close()
        except Exception:  # pragma: no cover - best effort at shutdown
            pass


class ViewRenderers:
    """Renderers for people (evaluation videos), one per size, apart from the observation's and
    with its settings (no multisampling, shadows, reflections or skybox): each is created on
    first use, normally after the observation's renderer exists, and only reads the state, so
    the observation's images are the same with or without them (tested)."""

    def __init__(self, model, cameras: list[str]):
        self.model, self.cameras = model, list(cameras)
        self._by_size: dict[int, FastRenderer] = {}
        self.scene_hook = None  # passed on to each renderer (see the module docstring)

    def render(self, data, camera: str, size: int) -> np.ndarray:
        if camera not in self.cameras:
            raise ValueError(f"unknown camera {camera!r}; valid cameras: {self.cameras}")
        size = int(size)
        if size < 8:
            raise ValueError(f"view size must be >= 8 pixels, got {size}")
        if size not in self._by_size:
            self._by_size[size] = FastRenderer(self.model, size)
        r = self._by_size[size]
        r.scene_hook = self.scene_hook
        return r.render(data, camera)

    def close(self) -> None:
        for r in self._by_size.values():
            r.close()
        self._by_size.clear()


class FastRenderer:
    def __init__(self, model, size: int):
        import mujoco

        self._mujoco, self.model, self.size = mujoco, model, int(size)
        model.vis.quality.offsamples = 0  # no multisampling
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), self.size)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), self.size)
        self._renderer = None
        self.scene_hook = None  # called with the mjvScene after update_scene (module docstring)
        _LIVE.add(self)

    def _ensure(self):
        global _ATEXIT_REGISTERED
        if self._renderer is None:
            mj = self._mujoco
            r = mj.Renderer(self.model, self.size, self.size)
            for flag in ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX"):
                r.scene.flags[getattr(mj.mjtRndFlag, flag)] = 0
            self._renderer = r
            if not _ATEXIT_REGISTERED:  # after MuJoCo registered its EGL teardown -> runs first
                atexit.register(_close_live)
                _ATEXIT_REGISTERED = True
        return self._renderer

    def render(self, data, camera: str) -> np.ndarray:
        """``uint8 (S, S, 3)`` image of ``camera`` in state ``data``."""
        r = self._ensure()
        r.update_scene(data, camera=camera)
        if self.scene_hook is not None:
            self.scene_hook(r.scene)
        return np.ascontiguousarray(r.render(), dtype=np.uint8)

    def close(self) -> None:
        if self._renderer is not None:
            try:
                self._renderer.close()
            except Exception:  # pragma: no cover
                pass
            self._renderer = None
        _LIVE.discard(self)
