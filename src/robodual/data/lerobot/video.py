"""mp4 video: encoding frames, probing a file, decoding time windows, and matching frames to timestamps."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from pathlib import Path

import av
import numpy as np

from .schema import image_hwc


def encode_video(
    path: str | Path,
    frames: np.ndarray,
    fps: int,
    *,
    vcodec: str = "libx264",
    pix_fmt: str = "yuv420p",
    crf: int | None = 14,
    gop: int | None = 2,
    preset: str | None = "medium",
    threads: int = 1,
) -> None:
    """Encode ``frames`` (T, H, W, 3) uint8 RGB to an mp4 at ``fps`` with PyAV.

    Frame ``i`` gets presentation time ``i / fps``. ``gop=2`` (a keyframe every 2 frames) is LeRobot's
    default, which keeps its random-access decoding fast.
    """
    frames = np.ascontiguousarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"encode_video needs (T, H, W, 3) uint8 frames, got {frames.shape} {frames.dtype}")
    _, h, w, _ = frames.shape
    options = {}
    if crf is not None:
        options["crf"] = str(crf)
    if gop is not None:
        options["g"] = str(gop)
    if preset is not None and vcodec in ("libx264", "h264", "libx265", "hevc"):
        options["preset"] = preset
    with av.open(str(path), mode="w", format="mp4") as container:
        stream = container.add_stream(vcodec, rate=int(fps), options=options)
        stream.width = w
        stream.height = h
        stream.pix_fmt = pix_fmt
        if threads:
            stream.codec_context.thread_count = int(threads)
        for img in frames:
            frame = av.VideoFrame.from_ndarray(img, format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def check_encodable(features: Mapping, pix_fmt: str) -> None:
    """Refuse video features of odd height or width for chroma-subsampled pixel formats."""
    if pix_fmt in ("yuv420p", "nv12", "yuvj420p"):
        for key, ft in features.items():
            if ft["dtype"] == "video":
                h, w, _ = image_hwc(ft)
                if h % 2 or w % 2:
                    raise ValueError(
                        f"video feature {key!r} has odd size {h}x{w}, which {pix_fmt} cannot encode; "
                        "use pix_fmt='yuv444p' or dtype 'image'"
                    )


def probe_video(path: Path) -> tuple[int | None, dict]:
    """(number of frames, LeRobot's feature `info` dict) of an mp4."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        n = stream.frames or None
        pix_fmt = stream.codec_context.pix_fmt or stream.format.name
        info = {
            "video.height": int(stream.height),
            "video.width": int(stream.width),
            "video.codec": stream.codec_context.codec.canonical_name,
            "video.pix_fmt": pix_fmt,
            "video.is_depth_map": False,
            "video.fps": int(round(float(stream.base_rate or stream.average_rate or 0))),
            "video.channels": 1 if "gray" in pix_fmt else (4 if ("rgba" in pix_fmt or "yuva" in pix_fmt) else 3),
            "has_audio": len(container.streams.audio) > 0,
        }
    return n, info


class VideoFileReader:
    """Decodes time windows of one video file, reusing the open container between windows."""

    def __init__(self, path: Path, threads: int = 0):
        self.path = path
        self.container = av.open(str(path))
        self.stream = self.container.streams.video[0]
        if threads:
            self.stream.codec_context.thread_count = int(threads)
            self.stream.thread_type = "AUTO"
        self.time_base = self.stream.time_base
        self._tb = float(self.time_base)
        st = self.stream.start_time
        self.first_time = float(st * self.time_base) if st is not None else 0.0
        self._used = False

    def close(self):
        self.container.close()

    def window(self, start: float, end: float, margin: float) -> tuple[np.ndarray, list[np.ndarray]]:
        """Decode frames with presentation time in [start - margin, end + margin]."""
        if start - margin > self.first_time:
            self.container.seek(
                max(0, int(math.floor((start - margin) / self._tb))),
                stream=self.stream,
                backward=True,
                any_frame=False,
            )
        else:
            if self._used:
                self.container.seek(0, stream=self.stream, backward=True, any_frame=False)
        self._used = True
        times: list[float] = []
        images: list[np.ndarray] = []
        for frame in self.container.decode(self.stream):
            if frame.pts is None:
                continue
            t = frame.pts * self._tb
            if t < start - margin:
                continue
            if t > end + margin:
                break
            times.append(t)
            images.append(frame.to_ndarray(format="rgb24"))
        return np.asarray(times, dtype=np.float64), images


def match_frames(
    query: np.ndarray, times: np.ndarray, tolerance_s: float, what: str
) -> np.ndarray:
    """For each query time, the position in ``times`` of the closest frame (LeRobot's rule)."""
    if len(times) == 0:
        raise ValueError(f"{what}: no video frames found near timestamps {query[0]:.4f}..{query[-1]:.4f}")
    order = np.argsort(times, kind="stable")
    st = times[order]
    pos = np.searchsorted(st, query)
    lo = np.clip(pos - 1, 0, len(st) - 1)
    hi = np.clip(pos, 0, len(st) - 1)
    pick = np.where(np.abs(st[lo] - query) <= np.abs(st[hi] - query), lo, hi)
    dist = np.abs(st[pick] - query)
    bad = dist > tolerance_s
    if bad.any():
        i = int(np.argmax(dist))
        raise ValueError(
            f"{what}: {int(bad.sum())} of {len(query)} frames have no video frame within tolerance_s={tolerance_s} "
            f"(worst: queried {query[i]:.6f}s, nearest frame {st[pick[i]]:.6f}s). The episode's "
            "from_timestamp / timestamps do not match the video."
        )
    return order[pick]


def decode_video_frames(
    path: str | Path, timestamps: Iterable[float], tolerance_s: float = 1e-4, threads: int = 0
) -> np.ndarray:
    """Frames (n, H, W, 3) uint8 of ``path`` closest to ``timestamps`` (seconds in the file), like LeRobot."""
    q = np.asarray(list(timestamps), dtype=np.float64)
    reader = VideoFileReader(Path(path), threads)
    try:
        margin = max(tolerance_s, 1e-3)
        times, images = reader.window(float(q.min()), float(q.max()), margin)
    finally:
        reader.close()
    pick = match_frames(q, times, tolerance_s, str(path))
    return np.stack([images[j] for j in pick])
