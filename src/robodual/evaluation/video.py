"""Episode videos (mp4, H.264 through PyAV via imageio): a viewing camera for people beside the
policy's own view.

Each frame is the env's viewing camera rendered at `size` x `size` by a renderer of its own
(`RobotEnv.render_view`), with the policy's first camera image beside it on the right, scaled
up to the same height by pixel repetition (so the policy's pixels stay visible as they are)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def upscale(image: np.ndarray, size: int) -> np.ndarray:
    """uint8 (H, W, C) -> (size, size * W // H, C) by nearest-neighbour sampling."""
    h, w = image.shape[:2]
    width = max(1, round(size * w / h))
    rows = np.arange(size) * h // size
    cols = np.arange(width) * w // width
    return image[rows][:, cols]


def video_frame(view: np.ndarray | None, policy_view: np.ndarray | None, size: int) -> np.ndarray:
    """One frame: the viewing camera (size x size) and the policy's view upscaled to its height,
    side by side; either may be None (a policy without cameras, or no viewing camera)."""
    parts = [p for p in (view, None if policy_view is None else upscale(np.asarray(policy_view), size))
             if p is not None]
    if not parts:
        raise ValueError("a video frame needs a viewing camera or a policy camera")
    return np.concatenate(parts, axis=1)


def write_video(path: str | Path, frames: list[np.ndarray], fps: int) -> Path:
    import imageio.v3 as iio

    from ..atomic import atomic_file

    path = Path(path)
    arr = np.stack(frames).astype(np.uint8)
    # H.264 with yuv420p needs even sides
    h, w = arr.shape[1:3]
    arr = arr[:, : h - h % 2, : w - w % 2]
    with atomic_file(path) as tmp:
        with iio.imopen(tmp, "w", plugin="pyav", container="mp4") as f:
            f.write(arr, codec="libx264", fps=fps, out_pixel_format="yuv420p")
    return path
