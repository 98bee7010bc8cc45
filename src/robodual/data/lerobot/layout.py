"""Where things live in a LeRobot v3.0 dataset (paths, chunk/file numbering, the codebase version),
and :func:`read_committed_metadata`, the one reading of what info.json commits to (its info, tasks
and episode rows), which the reader and the writer's resume share."""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .schema import DEFAULT_FEATURES, read_tasks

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

FILE_RE = re.compile(r"chunk-(\d+)[/\\]file-(\d+)\.(parquet|mp4)$")
_RESERVED_EXTRA = {"info", "stats"}
_REQUIRED_INFO_KEYS = ("fps", "features", "data_path", "total_episodes")
_REQUIRED_EPISODE_KEYS = ("length", "dataset_from_index", "dataset_to_index", "data/chunk_index", "data/file_index")


# ----------------------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------------------
def load_json(path: Path, what: str):
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{what} {path} is not valid JSON: {e}") from e


def chunk_file(n: int, chunks_size: int) -> tuple[int, int]:
    """(chunk index, file index) of the ``n``-th file of a stream."""
    return n // chunks_size, n % chunks_size


def file_number(chunk: int, file: int, chunks_size: int) -> int:
    """The inverse of :func:`chunk_file`."""
    return int(chunk) * chunks_size + int(file)


def new_info(fps: int, features: dict, robot_type: str | None, chunks_size: int, use_videos: bool) -> dict:
    """info.json of an empty dataset with the (normalised, non-default) ``features``."""
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": 0,
        "total_frames": 0,
        "total_tasks": 0,
        "chunks_size": chunks_size,
        "data_files_size_in_mb": DEFAULT_DATA_FILE_SIZE_IN_MB,
        "video_files_size_in_mb": DEFAULT_VIDEO_FILE_SIZE_IN_MB,
        "fps": fps,
        "splits": {},
        "data_path": DEFAULT_DATA_PATH,
        "video_path": DEFAULT_VIDEO_PATH if use_videos else None,
        "features": {**features, **{k: dict(v) for k, v in DEFAULT_FEATURES.items()}},
    }


def remove_orphans(directory: Path, first_unused: int, chunks_size: int, suffix: str) -> None:
    """Remove the files of a stream (``data`` or ``videos/<key>``) numbered ``first_unused`` or more,
    and temporary files, which an interrupted commit left behind."""
    if not directory.exists():
        return
    for path in directory.glob(f"chunk-*/file-*{suffix}"):
        m = FILE_RE.search(str(path.relative_to(directory)))
        if m and file_number(int(m.group(1)), int(m.group(2)), chunks_size) >= first_unused:
            path.unlink()
    for path in directory.glob(f"chunk-*/.*{suffix}*.tmp"):
        path.unlink()


def check_codebase_version(info: dict, where: Path) -> None:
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


def extra_path(root: Path, name: str) -> Path:
    """meta/<name>.json, the file of the extra metadata ``name`` (checked: not info/stats, a plain name)."""
    if not isinstance(name, str):
        raise ValueError(f"extra metadata name must be a string, got {name!r}")
    if name.endswith(".json"):
        name = name[: -len(".json")]
    if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", name) or name in _RESERVED_EXTRA:
        raise ValueError(
            f"invalid extra metadata name {name!r}: use letters, digits, '_', '-', '.', and not "
            f"{sorted(_RESERVED_EXTRA)}"
        )
    return root / "meta" / f"{name}.json"


def read_extra(root: Path, name: str, default: Any = None) -> Any:
    """The extra metadata ``name`` of the dataset at ``root`` (``default`` if absent)."""
    path = extra_path(root, name)
    return load_json(path, "extra metadata") if path.exists() else default


def read_stats_json(root: Path) -> dict[str, dict[str, np.ndarray]]:
    """meta/stats.json as ``{feature: {stat: np.ndarray}}`` ({} if absent)."""
    path = root / STATS_PATH
    if not path.exists():
        return {}
    raw = load_json(path, "LeRobot stats file") or {}
    return {k: {s: np.asarray(v) for s, v in d.items()} for k, d in raw.items() if isinstance(d, dict)}


def stats_count(stats: dict) -> int | None:
    """The number of frames ``stats`` were computed over (its ``index`` count), None if it has none."""
    count = stats.get("index", {}).get("count")
    return None if count is None else int(np.asarray(count).reshape(-1)[0])


def split_episode_row(row: dict) -> tuple[dict, dict | None]:
    """(non-stats columns, {feature: {stat: array}} or None) of an episodes-metadata row."""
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


# ----------------------------------------------------------------------------------------------
# committed metadata
# ----------------------------------------------------------------------------------------------
@dataclass
class EpisodesFile:
    """One meta/episodes parquet file: its committed rows, and how many uncommitted rows it holds."""

    path: Path
    table: pa.Table
    dropped: int


