"""The writer: :class:`LeRobotDatasetWriter`, appending episodes to a LeRobot v3.0 dataset, one
atomic commit per episode (the protocol is described in :mod:`robodual.data.lerobot`)."""

from __future__ import annotations

import json
import os
import shutil
import uuid
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ...atomic import atomic_file, atomic_write_json, json_default
from ..stats import aggregate_stats, compute_stats, image_stats_subsample
from .layout import (
    DEFAULT_CHUNK_SIZE,
    DEFAULT_EPISODES_PATH,
    EPISODES_DIR,
    FILE_RE,
    INFO_PATH,
    STAGING_DIR,
    STATS_PATH,
    TASKS_PATH,
    chunk_file,
    extra_path,
    file_number,
    new_info,
    read_committed_metadata,
    read_extra,
    read_stats_json,
    remove_orphans,
    stats_count,
)
from .schema import (
    DEFAULT_FEATURES,
    IMAGE_DTYPES,
    concat_promote,
    data_schema,
    data_table,
    feature_mismatches,
    normalize_user_features,
    tasks_table,
    validate_frames,
)
from .video import check_encodable, encode_video, probe_video


def _commit_replace(src: Path, dst: Path) -> None:
    """The one place files are moved into the dataset (tests patch it to simulate a kill)."""
    os.replace(src, dst)


def _dump_json(obj, path: Path) -> None:
    with open(path, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=4, ensure_ascii=False, default=json_default)


def _atomic_write_json(obj, path: Path) -> None:
    atomic_write_json(obj, path, indent=4)


def _write_table(table: pa.Table, path: Path) -> None:
    with atomic_file(path) as tmp:
        pq.write_table(table, tmp, compression="snappy")


