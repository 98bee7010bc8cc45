"""Read and write LeRobot's v3.0 dataset format without the ``lerobot`` package.

Layout (paths relative to the dataset root), as LeRobot v3.0 defines it::

    meta/info.json                                   codebase_version "v3.0", fps, features, counts, path templates
    meta/stats.json                                  {feature: {min,max,mean,std,count,q01,q10,q50,q90,q99}}
    meta/tasks.parquet                               pandas frame: index "task" (str), column task_index (int64)
    meta/episodes/chunk-XXX/file-YYY.parquet         one row per episode (locations, lengths, per-episode stats)
    data/chunk-XXX/file-YYY.parquet                  frames: non-video features + timestamp, frame_index,
                                                     episode_index, index, task_index
    videos/<video_key>/chunk-XXX/file-YYY.mp4        one video stream per camera; an episode is the span
                                                     [from_timestamp, to_timestamp) of its file

LeRobot packs many episodes into each data/video file; the reader here handles that (frames are
selected by ``dataset_from_index``/``episode_index`` and by each episode's video timestamps). The
writer stores one data file and one mp4 per camera per episode, which is an equally valid v3.0
layout (file index increments, ``chunk = n // chunks_size``, ``file = n % chunks_size``), and which
makes each episode an independent, atomic commit:

1. everything for the episode is first written under ``<root>/.robodual_staging/`` (mp4s, the data
   parquet, the rewritten episodes parquet, tasks, stats.json, info.json);
2. the staged files are moved into place with ``os.replace`` in the order videos, data, tasks,
   episodes, stats, info.json; info.json (``total_episodes``) is the commit point.

A process killed at any point leaves a dataset whose info.json names only complete episodes. The
reader trusts info.json (it ignores episode rows, tasks and files beyond it and recomputes stats from
per-episode stats when stats.json is ahead), and ``LeRobotDatasetWriter.create(..., resume=True)``
removes leftovers (staging, unreferenced files, extra rows) before appending.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import shutil
import uuid
import warnings
from collections.abc import Iterable, Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..atomic import atomic_write_json, json_default, temp_path
from .stats import aggregate_stats, compute_stats, image_stats_subsample

__all__ = [
    "CODEBASE_VERSION",
    "DEFAULT_FEATURES",
    "LeRobotDataset",
    "LeRobotDatasetWriter",
    "decode_video_frames",
    "encode_video",
]

CODEBASE_VERSION = "v3.0"
DEFAULT_CHUNK_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 500

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DEFAULT_DATA_PATH = "data/" + CHUNK_FILE_PATTERN + ".parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE_PATTERN + ".mp4"
DEFAULT_EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE_PATTERN + ".parquet"
STAGING_DIR = ".robodual_staging"

DEFAULT_FEATURES: dict[str, dict] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
_INT_DEFAULT_KEYS = ("frame_index", "episode_index", "index", "task_index")
_IMAGE_DTYPES = ("video", "image")
_RESERVED_EXTRA = {"info", "stats"}
_FILE_RE = re.compile(r"chunk-(\d+)[/\\]file-(\d+)\.(parquet|mp4)$")


# ----------------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------------
def _commit_replace(src: Path, dst: Path) -> None:
    """The one place files are moved into the dataset (tests patch it to simulate a kill)."""
    os.replace(src, dst)


def _dump_json(obj, path: Path) -> None:
    with open(path, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=4, ensure_ascii=False, default=json_default)


def _atomic_write_json(obj, path: Path) -> None:
    atomic_write_json(obj, path, indent=4)


def _atomic_write_table(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        pq.write_table(table, tmp, compression="snappy")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _load_json(path: Path, what: str):
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{what} {path} is not valid JSON: {e}") from e


def _chunk_file(n: int, chunks_size: int) -> tuple[int, int]:
    return n // chunks_size, n % chunks_size


def _file_number(chunk: int, file: int, chunks_size: int) -> int:
    return int(chunk) * chunks_size + int(file)


def _image_hwc(ft: Mapping) -> tuple[int, int, int]:
    """(H, W, C) of an image/video feature whose shape is HWC (LeRobot's norm) or CHW."""
    shape = [int(s) for s in ft["shape"]]
    names = ft.get("names")
    if isinstance(names, (list, tuple)) and len(names) == 3 and str(names[0]).startswith("channel"):
        return shape[1], shape[2], shape[0]
    return shape[0], shape[1], shape[2]


def _check_codebase_version(info: dict, where: Path) -> None:
    version = info.get("codebase_version")
    if not isinstance(version, str):
        raise ValueError(f"{where / INFO_PATH} has no codebase_version; expected {CODEBASE_VERSION!r}")
    m = re.fullmatch(r"v?(\d+)\.(\d+)", version)
    if m is None or int(m.group(1)) != 3:
        hint = ""
        if m is not None and int(m.group(1)) < 3:
            hint = (
                " It is an older LeRobot layout (per-episode files, meta/episodes.jsonl); convert it with "
                "LeRobot's `convert_dataset_v21_to_v30` script first."
            )
        raise ValueError(
            f"{where} has codebase_version {version!r}; this reader supports LeRobot {CODEBASE_VERSION} "
            f"(v3.x).{hint}"
        )


# ----------------------------------------------------------------------------------------------
# features
# ----------------------------------------------------------------------------------------------
def _normalize_user_features(features: Mapping, use_videos: bool) -> dict[str, dict]:
    if not isinstance(features, Mapping) or not features:
        raise ValueError("features must be a non-empty dict {key: {'dtype', 'shape', 'names'}}")
    out: dict[str, dict] = {}
    for key, ft in features.items():
        if not isinstance(key, str) or not key:
            raise ValueError(f"feature names must be non-empty strings, got {key!r}")
        if "/" in key:
            raise ValueError(f"feature name {key!r} contains '/', which LeRobot does not allow")
        if key in DEFAULT_FEATURES or key == "task":
            raise ValueError(
                f"feature {key!r} is reserved: LeRobot adds timestamp, frame_index, episode_index, index "
                "and task_index itself (and the task comes from add_episode's `task`)"
            )
        if not isinstance(ft, Mapping) or "dtype" not in ft or "shape" not in ft:
            raise ValueError(f"feature {key!r} must be a dict with 'dtype' and 'shape', got {ft!r}")
        dtype = str(ft["dtype"])
        try:
            shape = [int(s) for s in ft["shape"]]
        except TypeError as e:
            raise ValueError(f"feature {key!r}: shape must be a list of ints, got {ft['shape']!r}") from e
        if any(s <= 0 for s in shape):
            raise ValueError(f"feature {key!r}: shape must be positive, got {shape}")
        names = ft.get("names")
        if dtype in _IMAGE_DTYPES:
            if dtype == "video" and not use_videos:
                dtype = "image"
            if len(shape) != 3:
                raise ValueError(f"image feature {key!r} needs shape [height, width, channels], got {shape}")
            if names is None:
                names = ["height", "width", "channels"]
            h, w, c = _image_hwc({"shape": shape, "names": names})
            if c != 3:
                raise ValueError(f"image feature {key!r} must have 3 (RGB) channels, got shape {shape}")
        elif dtype == "string":
            raise NotImplementedError(f"feature {key!r}: string features are not supported by this writer")
        else:
            try:
                npd = np.dtype(dtype)
            except TypeError as e:
                raise ValueError(f"feature {key!r}: unknown dtype {dtype!r}") from e
            if not (np.issubdtype(npd, np.number) or npd == np.bool_):
                raise ValueError(f"feature {key!r}: dtype {dtype!r} is not numeric")
            if len(shape) != 1:
                raise NotImplementedError(
                    f"feature {key!r}: only 1-D features are supported (shape [d]), got {shape}"
                )
            if isinstance(names, (list, tuple)) and len(names) != shape[0]:
                raise ValueError(f"feature {key!r}: {len(names)} names for shape {shape}")
        out[key] = {"dtype": dtype, "shape": shape, "names": list(names) if isinstance(names, tuple) else names}
    return out


def _arrow_value_type(dtype: str) -> pa.DataType:
    if dtype == "bool":
        return pa.bool_()
    return pa.from_numpy_dtype(np.dtype(dtype))


def _hf_feature(ft: Mapping) -> dict | None:
    """The HF `datasets` feature (as serialized in parquet metadata) LeRobot uses for a feature."""
    if ft["dtype"] == "video":
        return None
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": ft["dtype"], "_type": "Value"}
    if list(ft["shape"]) == [1]:
        return value
    return {"feature": value, "length": int(ft["shape"][0]), "_type": "List"}


def _data_schema(features: Mapping) -> pa.Schema:
    fields = []
    hf = {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        if ft["dtype"] == "image":
            t = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        elif list(ft["shape"]) == [1]:
            t = _arrow_value_type(ft["dtype"])
        else:
            t = pa.list_(_arrow_value_type(ft["dtype"]), int(ft["shape"][0]))
        fields.append(pa.field(key, t))
        hf[key] = _hf_feature(ft)
    meta = {b"huggingface": json.dumps({"info": {"features": hf}}).encode()}
    return pa.schema(fields, metadata=meta)


# ----------------------------------------------------------------------------------------------
# tasks parquet (a pandas frame indexed by task string)
# ----------------------------------------------------------------------------------------------
def _tasks_table(tasks: list[str]) -> pa.Table:
    n = len(tasks)
    table = pa.table(
        {"task_index": pa.array(np.arange(n, dtype=np.int64)), "task": pa.array(tasks, type=pa.string())}
    )
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
             "metadata": {"encoding": "UTF-8"}}
        ],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _read_tasks(path: Path) -> list[str]:
    if not path.exists():
        raise FileNotFoundError(f"LeRobot dataset is missing {path}")
    table = pq.read_table(path)
    names = table.column_names
    task_col = None
    if "task" in names:
        task_col = "task"
    else:
        meta = table.schema.metadata or {}
        if b"pandas" in meta:
            idx = json.loads(meta[b"pandas"]).get("index_columns", [])
            if idx and isinstance(idx[0], str) and idx[0] in names:
                task_col = idx[0]
        if task_col is None and "__index_level_0__" in names:
            task_col = "__index_level_0__"
    if task_col is None or "task_index" not in names:
        raise ValueError(f"{path} does not look like LeRobot's tasks table (columns {names})")
    strings = table.column(task_col).to_pylist()
    indices = [int(i) for i in table.column("task_index").to_pylist()]
    by_index = dict(zip(indices, strings))
    if sorted(by_index) != list(range(len(strings))):
        raise ValueError(f"{path}: task_index values are not 0..{len(strings) - 1}: {sorted(by_index)}")
    return [by_index[i] for i in range(len(strings))]


