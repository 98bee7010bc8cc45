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
removes leftovers (staging, unreferenced files, extra rows) before appending. Both read what info.json
commits to with :func:`layout.read_committed_metadata`.

Modules: :mod:`.layout` (paths, numbering, committed metadata), :mod:`.schema` (features, arrow
schema, tasks table), :mod:`.video` (mp4), :mod:`.images` (PNG), :mod:`.reader`
(:class:`LeRobotDataset`), :mod:`.writer` (:class:`LeRobotDatasetWriter`).
"""

from .layout import CODEBASE_VERSION
from .reader import LeRobotDataset
from .schema import DEFAULT_FEATURES
from .video import decode_video_frames, encode_video
from .writer import LeRobotDatasetWriter

__all__ = [
    "CODEBASE_VERSION",
    "DEFAULT_FEATURES",
    "LeRobotDataset",
    "LeRobotDatasetWriter",
    "decode_video_frames",
    "encode_video",
]
