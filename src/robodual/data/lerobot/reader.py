"""The reader: :class:`LeRobotDataset`, a LeRobot v3.0 dataset on local disk."""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..stats import aggregate_stats
from .images import decode_image
from .layout import DEFAULT_CHUNK_SIZE, STATS_PATH, read_committed_metadata, read_extra, read_stats_json, stats_count
from .schema import IMAGE_DTYPES, INT_DEFAULT_KEYS, image_hwc
from .video import VideoFileReader, match_frames

#: meta/<name>.json holding each task's instruction phrasings (see :meth:`LeRobotDataset.phrasings`).
PHRASINGS_META = "robodual_phrasings"


class LeRobotDataset:
    """A LeRobot v3.0 dataset on local disk (written by LeRobot or by :class:`LeRobotDatasetWriter`).

    Attributes: ``root``, ``info`` (meta/info.json), ``fps``, ``features`` (info["features"], shapes
    as lists), ``tasks`` (task strings by task_index), ``episodes`` (committed episodes' metadata rows,
    without the per-episode stats columns, ordered by episode_index), ``stats``
    (``{feature: {stat: np.ndarray}}``), ``num_episodes``, ``num_frames``, ``image_keys`` (features
    stored as video or image), ``video_keys``.

    Per-episode stats stay in the episodes tables until asked for (:meth:`episode_stats`), so a
    dataset of many episodes opens fast and small; :meth:`iter_frames` streams a camera's frames.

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
        meta = read_committed_metadata(self.root, lazy_stats=True)
        info = meta.info
        self.info: dict = info
        self.fps: int = int(info["fps"])
        self.features: dict[str, dict] = info["features"]
        self.video_keys = [k for k, ft in self.features.items() if ft["dtype"] == "video"]
        self.image_keys = [k for k, ft in self.features.items() if ft["dtype"] in IMAGE_DTYPES]
        self.chunks_size = int(info.get("chunks_size", DEFAULT_CHUNK_SIZE))
        total_episodes = meta.total_episodes
        self.tasks: list[str] = meta.tasks

        # episodes (info.json is the commit point: rows beyond total_episodes are ignored; of rows
        # repeated for one episode, the last is used)
        committed = {int(e["episode_index"]): i for i, e in enumerate(meta.episodes)}
        if len(committed) < total_episodes:
            warnings.warn(
                f"{self.root}: info.json says {total_episodes} episodes but episodes metadata has "
                f"{len(committed)} of them; loading those only",
                stacklevel=2,
            )
        self.episodes: list[dict] = [meta.episodes[i] for i in committed.values()]
        self._episode_stats = meta.episode_stats  # decoded per episode when asked for
        self._stats_row = list(committed.values())
        self._episode_pos = {int(e["episode_index"]): i for i, e in enumerate(self.episodes)}

        # stats (recomputed from per-episode stats when stats.json disagrees with the committed frames)
        self.stats: dict[str, dict[str, np.ndarray]] = read_stats_json(self.root)
        count = stats_count(self.stats)
        if total_episodes == 0:
            self.stats = {}
        elif self.episodes and (
            not (self.root / STATS_PATH).exists() or (count is not None and count != self.num_frames)
        ):
            # stats.json is missing, or ahead of info.json after an interrupted commit
            ep_stats = [self._episode_stats[i] for i in self._stats_row]
            if all(st is not None for st in ep_stats):
                self.stats = aggregate_stats(ep_stats)  # type: ignore[arg-type]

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
        return self._episode_stats[self._stats_row[self._pos(episode_index)]]

    def read_extra(self, name: str, default: Any = None) -> Any:
        """meta/<name>.json written by :meth:`LeRobotDatasetWriter.write_extra` (``default`` if absent)."""
        return read_extra(self.root, name, default)

    def phrasings(self) -> dict[str, list[str]]:
        """Each task's instruction phrasings, from meta/robodual_phrasings.json
        (``{task string as in meta/tasks.parquet: [phrasing, ...]}``, written by ``collect`` or by
        hand). A task the file does not name, or every task when there is no file, gets
        ``[task]``; entries for tasks the dataset does not have are ignored; duplicates are dropped
        (first occurrence kept). Training with instruction augmentation draws one per sample."""
        raw = self.read_extra(PHRASINGS_META)
        out = {task: [task] for task in self.tasks}
        if raw is None:
            return out
        where = f"{self.root}/meta/{PHRASINGS_META}.json"
        if not isinstance(raw, dict):
            raise ValueError(f"{where}: expected a JSON object {{task: [phrasing, ...]}}, got {type(raw).__name__}")
        for task, items in raw.items():
            if not (isinstance(items, list) and items and all(isinstance(x, str) and x.strip() for x in items)):
                raise ValueError(f"{where}: task {task!r} must map to a non-empty list of non-empty strings")
            if task in out:
                out[task] = list(dict.fromkeys(items))
        return out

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
                h, w, c = image_hwc(self.features[key])
                arr = None
                for i, images in self._video_episodes(eps, key, ts, offsets):
                    if arr is None:
                        arr = np.empty((n_total, *images.shape[1:]), dtype=np.uint8)
                    arr[offsets[i] : offsets[i + 1]] = images
                out[key] = arr if arr is not None else np.empty((0, h, w, c), dtype=np.uint8)
        return {k: out[k] for k in keys}

    def _video_episodes(
        self, eps: list[dict], key: str, ts: np.ndarray, offsets: np.ndarray
    ) -> Iterator[tuple[int, np.ndarray]]:
        """(i, the frames (length, H, W, 3) of ``eps[i]``) for each episode with frames, in order;
        ``ts``: every frame's timestamp, ``offsets``: where each episode's frames start in ``ts``.
        One decoder stays open while consecutive episodes share a video file."""
        reader: VideoFileReader | None = None
        try:
            for i, e in enumerate(eps):
                path = self._video_path(e, key)
                if reader is None or reader.path != path:
                    if reader is not None:
                        reader.close()
                        reader = None
                    if not path.exists():
                        raise FileNotFoundError(
                            f"{self.root}: video {path} of episode {e['episode_index']} is missing"
                        )
                    reader = VideoFileReader(path, self.num_threads)
                from_ts = float(e.get(f"videos/{key}/from_timestamp") or 0.0)
                q = from_ts + ts[offsets[i] : offsets[i + 1]]
                if len(q) == 0:
                    continue
                margin = max(self.tolerance_s, 0.5 / self.fps)
                times, images = reader.window(float(q.min()), float(q.max()), margin)
                pick = match_frames(q, times, self.tolerance_s, f"{path} (episode {e['episode_index']}, {key})")
                yield i, np.stack([images[j] for j in pick])
        finally:
            if reader is not None:
                reader.close()

    def iter_frames(self, key: str, rows: int = 256) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Every frame of the image or video feature ``key``, streamed: ``(positions, frames)``
        pairs, ``positions`` (n,) int64 the frames' places in :meth:`load_columns` order and
        ``frames`` (n, H, W, 3) uint8. Videos come one episode at a time, image features ``rows``
        data rows at a time, so memory does not grow with the dataset."""
        (key,) = self._resolve_keys([key])
        dtype = self.features[key]["dtype"]
        if dtype not in IMAGE_DTYPES:
            raise ValueError(f"{key!r} is not an image or video feature of {self.root} (dtype {dtype})")
        eps = sorted(self.episodes, key=lambda e: int(e["dataset_from_index"]))
        cols = self._load(eps, ["index", "timestamp"])  # checks the rows against the episodes metadata
        if dtype == "video":
            offsets = np.concatenate([[0], np.cumsum([int(e["length"]) for e in eps])]).astype(np.int64)
            ts = cols["timestamp"].astype(np.float64)
            for i, images in self._video_episodes(eps, key, ts, offsets):
                yield np.arange(offsets[i], offsets[i + 1], dtype=np.int64), images
            return
        order = cols["index"]  # sorted: a row's place is the rank of its index
        if len(order) > 1 and not (np.diff(order) > 0).all():
            raise ValueError(f"{self.root}: data rows repeat `index` values; frames cannot be placed")
        ids = pa.array(sorted(int(e["episode_index"]) for e in eps), pa.int64())
        for path in dict.fromkeys(self._data_path(e) for e in eps):
            for batch in pq.ParquetFile(path).iter_batches(batch_size=rows, columns=[key, "index", "episode_index"]):
                t = pa.Table.from_batches([batch])
                t = t.filter(pc.is_in(t.column("episode_index"), value_set=ids))
                if t.num_rows:
                    pos = np.searchsorted(order, t.column("index").to_numpy()).astype(np.int64)
                    yield pos, self._column_to_numpy(key, t.column(key), t.num_rows)

    def _column_to_numpy(self, key: str, col: pa.ChunkedArray, n: int) -> np.ndarray:
        ft = self.features[key]
        dtype = ft["dtype"]
        col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
        if dtype == "image":
            h, w, c = image_hwc(ft)
            data = col.field("bytes").to_pylist()
            if any(d is None for d in data):
                raise ValueError(f"{self.root}: image column {key!r} has frames stored by path only (no bytes)")
            if n == 0:
                return np.empty((0, h, w, c), dtype=np.uint8)
            if self.num_threads > 1 and n >= 64:
                with ThreadPoolExecutor(self.num_threads) as ex:
                    imgs = list(ex.map(decode_image, data, chunksize=32))
            else:
                imgs = [decode_image(d) for d in data]
            return np.stack(imgs)
        if key in INT_DEFAULT_KEYS:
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