# ----------------------------------------------------------------------------------------------
# episodes parquet
# ----------------------------------------------------------------------------------------------
def _episode_files(root: Path) -> list[Path]:
    return sorted((root / EPISODES_DIR).glob("*/*.parquet"))


def _split_episode_row(row: dict) -> tuple[dict, dict | None]:
    """(non-stats columns, {feature: {stat: array}} or None)."""
    meta, flat = {}, {}
    for k, v in row.items():
        if k.startswith("stats/"):
            if v is not None:
                flat[k[len("stats/"):]] = v
        else:
            meta[k] = v
    if not flat:
        return meta, None
    stats: dict[str, dict[str, np.ndarray]] = {}
    for k, v in flat.items():
        feat, _, stat = k.rpartition("/")
        if not feat:
            continue
        arr = np.asarray(v)
        if stat == "count":
            arr = arr.astype(np.int64).reshape(-1)
        else:
            arr = arr.astype(np.float64)
        stats.setdefault(feat, {})[stat] = arr
    return meta, stats


def _concat_promote(a: pa.Table | None, b: pa.Table) -> pa.Table:
    if a is None or a.num_rows == 0 and a.num_columns == 0:
        return b
    cols = {}
    for name in b.column_names:
        col = b.column(name)
        if name in a.column_names and a.schema.field(name).type != col.type:
            try:
                col = col.cast(a.schema.field(name).type)
            except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
                pass
        cols[name] = col
    b = pa.table(cols)
    return pa.concat_tables([a.replace_schema_metadata(None), b], promote_options="permissive")


# ----------------------------------------------------------------------------------------------
# video
# ----------------------------------------------------------------------------------------------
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


def _probe_video(path: Path) -> tuple[int | None, dict]:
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


class _VideoFileReader:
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