def _serialize_stats(stats: dict, order: list[str] | None = None) -> dict:
    keys = [k for k in (order or []) if k in stats] + [k for k in stats if k not in (order or [])]
    return {k: {s: np.asarray(v).tolist() for s, v in stats[k].items()} for k in keys}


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
        user = normalize_user_features(features, use_videos)
        check_encodable(user, pix_fmt)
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
            self.info = new_info(fps, user, robot_type, int(chunks_size), use_videos)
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
        self.image_keys = [k for k in self.user_keys if feats[k]["dtype"] in IMAGE_DTYPES]
        self._schema = data_schema(feats)

    def _reopen(self, fps: int, user: dict, robot_type: str | None) -> None:
        root = self.root
        if not (root / INFO_PATH).exists():
            raise ValueError(
                f"cannot resume: {root} is not empty but has no {INFO_PATH}, so it is not a LeRobot dataset"
            )
        meta = read_committed_metadata(root)
        info = meta.info
        self._check_resumable(info, fps, user, robot_type)
        total_episodes = meta.total_episodes
        chunks_size = int(info.get("chunks_size", DEFAULT_CHUNK_SIZE))
        shutil.rmtree(root / STAGING_DIR, ignore_errors=True)

        # episodes: committed rows only (the shared reading drops rows beyond info.json's count)
        episodes, ep_stats = meta.episodes, meta.episode_stats
        if [int(e["episode_index"]) for e in episodes] != list(range(total_episodes)):
            raise ValueError(
                f"cannot resume {root}: info.json says {total_episodes} episodes but the episodes metadata "
                f"holds {len(episodes)} (was the dataset finalized by LeRobot?)"
            )
        files = meta.episode_files
        for f in files[:-1]:
            if f.dropped:
                _write_table(f.table, f.path)
        last = files[-1] if files else None
        if last is not None and last.table.num_rows > 0:
            m = FILE_RE.search(str(last.path.relative_to(root / EPISODES_DIR)))
            ep_file = (int(m.group(1)), int(m.group(2))) if m else (0, 0)
            last_table = last.table
            if last.dropped:
                _write_table(last_table, last.path)
        else:
            ep_file, last_table = (0, 0), None
            if last is not None and last.dropped:
                last.path.unlink()

        # file numbering continues after the last referenced file of each stream
        def next_number(prefix: str) -> int:
            nums = [
                file_number(e[f"{prefix}chunk_index"], e[f"{prefix}file_index"], chunks_size)
                for e in episodes
                if e.get(f"{prefix}chunk_index") is not None
            ]
            return max(nums) + 1 if nums else 0

        self.info = info
        self.tasks = meta.tasks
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
            base = read_stats_json(root)
            self._episode_stats = [base] if base else []

        # remove what an interrupted commit left behind (files never referenced, past the last used
        # number; tasks info.json does not count; stats.json ahead of info.json)
        remove_orphans(root / "data", self._next_data, chunks_size, ".parquet")
        for k, n in self._next_video.items():
            remove_orphans(root / "videos" / k, n, chunks_size, ".mp4")
        if meta.stored_tasks > len(meta.tasks):
            _write_table(tasks_table(self.tasks), root / TASKS_PATH)
        if self._episode_stats and episodes:
            count = stats_count(read_stats_json(root))
            if count is None or count != sum(int(e["length"]) for e in episodes):
                _atomic_write_json(_serialize_stats(aggregate_stats(self._episode_stats)), root / STATS_PATH)

    def _check_resumable(self, info: dict, fps: int, user: dict, robot_type: str | None) -> None:
        """Refuse to resume a dataset whose fps, robot type or features differ from those given."""
        root = self.root
        problems = []
        if int(info.get("fps", -1)) != fps:
            problems.append(f"fps is {info.get('fps')} in the dataset, {fps} given")
        if robot_type is not None and info.get("robot_type") != robot_type:
            problems.append(f"robot_type is {info.get('robot_type')!r} in the dataset, {robot_type!r} given")
        stored = {k: v for k, v in info.get("features", {}).items() if k not in DEFAULT_FEATURES}
        problems += feature_mismatches(stored, user)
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
                    stacklevel=4,
                )
        if info.get("data_path") is None:
            raise ValueError(f"cannot resume {root}: info.json has no data_path")
        if any(ft["dtype"] == "video" for ft in user.values()) and not info.get("video_path"):
            raise ValueError(f"cannot resume {root}: video features but info.json has no video_path")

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
        path = extra_path(self.root, name)
        json.dumps(obj, default=json_default)  # fail before touching the disk
        _atomic_write_json(obj, path)

    def read_extra(self, name: str, default: Any = None) -> Any:
        return read_extra(self.root, name, default)

    # -- writing ---------------------------------------------------------------------------------
    def _check_open(self):
        if self._closed:
            raise RuntimeError(f"writer for {self.root} is closed")

    def add_episode(self, frames: dict[str, np.ndarray], task: str) -> int:
        """Validate, write and atomically commit one episode; returns its episode_index."""
        self._check_open()
        if not isinstance(task, str) or not task:
            raise ValueError(f"task must be a non-empty string, got {task!r}")
        arrays, T = validate_frames(frames, self.info["features"], self.user_keys)
        info = self.info
        feats = info["features"]
        ep_idx = self.num_episodes
        from_idx = int(info["total_frames"])
        tasks = list(self.tasks)
        if task in tasks:
            task_index = tasks.index(task)
        else:
            task_index = len(tasks)
            tasks.append(task)

        columns = self._columns(arrays, T, ep_idx, from_idx, task_index)
        ep_stats = self._stats_of(columns)
        staging = self.root / STAGING_DIR / uuid.uuid4().hex
        staging.mkdir(parents=True)
        moves: list[tuple[Path, Path]] = []
        try:
            video_meta, new_video_info = self._stage_videos(staging, columns, T, moves)

            # data parquet
            chunk, file = chunk_file(self._next_data, self.chunks_size)
            data_staged = staging / "data.parquet"
            pq.write_table(data_table(self._schema, feats, columns, T, self._png_level), data_staged, compression="snappy")
            moves.append((data_staged, self.root / info["data_path"].format(chunk_index=chunk, file_index=file)))

            row = self._episode_row(ep_idx, task, T, chunk, file, from_idx, video_meta, ep_stats)

            # tasks
            if len(tasks) != len(self.tasks):
                tasks_staged = staging / "tasks.parquet"
                pq.write_table(tasks_table(tasks), tasks_staged)
                moves.append((tasks_staged, self.root / TASKS_PATH))

            # episodes metadata (the current file, rewritten whole)
            ep_table = concat_promote(self._ep_table, pa.Table.from_pylist([row]))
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
            new_info = self._next_info(new_video_info, ep_idx + 1, from_idx + T, len(tasks))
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

    def _columns(self, arrays: dict[str, np.ndarray], T: int, ep_idx: int, from_idx: int,
                 task_index: int) -> dict[str, np.ndarray]:
        """The episode's user features plus LeRobot's default columns."""
        frame_index = np.arange(T, dtype=np.int64)
        columns: dict[str, np.ndarray] = dict(arrays)
        columns["timestamp"] = (frame_index / self.fps).astype(np.float32)
        columns["frame_index"] = frame_index
        columns["episode_index"] = np.full(T, ep_idx, dtype=np.int64)
        columns["index"] = np.arange(from_idx, from_idx + T, dtype=np.int64)
        columns["task_index"] = np.full(T, task_index, dtype=np.int64)
        return columns

    def _stats_of(self, columns: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
        """Per-episode stats of every feature (LeRobot includes the default ones)."""
        out: dict[str, dict[str, np.ndarray]] = {}
        for key, ft in self.info["features"].items():
            if ft["dtype"] in IMAGE_DTYPES:
                out[key] = compute_stats(image_stats_subsample(columns[key]), is_image=True)
            else:
                out[key] = compute_stats(columns[key], is_image=False)
        return out

    def _stage_videos(self, staging: Path, columns: dict[str, np.ndarray], T: int,
                      moves: list[tuple[Path, Path]]) -> tuple[dict[str, Any], dict[str, Any]]:
        """Encode each camera's video into `staging` (its move appended to `moves`); returns the
        episode row's video columns and the video info of features that have none yet."""
        feats, fps = self.info["features"], self.fps
        video_meta: dict[str, Any] = {}
        new_video_info = {}
        for key in self.video_keys:
            chunk, file = chunk_file(self._next_video[key], self.chunks_size)
            final = self.root / self.info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file)
            staged = staging / f"video-{len(moves)}.mp4"
            encode_video(staged, columns[key], fps, **self._enc)
            n_frames, vinfo = probe_video(staged)
            if n_frames is not None and n_frames != T:
                raise RuntimeError(f"encoding {key!r}: wrote {n_frames} frames instead of {T}")
            if not feats[key].get("info"):
                new_video_info[key] = vinfo
            moves.append((staged, final))
            video_meta[f"videos/{key}/chunk_index"] = chunk
            video_meta[f"videos/{key}/file_index"] = file
            video_meta[f"videos/{key}/from_timestamp"] = 0.0
            video_meta[f"videos/{key}/to_timestamp"] = T / fps
        return video_meta, new_video_info

    def _episode_row(self, ep_idx: int, task: str, T: int, chunk: int, file: int, from_idx: int,
                     video_meta: dict[str, Any], ep_stats: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
        """The episode's metadata row, columns in LeRobot's order."""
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
        return row

    def _next_info(self, new_video_info: dict[str, Any], episodes: int, frames: int, n_tasks: int) -> dict:
        """info.json after this episode (a copy; the current one is unchanged until the commit)."""
        new_info = json.loads(json.dumps(self.info, default=json_default))
        for key, vinfo in new_video_info.items():
            new_info["features"][key]["info"] = vinfo
        new_info["total_episodes"] = episodes
        new_info["total_frames"] = frames
        new_info["total_tasks"] = n_tasks
        new_info["splits"] = {"train": f"0:{episodes}"}
        return new_info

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