class EpisodeStatsRows(Sequence):
    """The per-episode stats of episode rows, decoded from the episodes tables only when asked for:
    a dataset of many episodes does not hold them all as Python objects (they are tens of numbers
    per feature and episode, and only aggregating stats or a fingerprint reads them)."""

    def __init__(self, tables: list[pa.Table | None], refs: list[tuple[int, int]]):
        self._tables, self._refs = tables, refs

    def __len__(self) -> int:
        return len(self._refs)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        f, r = self._refs[i]
        table = self._tables[f]
        return None if table is None else split_episode_row(table.slice(r, 1).to_pylist()[0])[1]


@dataclass
class CommittedMetadata:
    """What a dataset's info.json commits to.

    ``tasks``: the first ``total_tasks`` task strings (``stored_tasks``: how many tasks.parquet holds,
    more after an interrupted commit). ``episode_files``: the episodes parquet files in name order, each
    with its rows of committed episodes (``episode_index < total_episodes``). ``episodes`` /
    ``episode_stats``: those rows without / as their ``stats/`` columns, ordered by episode_index (a
    stable sort: rows repeated across files are all kept, in file order); an
    :class:`EpisodeStatsRows` with ``lazy_stats``.
    """

    info: dict
    tasks: list[str]
    stored_tasks: int
    episode_files: list[EpisodesFile]
    episodes: list[dict]
    episode_stats: Sequence[dict | None]

    @property
    def total_episodes(self) -> int:
        return int(self.info["total_episodes"])


def read_committed_metadata(root: Path, lazy_stats: bool = False) -> CommittedMetadata:
    """Read and check meta/info.json, the tasks it counts and the episode rows it commits to
    (``lazy_stats``: their stats decoded on access, see :class:`EpisodeStatsRows`)."""
    info_path = root / INFO_PATH
    if not info_path.exists():
        raise FileNotFoundError(
            f"{root} is not a LeRobot dataset: {INFO_PATH} is missing"
            + (" (the directory is empty)" if not any(root.iterdir()) else "")
        )
    info = load_json(info_path, "LeRobot info file")
    if not isinstance(info, dict):
        raise ValueError(f"{info_path} must hold a JSON object")
    check_codebase_version(info, root)
    missing = [k for k in _REQUIRED_INFO_KEYS if k not in info]
    if missing:
        raise ValueError(f"{info_path} lacks required keys {missing}")
    features = info["features"]
    for k in DEFAULT_FEATURES:
        if k not in features:
            raise ValueError(f"{info_path}: features lack the default feature {k!r}")
    video_keys = [k for k, ft in features.items() if ft["dtype"] == "video"]
    if video_keys and not info.get("video_path"):
        raise ValueError(f"{info_path}: video features {video_keys} but no video_path")
    total_episodes = int(info["total_episodes"])

    tasks_path = root / TASKS_PATH
    if tasks_path.exists():
        tasks = read_tasks(tasks_path)
    elif total_episodes == 0:
        tasks = []
    else:
        raise FileNotFoundError(f"LeRobot dataset {root} is missing {TASKS_PATH}")
    n_tasks = int(info.get("total_tasks", len(tasks)))

    files: list[EpisodesFile] = []
    for path in sorted((root / EPISODES_DIR).glob("*/*.parquet")):
        table = pq.read_table(path)
        if "episode_index" not in table.column_names:
            raise ValueError(f"episodes metadata under {root / EPISODES_DIR} lacks episode_index")
        kept = table.filter(pc.less(table.column("episode_index"), total_episodes))
        files.append(EpisodesFile(path, kept, table.num_rows - kept.num_rows))
    if total_episodes > 0 and not files:
        raise FileNotFoundError(
            f"LeRobot dataset {root} says total_episodes={total_episodes} but has no "
            f"{EPISODES_DIR}/chunk-*/file-*.parquet"
        )
    rows: list[tuple[dict, tuple[int, int]]] = []
    stats_tables: list[pa.Table | None] = []
    for fi, f in enumerate(files):
        table = f.table
        if lazy_stats:
            stat_cols = [c for c in table.column_names if c.startswith("stats/")]
            stats_tables.append(table.select(stat_cols) if stat_cols else None)
            table = table.select([c for c in table.column_names if not c.startswith("stats/")])
        rows += [(row, (fi, ri)) for ri, row in enumerate(table.to_pylist())]
    rows.sort(key=lambda item: int(item[0]["episode_index"]))
    episodes, episode_stats = [], []
    for row, _ in rows:
        meta, st = split_episode_row(row)
        for key in _REQUIRED_EPISODE_KEYS:
            if key not in meta or meta[key] is None:
                raise ValueError(f"{root}: episode {meta['episode_index']} metadata lacks {key!r}")
        episodes.append(meta)
        episode_stats.append(st)
    if lazy_stats:
        episode_stats = EpisodeStatsRows(stats_tables, [ref for _, ref in rows])
    return CommittedMetadata(info, tasks[:n_tasks], len(tasks), files, episodes, episode_stats)