def _match_frames(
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
    reader = _VideoFileReader(Path(path), threads)
    try:
        margin = max(tolerance_s, 1e-3)
        times, images = reader.window(float(q.min()), float(q.max()), margin)
    finally:
        reader.close()
    pick = _match_frames(q, times, tolerance_s, str(path))
    return np.stack([images[j] for j in pick])


# ----------------------------------------------------------------------------------------------
# png (HF datasets' Image storage)
# ----------------------------------------------------------------------------------------------
def _encode_png(img: np.ndarray, compress_level: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img, mode=None).save(buf, format="PNG", compress_level=compress_level)
    return buf.getvalue()


def _decode_image(data: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        if im.mode != "RGB":
            im = im.convert("RGB")
        return np.asarray(im)


# ----------------------------------------------------------------------------------------------
# reader
# ----------------------------------------------------------------------------------------------
class LeRobotDataset:
    """A LeRobot v3.0 dataset on local disk (written by LeRobot or by :class:`LeRobotDatasetWriter`).

    Attributes: ``root``, ``info`` (meta/info.json), ``fps``, ``features`` (info["features"], shapes
    as lists), ``tasks`` (task strings by task_index), ``episodes`` (committed episodes' metadata rows,
    without the per-episode stats columns, ordered by episode_index), ``stats``
    (``{feature: {stat: np.ndarray}}``), ``num_episodes``, ``num_frames``, ``image_keys`` (features
    stored as video or image), ``video_keys``.

    ``tolerance_s``: how far (seconds) a decoded video frame may be from the requested timestamp
    (LeRobot's default 1e-4). ``num_threads``: threads for PNG decoding and for each video decoder.
    """

    def __init__(self, root: str | Path, *, tolerance_s: float = 1e-4, num_threads: int = 2):
        self.root = Path(root)
        self.tolerance_s = float(tolerance_s)
        self.num_threads = max(1, int(num_threads))
        if not self.root.exists():
            raise FileNotFoundError(f"LeRobot dataset root {self.root} does not exist")
        if not self.root.is_dir():
            raise NotADirectoryError(f"LeRobot dataset root {self.root} is not a directory")
        info_path = self.root / INFO_PATH
        if not info_path.exists():
            raise FileNotFoundError(
                f"{self.root} is not a LeRobot dataset: {INFO_PATH} is missing"
                + (" (the directory is empty)" if not any(self.root.iterdir()) else "")
            )
        info = _load_json(info_path, "LeRobot info file")
        if not isinstance(info, dict):
            raise ValueError(f"{info_path} must hold a JSON object")
        _check_codebase_version(info, self.root)
        missing = [k for k in ("fps", "features", "data_path", "total_episodes") if k not in info]
        if missing:
            raise ValueError(f"{info_path} lacks required keys {missing}")
        self.info: dict = info
        self.fps: int = int(info["fps"])
        self.features: dict[str, dict] = info["features"]
        for k in DEFAULT_FEATURES:
            if k not in self.features:
                raise ValueError(f"{info_path}: features lack the default feature {k!r}")
        self.video_keys = [k for k, ft in self.features.items() if ft["dtype"] == "video"]
        self.image_keys = [k for k, ft in self.features.items() if ft["dtype"] in _IMAGE_DTYPES]
        if self.video_keys and not info.get("video_path"):
            raise ValueError(f"{info_path}: video features {self.video_keys} but no video_path")
        self.chunks_size = int(info.get("chunks_size", DEFAULT_CHUNK_SIZE))
        total_episodes = int(info["total_episodes"])

        # tasks
        tasks_path = self.root / TASKS_PATH
        if tasks_path.exists():
            tasks = _read_tasks(tasks_path)
        elif total_episodes == 0:
            tasks = []
        else:
            raise FileNotFoundError(f"LeRobot dataset {self.root} is missing {TASKS_PATH}")
        n_tasks = int(info.get("total_tasks", len(tasks)))
        self.tasks: list[str] = tasks[:n_tasks] if n_tasks <= len(tasks) else tasks

        # episodes (info.json is the commit point: rows beyond total_episodes are ignored)
        rows: list[dict] = []
        files = _episode_files(self.root)
        if total_episodes > 0 and not files:
            raise FileNotFoundError(
                f"LeRobot dataset {self.root} says total_episodes={total_episodes} but has no "
                f"{EPISODES_DIR}/chunk-*/file-*.parquet"
            )
        for path in files:
            rows.extend(pq.read_table(path).to_pylist())
        seen: dict[int, dict] = {}
        for row in rows:
            if "episode_index" not in row:
                raise ValueError(f"episodes metadata under {self.root / EPISODES_DIR} lacks episode_index")
            ep = int(row["episode_index"])
            if ep < total_episodes:
                seen[ep] = row
        if len(seen) < total_episodes:
            warnings.warn(
                f"{self.root}: info.json says {total_episodes} episodes but episodes metadata has "
                f"{len(seen)} of them; loading those only",
                stacklevel=2,
            )
        self.episodes: list[dict] = []
        self._episode_stats: list[dict | None] = []
        for ep in sorted(seen):
            meta, st = _split_episode_row(seen[ep])
            for key in ("length", "dataset_from_index", "dataset_to_index", "data/chunk_index", "data/file_index"):
                if key not in meta or meta[key] is None:
                    raise ValueError(f"{self.root}: episode {ep} metadata lacks {key!r}")
            self.episodes.append(meta)
            self._episode_stats.append(st)
        self._episode_pos = {int(e["episode_index"]): i for i, e in enumerate(self.episodes)}

        # stats (recomputed from per-episode stats when stats.json disagrees with the committed frames)
        self.stats: dict[str, dict[str, np.ndarray]] = {}
        stats_path = self.root / STATS_PATH
        if stats_path.exists():
            raw = _load_json(stats_path, "LeRobot stats file") or {}
            self.stats = {
                k: {s: np.asarray(v) for s, v in d.items()} for k, d in raw.items() if isinstance(d, dict)
            }
        have_ep_stats = bool(self.episodes) and all(s is not None for s in self._episode_stats)
        count = self.stats.get("index", {}).get("count")
        if total_episodes == 0:
            self.stats = {}
        elif have_ep_stats and (
            not stats_path.exists()
            or (count is not None and int(np.asarray(count).reshape(-1)[0]) != self.num_frames)
        ):
            # stats.json is missing, or ahead of info.json after an interrupted commit
            self.stats = aggregate_stats(self._episode_stats)  # type: ignore[arg-type]

    # -- simple properties ---------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def num_frames(self) -> int:
        return int(sum(int(e["length"]) for e in self.episodes))

    @property
    def robot_type(self) -> str | None:
        return self.info.get("robot_type")

    def episode_stats(self, episode_index: int) -> dict | None:
        """Per-episode stats ``{feature: {stat: array}}`` from the episodes metadata (None if absent)."""
        return self._episode_stats[self._pos(episode_index)]

    def read_extra(self, name: str, default: Any = None) -> Any:
        """meta/<name>.json written by :meth:`LeRobotDatasetWriter.write_extra` (``default`` if absent)."""
        path = self.root / "meta" / f"{_extra_name(name)}.json"
        return _load_json(path, "extra metadata") if path.exists() else default

    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        return (
            f"LeRobotDataset({str(self.root)!r}, episodes={self.num_episodes}, frames={self.num_frames}, "
            f"fps={self.fps}, features={list(self.features)})"
        )

    def _pos(self, episode_index: int) -> int:
        try:
            return self._episode_pos[int(episode_index)]
        except KeyError:
            raise IndexError(
                f"episode {episode_index} is not in {self.root} (episodes: {self.num_episodes})"
            ) from None

    # -- tasks -----------------------------------------------------------------------------------
    def frame_tasks(self, task_index: np.ndarray | None = None) -> list[str]:
        """Task string of each frame (from ``task_index``, loaded if not given)."""
        if task_index is None:
            task_index = self.load_columns(["task_index"])["task_index"]
        return [self.tasks[int(i)] for i in np.asarray(task_index).reshape(-1)]

    def task_of_frame(self, index: int) -> str:
        """Task string of the frame with global ``index``."""
        for ep in self.episodes:
            if int(ep["dataset_from_index"]) <= index < int(ep["dataset_to_index"]):
                col = self.episode_frames(int(ep["episode_index"]), ["task_index"])["task_index"]
                return self.tasks[int(col[index - int(ep["dataset_from_index"])])]
        raise IndexError(f"frame index {index} is not in {self.root} (frames: {self.num_frames})")

    # -- data ------------------------------------------------------------------------------------
    def _resolve_keys(self, keys) -> list[str]:
        if keys is None:
            return list(self.features)
        if isinstance(keys, str):
            keys = [keys]
        keys = list(keys)
        unknown = [k for k in keys if k not in self.features]
        if unknown:
            raise KeyError(f"unknown feature(s) {unknown}; {self.root} has {list(self.features)}")
        return keys

    def load_columns(self, keys: Iterable[str] | str | None = None) -> dict[str, np.ndarray]:
        """All frames of the requested features (default: all), concatenated in ``index`` order.

        Non-image features come back as float32 ``(N, d)`` (``d = shape[0]``), ``episode_index``,
        ``frame_index``, ``task_index`` and ``index`` as int64 ``(N,)``, ``timestamp`` as float32
        ``(N,)``, images/videos as uint8 ``(N, H, W, 3)``.
        """
        eps = sorted(self.episodes, key=lambda e: int(e["dataset_from_index"]))
        return self._load(eps, self._resolve_keys(keys))

    def episode_frames(self, episode_index: int, keys: Iterable[str] | str | None = None) -> dict[str, np.ndarray]:
        """Like :meth:`load_columns` for one episode."""
        return self._load([self.episodes[self._pos(episode_index)]], self._resolve_keys(keys))

    def _data_path(self, ep: dict) -> Path:
        return self.root / self.info["data_path"].format(
            chunk_index=int(ep["data/chunk_index"]), file_index=int(ep["data/file_index"])
        )

    def _video_path(self, ep: dict, key: str) -> Path:
        ck, fk = f"videos/{key}/chunk_index", f"videos/{key}/file_index"
        if ep.get(ck) is None or ep.get(fk) is None:
            raise ValueError(f"{self.root}: episode {ep['episode_index']} has no video location for {key!r}")
        return self.root / self.info["video_path"].format(
            video_key=key, chunk_index=int(ep[ck]), file_index=int(ep[fk])
        )

    def _load(self, eps: list[dict], keys: list[str]) -> dict[str, np.ndarray]:
        video_keys = [k for k in keys if self.features[k]["dtype"] == "video"]
        table_keys = [k for k in keys if self.features[k]["dtype"] != "video"]
        need = list(dict.fromkeys([*table_keys, "episode_index", "index", "timestamp"]))
        lengths = np.array([int(e["length"]) for e in eps], dtype=np.int64)
        ep_ids = [int(e["episode_index"]) for e in eps]
        n_total = int(lengths.sum())

        # group episodes by data file, keep file order of first appearance
        by_file: dict[Path, list[int]] = {}
        for e in eps:
            by_file.setdefault(self._data_path(e), []).append(int(e["episode_index"]))
        tables = []
        for path, ids in by_file.items():
            if not path.exists():
                raise FileNotFoundError(f"{self.root}: data file {path} (episodes {ids[:5]}...) is missing")
            present = set(pq.read_schema(path).names)
            lacking = [c for c in need if c not in present]
            if lacking:
                raise ValueError(f"{path} lacks columns {lacking}")
            t = pq.read_table(path, columns=need)
            t = t.filter(pc.is_in(t.column("episode_index"), value_set=pa.array(ids, pa.int64())))
            tables.append(t.replace_schema_metadata(None))
        if tables:
            table = pa.concat_tables(tables)
            table = table.take(pc.sort_indices(table, sort_keys=[("index", "ascending")]))
        else:
            table = pa.table({c: pa.array([], pa.int64()) for c in need})
        got_eps = table.column("episode_index").to_numpy()
        expected = np.repeat(np.asarray(ep_ids, dtype=np.int64), lengths)
        if len(got_eps) != n_total or not np.array_equal(got_eps, expected):
            counts = {i: int((got_eps == i).sum()) for i in ep_ids[:10]}
            raise ValueError(
                f"{self.root}: data rows do not match the episodes metadata (expected {n_total} rows for "
                f"{len(ep_ids)} episodes, found {len(got_eps)}; rows per episode {counts} vs lengths "
                f"{dict(zip(ep_ids[:10], lengths[:10].tolist()))})"
            )

        out: dict[str, np.ndarray] = {}
        for key in table_keys:
            out[key] = self._column_to_numpy(key, table.column(key), n_total)

        if video_keys:
            ts = table.column("timestamp").to_numpy().astype(np.float64)
            offsets = np.concatenate([[0], np.cumsum(lengths)])
            for key in video_keys:
                h, w, c = _image_hwc(self.features[key])
                arr = None
                reader: _VideoFileReader | None = None
                try:
                    for i, e in enumerate(eps):
                        path = self._video_path(e, key)
                        if reader is None or reader.path != path:
                            if reader is not None:
                                reader.close()
                            if not path.exists():
                                raise FileNotFoundError(
                                    f"{self.root}: video {path} of episode {e['episode_index']} is missing"
                                )
                            reader = _VideoFileReader(path, self.num_threads)
                        from_ts = float(e.get(f"videos/{key}/from_timestamp") or 0.0)
                        q = from_ts + ts[offsets[i] : offsets[i + 1]]
                        if len(q) == 0:
                            continue
                        margin = max(self.tolerance_s, 0.5 / self.fps)
                        times, images = reader.window(float(q.min()), float(q.max()), margin)
                        pick = _match_frames(
                            q, times, self.tolerance_s, f"{path} (episode {e['episode_index']}, {key})"
                        )
                        if arr is None:
                            arr = np.empty((n_total, *images[0].shape), dtype=np.uint8)
                        dst = arr[offsets[i] : offsets[i + 1]]
                        for j, src in enumerate(pick):
                            dst[j] = images[src]
                finally:
                    if reader is not None:
                        reader.close()
                out[key] = arr if arr is not None else np.empty((0, h, w, c), dtype=np.uint8)
        return {k: out[k] for k in keys}

    def _column_to_numpy(self, key: str, col: pa.ChunkedArray, n: int) -> np.ndarray:
        ft = self.features[key]
        dtype = ft["dtype"]
        col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
        if dtype == "image":
            h, w, c = _image_hwc(ft)
            data = col.field("bytes").to_pylist()
            if any(d is None for d in data):
                raise ValueError(f"{self.root}: image column {key!r} has frames stored by path only (no bytes)")
            if n == 0:
                return np.empty((0, h, w, c), dtype=np.uint8)
            if self.num_threads > 1 and n >= 64:
                with ThreadPoolExecutor(self.num_threads) as ex:
                    imgs = list(ex.map(_decode_image, data, chunksize=32))
            else:
                imgs = [_decode_image(d) for d in data]
            return np.stack(imgs)
        if key in _INT_DEFAULT_KEYS:
            return np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.int64).reshape(-1)
        if key == "timestamp":
            return np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float32).reshape(-1)
        if dtype == "string":
            return np.asarray(col.to_pylist(), dtype=object)
        shape = [int(s) for s in ft["shape"]]
        d = int(np.prod(shape))
        t = col.type
        if pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t):
            if col.null_count:
                raise ValueError(f"{self.root}: column {key!r} has null rows")
            values = col.flatten()
            while pa.types.is_fixed_size_list(values.type) or pa.types.is_list(values.type):
                values = values.flatten()
            flat = np.asarray(values.to_numpy(zero_copy_only=False), dtype=np.float32)
        else:
            flat = np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float32)
        if flat.size != n * d:
            raise ValueError(f"{self.root}: column {key!r} has {flat.size} values, expected {n} x {shape}")
        return flat.reshape(n, d) if len(shape) == 1 else flat.reshape(n, *shape)


