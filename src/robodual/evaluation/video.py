"""Episode videos (mp4, H.264 through PyAV via imageio)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_video(path: str | Path, frames: list[np.ndarray], fps: int) -> Path:
    import imageio.v3 as iio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arr = np.stack(frames).astype(np.uint8)
    # H.264 with yuv420p needs even sides
    h, w = arr.shape[1:3]
    arr = arr[:, : h - h % 2, : w - w % 2]
    tmp = path.with_name(f".{path.name}.tmp.mp4")
    iio.imwrite(tmp, arr, plugin="pyav", codec="libx264", fps=fps, out_pixel_format="yuv420p")
    tmp.replace(path)
    return path