def _extra_name(name: str) -> str:
    if not isinstance(name, str):
        raise ValueError(f"extra metadata name must be a string, got {name!r}")
    if name.endswith(".json"):
        name = name[: -len(".json")]
    if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", name) or name in _RESERVED_EXTRA:
        raise ValueError(
            f"invalid extra metadata name {name!r}: use letters, digits, '_', '-', '.', and not "
            f"{sorted(_RESERVED_EXTRA)}"
        )
    return name


# ----------------------------------------------------------------------------------------------
# writer
# ----------------------------------------------------------------------------------------------
class LeRobotDatasetWriter:
    """Appends episodes to a LeRobot v3.0 dataset, one atomic commit per episode.

    Use :meth:`create`. Encoding options (keyword-only in ``create``): ``vcodec`` ("libx264"),
    ``pix_fmt`` ("yuv444p": full-resolution colour keeps few-pixel goal markers intact), ``crf`` (14), ``gop`` (2, LeRobot's default keyframe interval),
    ``preset`` ("medium"), ``encoder_threads`` (1), ``png_compress_level`` (6, for ``image`` storage),
    ``chunks_size`` (1000 files per chunk directory).
    """

    def __init__(self, *_, **__):
        raise TypeError("use LeRobotDatasetWriter.create(root, fps=..., features=...)")

    # -- construction ----------------------------------------------------------------------------
    @classmethod
    def create(
        cls,
        root: str | Path,
        *,
        fps: int,
        features: dict,
        robot_type: str | None = None,
        use_videos: bool = True,
        resume: bool = False,
        vcodec: str = "libx264",
        pix_fmt: str = "yuv444p",
        crf: int | None = 14,
        gop: int | None = 2,
        preset: str | None = "medium",
        encoder_threads: int = 1,
        png_compress_level: int = 6,
        chunks_size: int = DEFAULT_CHUNK_SIZE,
    ) -> LeRobotDatasetWriter:
        root = Path(root)
        if isinstance(fps, bool) or not float(fps).is_integer() or int(fps) <= 0:
            raise ValueError(f"fps must be a positive integer, got {fps!r}")
        fps = int(fps)
        user = _normalize_user_features(features, use_videos)
        if pix_fmt in ("yuv420p", "nv12", "yuvj420p"):
            for key, ft in user.items():
                if ft["dtype"] == "video":
                    h, w, _ = _image_hwc(ft)
                    if h % 2 or w % 2:
                        raise ValueError(
                            f"video feature {key!r} has odd size {h}x{w}, which {pix_fmt} cannot encode; "
                            "use pix_fmt='yuv444p' or dtype 'image'"
                        )
        if root.exists() and not root.is_dir():
            raise NotADirectoryError(f"dataset root {root} exists and is not a directory")

        self = object.__new__(cls)
        self.root = root
        self._closed = False
        self._enc = dict(
            vcodec=vcodec, pix_fmt=pix_fmt, crf=crf, gop=gop, preset=preset, threads=int(encoder_threads)
        )
        self._png_level = int(png_compress_level)

        if root.exists() and any(root.iterdir()):
            if not resume:
                raise FileExistsError(
                    f"dataset directory {root} already exists and is not empty. Pass --resume (resume=True) to "
                    "append episodes to the dataset there, or choose another directory."
                )
            self._reopen(fps, user, robot_type)
        else:
            root.mkdir(parents=True, exist_ok=True)
            self.info = {
                "codebase_version": CODEBASE_VERSION,
                "robot_type": robot_type,
                "total_episodes": 0,
                "total_frames": 0,
                "total_tasks": 0,
                "chunks_size": int(chunks_size),
                "data_files_size_in_mb": DEFAULT_DATA_FILE_SIZE_IN_MB,
                "video_files_size_in_mb": DEFAULT_VIDEO_FILE_SIZE_IN_MB,
                "fps": fps,
                "splits": {},
                "data_path": DEFAULT_DATA_PATH,
                "video_path": DEFAULT_VIDEO_PATH if use_videos else None,
                "features": {**user, **{k: dict(v) for k, v in DEFAULT_FEATURES.items()}},
            }
            self.tasks = []
            self._episodes = []
            self._episode_stats = []
            self._ep_file = (0, 0)
            self._ep_table = None
            self._next_data = 0
            self._next_video = {k: 0 for k, ft in user.items() if ft["dtype"] == "video"}
            _atomic_write_json(self.info, root / INFO_PATH)
        self._setup_keys()
        return self

    def _setup_keys(self):
        feats = self.info["features"]
        self.chunks_size = int(self.info.get("chunks_size", DEFAULT_CHUNK_SIZE))
        self.user_keys = [k for k in feats if k not in DEFAULT_FEATURES]
        self.video_keys = [k for k in self.user_keys if feats[k]["dtype"] == "video"]
        self.image_keys = [k for k in self.user_keys if feats[k]["dtype"] in _IMAGE_DTYPES]
        self._schema = _data_schema(feats)

    def _reopen(self, fps: int, user: dict, robot_type: str | None) -> None:
        root = self.root
        info_path = root / INFO_PATH
        if not info_path.exists():
            raise ValueError(
                f"cannot resume: {root} is not empty but has no {INFO_PATH}, so it is not a LeRobot dataset"
            )
        info = _load_json(info_path, "LeRobot info file")
        _check_codebase_version(info, root)
        problems = []
        if int(info.get("fps", -1)) != fps:
            problems.append(f"fps is {info.get('fps')} in the dataset, {fps} given")
        if robot_type is not None and info.get("robot_type") != robot_type:
            problems.append(f"robot_type is {info.get('robot_type')!r} in the dataset, {robot_type!r} given")
        stored = {k: v for k, v in info.get("features", {}).items() if k not in DEFAULT_FEATURES}
        for k in stored.keys() - user.keys():
            problems.append(f"feature {k!r} is in the dataset but not given")
        for k in user.keys() - stored.keys():
            problems.append(f"feature {k!r} is given but not in the dataset")
        for k in user.keys() & stored.keys():
            for attr in ("dtype", "shape", "names"):
                a, b = stored[k].get(attr), user[k].get(attr)
                if attr == "shape":
                    a, b = [int(x) for x in a], [int(x) for x in b]
                if attr == "names" and (a is None or b is None):
                    continue
                if a != b:
                    problems.append(f"feature {k!r}: {attr} is {a!r} in the dataset, {b!r} given")
        if problems:
            raise ValueError(f"cannot resume {root}: " + "; ".join(sorted(problems)))
        codec_names = {"libx264": "h264", "libx265": "hevc", "libsvtav1": "av1", "libaom-av1": "av1"}
        for k, ft in stored.items():
            vinfo = ft.get("info") or {}
            want_codec = codec_names.get(self._enc["vcodec"], self._enc["vcodec"])
            if ft.get("dtype") == "video" and vinfo and (
                vinfo.get("video.codec") not in (None, want_codec)
                or vinfo.get("video.pix_fmt") not in (None, self._enc["pix_fmt"])
            ):
                warnings.warn(
                    f"resuming {root}: {k!r} was encoded as {vinfo.get('video.codec')}/{vinfo.get('video.pix_fmt')}, "
                    f"new episodes will be {want_codec}/{self._enc['pix_fmt']} (loadable, but info.json describes "
                    "the first); pass vcodec=/pix_fmt= to match",
                    stacklevel=3,
                )
        if info.get("data_path") is None:
            raise ValueError(f"cannot resume {root}: info.json has no data_path")
        if any(ft["dtype"] == "video" for ft in user.values()) and not info.get("video_path"):
            raise ValueError(f"cannot resume {root}: video features but info.json has no video_path")

        total_episodes = int(info.get("total_episodes", 0))
        chunks_size = int(info.get("chunks_size", DEFAULT_CHUNK_SIZE))
        shutil.rmtree(root / STAGING_DIR, ignore_errors=True)

        # tasks: only those info.json counts
        tasks = _read_tasks(root / TASKS_PATH) if (root / TASKS_PATH).exists() else []
        n_tasks = int(info.get("total_tasks", len(tasks)))
        rewrite_tasks = len(tasks) > n_tasks
        tasks = tasks[:n_tasks]

        # episodes: committed rows only
        files = _episode_files(root)
        episodes: list[dict] = []
        ep_stats: list[dict | None] = []
        last_file, last_table, rewrite_last = None, None, False
        for path in files:
            table = pq.read_table(path)
            keep = pc.less(table.column("episode_index"), total_episodes)
            kept = table.filter(keep)
            if kept.num_rows != table.num_rows:
                rewrite_last = rewrite_last or (path == files[-1])
                if path != files[-1]:
                    _atomic_write_table(kept, path)
            for row in kept.to_pylist():
                meta, st = _split_episode_row(row)
                episodes.append(meta)
                ep_stats.append(st)
            last_file, last_table = path, kept
        episodes_order = np.argsort([int(e["episode_index"]) for e in episodes], kind="stable")
        episodes = [episodes[i] for i in episodes_order]
        ep_stats = [ep_stats[i] for i in episodes_order]
        if [int(e["episode_index"]) for e in episodes] != list(range(total_episodes)):
            raise ValueError(
                f"cannot resume {root}: info.json says {total_episodes} episodes but the episodes metadata "
                f"holds {len(episodes)} (was the dataset finalized by LeRobot?)"
            )
        if last_file is not None and last_table is not None and last_table.num_rows > 0:
            m = _FILE_RE.search(str(last_file.relative_to(root / EPISODES_DIR)))
            ep_file = (int(m.group(1)), int(m.group(2))) if m else (0, 0)
            if rewrite_last:
                _atomic_write_table(last_table, last_file)
        else:
            ep_file, last_table = (0, 0), None
            if last_file is not None and rewrite_last:
                last_file.unlink()

        # file numbering continues after the last referenced file of each stream
        def next_number(prefix: str) -> int:
            nums = [
                _file_number(e[f"{prefix}chunk_index"], e[f"{prefix}file_index"], chunks_size)
                for e in episodes
                if e.get(f"{prefix}chunk_index") is not None
            ]
            return max(nums) + 1 if nums else 0

        self.info = info
        self.tasks = tasks
        self._episodes = episodes
        self._ep_file = ep_file
        self._ep_table = last_table
        self._next_data = next_number("data/")
        self._next_video = {
            k: next_number(f"videos/{k}/") for k, ft in user.items() if ft["dtype"] == "video"
        }
        if all(s is not None for s in ep_stats):
            self._episode_stats = ep_stats
        else:  # some episodes carry no stats: keep the dataset's stats.json as one aggregate part
            base = {}
            if (root / STATS_PATH).exists():
                raw = _load_json(root / STATS_PATH, "LeRobot stats file")
                base = {k: {s: np.asarray(v) for s, v in d.items()} for k, d in raw.items()}
            self._episode_stats = [base] if base else []

        # remove files an interrupted commit left behind (never referenced, past the last used number)
        self._remove_orphans(root / "data", self._next_data, chunks_size, ".parquet")
        for k, n in self._next_video.items():
            self._remove_orphans(root / "videos" / k, n, chunks_size, ".mp4")
        if rewrite_tasks:
            _atomic_write_table(_tasks_table(tasks), root / TASKS_PATH)
        if self._episode_stats and episodes:
            current = self._load_stats_json()
            count = current.get("index", {}).get("count") if current else None
            total_frames = sum(int(e["length"]) for e in episodes)
            if count is None or int(np.asarray(count).reshape(-1)[0]) != total_frames:
                _atomic_write_json(_serialize_stats(aggregate_stats(self._episode_stats)), root / STATS_PATH)

    def _load_stats_json(self) -> dict:
        path = self.root / STATS_PATH
        return _load_json(path, "LeRobot stats file") if path.exists() else {}

    @staticmethod
    def _remove_orphans(directory: Path, first_unused: int, chunks_size: int, suffix: str) -> None:
        if not directory.exists():
            return
        for path in directory.glob(f"chunk-*/file-*{suffix}"):
            m = _FILE_RE.search(str(path.relative_to(directory)))
            if m and _file_number(int(m.group(1)), int(m.group(2)), chunks_size) >= first_unused:
                path.unlink()
        for path in directory.glob(f"chunk-*/.*{suffix}*.tmp"):
            path.unlink()

    # -- properties ------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    @property
    def num_frames(self) -> int:
        return int(self.info["total_frames"])

    @property
    def episodes(self) -> list[dict]:
        """Committed episodes' metadata (episode_index, tasks, length, locations, ...)."""
        return [dict(e) for e in self._episodes]

    @property
    def fps(self) -> int:
        return int(self.info["fps"])

    @property
    def features(self) -> dict:
        return self.info["features"]

    # -- extras ----------------------------------------------------------------------------------
    def write_extra(self, name: str, obj: dict) -> None:
        """Atomically write ``obj`` (JSON-serializable; numpy values allowed) to meta/<name>.json."""
        self._check_open()
        path = self.root / "meta" / f"{_extra_name(name)}.json"
        json.dumps(obj, default=json_default)  # fail before touching the disk
        _atomic_write_json(obj, path)

    def read_extra(self, name: str, default: Any = None) -> Any:
        path = self.root / "meta" / f"{_extra_name(name)}.json"
        return _load_json(path, "extra metadata") if path.exists() else default

    # -- writing ---------------------------------------------------------------------------------
    def _check_open(self):
        if self._closed:
            raise RuntimeError(f"writer for {self.root} is closed")

    def _validate(self, frames: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], int]:
        if not isinstance(frames, Mapping):
            raise ValueError("frames must be a dict {feature key: (T, ...) array}")
        given, expected = set(frames), set(self.user_keys)
        if given != expected:
            msg = []
            if expected - given:
                msg.append(f"missing features {sorted(expected - given)}")
            if given - expected:
                msg.append(f"unknown features {sorted(given - expected)} (dataset has {self.user_keys})")
            raise ValueError("add_episode: " + "; ".join(msg))
        arrays: dict[str, np.ndarray] = {}
        lengths: dict[str, int] = {}
        feats = self.info["features"]
        for key in self.user_keys:
            ft = feats[key]
            value = frames[key]
            if hasattr(value, "detach") and hasattr(value, "cpu"):  # torch tensor
                value = value.detach().cpu().numpy()
            arr = np.asarray(value)
            if ft["dtype"] in _IMAGE_DTYPES:
                h, w, c = _image_hwc(ft)
                if arr.ndim == 4 and arr.shape[1:] == (c, h, w) and (c, h, w) != (h, w, c):
                    arr = arr.transpose(0, 2, 3, 1)
                if arr.ndim != 4 or arr.shape[1:] != (h, w, c):
                    raise ValueError(
                        f"feature {key!r}: expected images of shape (T, {h}, {w}, {c}), got {arr.shape}"
                    )
                if arr.dtype != np.uint8:
                    raise ValueError(
                        f"feature {key!r}: images must be uint8 (0..255), got {arr.dtype}; convert with "
                        "(x * 255).round().astype(np.uint8) if they are floats in [0, 1]"
                    )
                arr = np.ascontiguousarray(arr)
            else:
                d = int(ft["shape"][0])
                if arr.ndim == 1 and d == 1:
                    arr = arr.reshape(-1, 1)
                if arr.ndim != 2 or arr.shape[1] != d:
                    raise ValueError(f"feature {key!r}: expected shape (T, {d}), got {arr.shape}")
                if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
                    raise ValueError(f"feature {key!r}: expected numeric values ({ft['dtype']}), got {arr.dtype}")
                target = np.dtype(ft["dtype"])
                if np.issubdtype(target, np.integer) and np.issubdtype(arr.dtype, np.floating):
                    if not np.array_equal(arr, np.round(arr)):
                        raise ValueError(f"feature {key!r}: dtype {ft['dtype']} but got non-integer floats")
                if np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all():
                    raise ValueError(f"feature {key!r} contains NaN or inf")
                arr = np.ascontiguousarray(arr.astype(target, copy=False))
            arrays[key] = arr
            lengths[key] = arr.shape[0]
        if len(set(lengths.values())) != 1:
            raise ValueError(f"add_episode: features have different numbers of frames: {lengths}")
        t = next(iter(lengths.values()))
        if t == 0:
            raise ValueError("add_episode: an episode needs at least one frame")
        return arrays, t

    def add_episode(self, frames: dict[str, np.ndarray], task: str) -> int:
        """Validate, write and atomically commit one episode; returns its episode_index."""
        self._check_open()
        if not isinstance(task, str) or not task:
            raise ValueError(f"task must be a non-empty string, got {task!r}")
        arrays, T = self._validate(frames)
        info = self.info
        feats = info["features"]
        fps = self.fps
        ep_idx = self.num_episodes
        from_idx = int(info["total_frames"])
        tasks = list(self.tasks)
        if task in tasks:
            task_index = tasks.index(task)
        else:
            task_index = len(tasks)
            tasks.append(task)

        frame_index = np.arange(T, dtype=np.int64)
        columns: dict[str, np.ndarray] = dict(arrays)
        columns["timestamp"] = (frame_index / fps).astype(np.float32)
        columns["frame_index"] = frame_index
        columns["episode_index"] = np.full(T, ep_idx, dtype=np.int64)
        columns["index"] = np.arange(from_idx, from_idx + T, dtype=np.int64)
        columns["task_index"] = np.full(T, task_index, dtype=np.int64)

        # per-episode stats, for every feature (LeRobot includes the default ones)
        ep_stats: dict[str, dict[str, np.ndarray]] = {}
        for key, ft in feats.items():
            if ft["dtype"] in _IMAGE_DTYPES:
                ep_stats[key] = compute_stats(image_stats_subsample(columns[key]), is_image=True)
            else:
                ep_stats[key] = compute_stats(columns[key], is_image=False)

        staging = self.root / STAGING_DIR / uuid.uuid4().hex
        staging.mkdir(parents=True)
        moves: list[tuple[Path, Path]] = []
        try:
            # videos
            video_meta: dict[str, Any] = {}
            new_video_info = {}
            for key in self.video_keys:
                chunk, file = _chunk_file(self._next_video[key], self.chunks_size)
                final = self.root / info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file)
                staged = staging / f"video-{len(moves)}.mp4"
                encode_video(staged, columns[key], fps, **self._enc)
                n_frames, vinfo = _probe_video(staged)
                if n_frames is not None and n_frames != T:
                    raise RuntimeError(f"encoding {key!r}: wrote {n_frames} frames instead of {T}")
                if not feats[key].get("info"):
                    new_video_info[key] = vinfo
                moves.append((staged, final))
                video_meta[f"videos/{key}/chunk_index"] = chunk
                video_meta[f"videos/{key}/file_index"] = file
                video_meta[f"videos/{key}/from_timestamp"] = 0.0
                video_meta[f"videos/{key}/to_timestamp"] = T / fps

            # data parquet
            chunk, file = _chunk_file(self._next_data, self.chunks_size)
            data_staged = staging / "data.parquet"
            pq.write_table(self._data_table(columns, T), data_staged, compression="snappy")
            moves.append((data_staged, self.root / info["data_path"].format(chunk_index=chunk, file_index=file)))

            # the episode's metadata row, columns in LeRobot's order
            row: dict[str, Any] = {
                "episode_index": ep_idx,
                "tasks": [task],
                "length": T,
                "data/chunk_index": chunk,
                "data/file_index": file,
                "dataset_from_index": from_idx,
                "dataset_to_index": from_idx + T,
                **video_meta,
            }
            for feat, st in ep_stats.items():
                for stat, value in st.items():
                    row[f"stats/{feat}/{stat}"] = np.asarray(value).tolist()
            row["meta/episodes/chunk_index"] = self._ep_file[0]
            row["meta/episodes/file_index"] = self._ep_file[1]

            # tasks
            if len(tasks) != len(self.tasks):
                tasks_staged = staging / "tasks.parquet"
                pq.write_table(_tasks_table(tasks), tasks_staged)
                moves.append((tasks_staged, self.root / TASKS_PATH))

            # episodes metadata (the current file, rewritten whole)
            ep_table = _concat_promote(self._ep_table, pa.Table.from_pylist([row]))
            ep_staged = staging / "episodes.parquet"
            pq.write_table(ep_table, ep_staged, compression="snappy")
            ep_final = self.root / DEFAULT_EPISODES_PATH.format(
                chunk_index=self._ep_file[0], file_index=self._ep_file[1]
            )
            moves.append((ep_staged, ep_final))

            # stats over all committed episodes + this one
            all_stats = [*self._episode_stats, ep_stats]
            stats_staged = staging / "stats.json"
            _dump_json(_serialize_stats(aggregate_stats(all_stats), order=list(feats)), stats_staged)
            moves.append((stats_staged, self.root / STATS_PATH))

            # info.json last: the commit point
            new_info = json.loads(json.dumps(info, default=json_default))
            for key, vinfo in new_video_info.items():
                new_info["features"][key]["info"] = vinfo
            new_info["total_episodes"] = ep_idx + 1
            new_info["total_frames"] = from_idx + T
            new_info["total_tasks"] = len(tasks)
            new_info["splits"] = {"train": f"0:{ep_idx + 1}"}
            info_staged = staging / "info.json"
            _dump_json(new_info, info_staged)
            moves.append((info_staged, self.root / INFO_PATH))

            for staged, final in moves:
                final.parent.mkdir(parents=True, exist_ok=True)
                _commit_replace(staged, final)
        finally:
            shutil.rmtree(staging, ignore_errors=True)

        # committed: update in-memory state
        self.info = new_info
        self.tasks = tasks
        self._ep_table = ep_table
        self._episodes.append({k: v for k, v in row.items() if not k.startswith("stats/")})
        self._episode_stats.append(ep_stats)
        self._next_data += 1
        for key in self.video_keys:
            self._next_video[key] += 1
        return ep_idx

    def _data_table(self, columns: dict[str, np.ndarray], T: int) -> pa.Table:
        arrays = []
        feats = self.info["features"]
        for field in self._schema:
            key = field.name
            ft = feats[key]
            if ft["dtype"] == "image":
                data = [_encode_png(img, self._png_level) for img in columns[key]]
                arr = pa.StructArray.from_arrays(
                    [pa.array(data, pa.binary()), pa.array([f"frame-{i:06d}.png" for i in range(T)], pa.string())],
                    names=["bytes", "path"],
                )
            elif pa.types.is_fixed_size_list(field.type):
                values = np.ascontiguousarray(columns[key]).reshape(-1)
                arr = pa.FixedSizeListArray.from_arrays(pa.array(values, field.type.value_type), field.type.list_size)
            else:
                arr = pa.array(np.asarray(columns[key]).reshape(-1), field.type)
            arrays.append(arr)
        return pa.Table.from_arrays(arrays, schema=self._schema)

    # -- closing ---------------------------------------------------------------------------------
    def close(self) -> None:
        """Finish writing (every episode is already committed; this removes the staging folder)."""
        if self._closed:
            return
        self._closed = True
        shutil.rmtree(self.root / STAGING_DIR, ignore_errors=True)

    def __enter__(self) -> LeRobotDatasetWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"LeRobotDatasetWriter({str(self.root)!r}, episodes={self.num_episodes}, frames={self.num_frames})"


def _serialize_stats(stats: dict, order: list[str] | None = None) -> dict:
    keys = [k for k in (order or []) if k in stats] + [k for k in stats if k not in (order or [])]
    return {k: {s: np.asarray(v).tolist() for s, v in stats[k].items()} for k in keys}
