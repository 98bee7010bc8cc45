"""An on-disk store of a dataset's decoded frames, so that training memory does not grow with the
dataset.

Training samples frames uniformly from the whole dataset, so it cannot decode them lazily from
mp4 (random access into H.264 costs a seek and a GOP decode per frame) and it cannot hold them all
decoded in memory (LIBERO, DROID or Open-X subsets are 10-1000x the quickstart's 9,236 frames). The
store decodes every image/video feature once into one raw ``uint8`` file per feature,
``(N, H, W, 3)`` in :meth:`LeRobotDataset.load_columns` order, so frame ``i`` lies at byte
``i * H * W * 3``; a batch then reads exactly its frames with one ``os.preadv`` each into a buffer
it owns. Reads go through the page cache, which the kernel shares between processes and evicts
under pressure, and never count towards the process's RSS; a memory map would (every touched page
of a mapping counts as resident), so the store maps nothing.

Layout (default ``<dataset>/.robodual/``, or a directory of the user's; a dataset directory that
cannot be written, such as a read-only mount or another user's copy, falls back to
``<user cache>/frames/<hash of the dataset's path>/``, see :func:`fallback_dir`)::

    frames.lock                       flock(2): one process builds, the others wait for it
    frames-<hash16>/                  one store per dataset content (:func:`frames_fingerprint`)
        <feature>.u8                  N * H * W * 3 bytes
        <feature>.json                format, version, fingerprint, shape; written last (the commit)

A feature is committed when its ``.json`` names the current fingerprint and its ``.u8`` has exactly
``N * H * W * 3`` bytes; anything else (a build killed half-way, a truncated file, another
dataset's store) is rebuilt, and a half-written file is never read: the ``.u8`` is written under a
temporary name, fsynced and renamed (:func:`robodual.atomic.atomic_file`) before its ``.json``.
Building streams one episode (video) or a few hundred rows (images) at a time, so its memory does
not grow with the dataset either.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import sys
import warnings
import weakref
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ..atomic import atomic_file, atomic_write_json, json_default
from ..paths import user_cache_dir
from .lerobot import LeRobotDataset
from .lerobot.schema import IMAGE_DTYPES, image_hwc

STORE_FORMAT = "robodual-frame-store"
STORE_FORMAT_VERSION = 1
DEFAULT_DIR = ".robodual"
LOCK_NAME = "frames.lock"
STORE_PREFIX = "frames-"

__all__ = ["FrameColumn", "FrameStore", "fallback_dir", "frames_fingerprint", "open_frame_store", "store_path"]


def _canonical(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=json_default).encode()


def frames_fingerprint(ds: LeRobotDataset) -> str:
    """A hash of what a dataset's decoded frames depend on: meta/info.json, the committed episode
    rows (locations, lengths, video spans; not their stats), and the size and modification time of
    every data and video file they reference. Appending, re-encoding or replacing any of them
    changes it; moving the dataset (with its store inside) does not."""
    eps = sorted(ds.episodes, key=lambda e: int(e["dataset_from_index"]))
    h = hashlib.sha256(_canonical({"format": STORE_FORMAT, "format_version": STORE_FORMAT_VERSION, "info": ds.info}))
    seen: set[Path] = set()
    for e in eps:  # hashed row by row: no copy of the whole metadata at once
        h.update(_canonical(e))
        for path in [ds._data_path(e), *(ds._video_path(e, k) for k in ds.video_keys)]:
            if path not in seen:
                seen.add(path)
                st = path.stat() if path.exists() else None
                h.update(_canonical([str(path.relative_to(ds.root)), *((st.st_size, st.st_mtime_ns) if st else ())]))
    return h.hexdigest()


def store_path(ds: LeRobotDataset, directory: str | os.PathLike | None = None, fingerprint: str | None = None) -> Path:
    """Where the store of ``ds`` lives: ``<directory or <dataset>/.robodual>/frames-<hash16>``."""
    parent = Path(directory) if directory is not None else Path(ds.root) / DEFAULT_DIR
    return parent / f"{STORE_PREFIX}{(fingerprint or frames_fingerprint(ds))[:16]}"


def fallback_dir(ds: LeRobotDataset) -> Path:
    """Where the stores of ``ds`` live when its own directory cannot be written:
    ``<user cache>/frames/<sha256 of the dataset's resolved path, 16 hex>``, one directory per
    dataset, so that replacing an old store there never touches another dataset's."""
    key = hashlib.sha256(str(Path(ds.root).resolve()).encode()).hexdigest()[:16]
    return user_cache_dir("frames", key)


def _can_write(parent: Path) -> bool:
    """Whether stores can be built in ``parent`` (created if missing)."""
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(parent, os.W_OK | os.X_OK)


def _file_name(key: str) -> str:
    return key  # feature names have no '/' (LeRobot forbids it)


class FrameColumn:
    """The frames of one feature, read from the store on indexing: ``column[idx]`` with an integer
    or an integer array of any shape returns a new ``uint8`` array ``(*idx.shape, H, W, 3)``, like
    indexing the in-memory array. Only the requested frames are read (one ``os.preadv`` each)."""

    def __init__(self, path: Path, num_frames: int, frame_shape: tuple[int, int, int]):
        self.path = Path(path)
        self.frame_shape = tuple(int(s) for s in frame_shape)
        self.frame_bytes = int(np.prod(self.frame_shape))
        self._n = int(num_frames)
        self._fd = os.open(self.path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
        self._finalizer = weakref.finalize(self, os.close, self._fd)

    @property
    def shape(self) -> tuple[int, ...]:
        return (self._n, *self.frame_shape)

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(np.uint8)

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, idx) -> np.ndarray:
        if isinstance(idx, (int, np.integer)) and not isinstance(idx, bool):
            return self[np.asarray([idx])][0]
        idx = np.asarray(idx)
        if idx.dtype == bool or not np.issubdtype(idx.dtype, np.integer):
            raise IndexError(f"frame store columns take integer indices, got {idx.dtype}")
        flat = idx.reshape(-1).astype(np.int64)
        if flat.size and (flat.min() < -self._n or flat.max() >= self._n):
            bad = flat[(flat < -self._n) | (flat >= self._n)][0]
            raise IndexError(f"frame {int(bad)} is out of range for {self._n} frames ({self.path})")
        flat = np.where(flat < 0, flat + self._n, flat)
        out = np.empty((flat.size, *self.frame_shape), dtype=np.uint8)
        for j, i in enumerate(flat.tolist()):
            buf = out[j].reshape(-1)
            got = os.preadv(self._fd, [buf], i * self.frame_bytes)
            if got != self.frame_bytes:
                raise OSError(f"frame store {self.path}: short read at frame {i} ({got} of {self.frame_bytes} bytes)")
        return out.reshape(*idx.shape, *self.frame_shape)

    def close(self) -> None:
        self._finalizer()

    def __repr__(self) -> str:
        return f"FrameColumn({str(self.path)!r}, shape={self.shape})"


class FrameStore:
    """The committed store of some image features of a dataset (see :func:`open_frame_store`).

    Attributes: ``path`` (the store directory), ``fingerprint``, ``num_frames``, ``columns``
    (``{feature: FrameColumn}``)."""

    def __init__(self, path: Path, fingerprint: str, num_frames: int, columns: dict[str, FrameColumn]):
        self.path, self.fingerprint, self.num_frames, self.columns = path, fingerprint, num_frames, columns

    def __getitem__(self, key: str) -> FrameColumn:
        return self.columns[key]

    def close(self) -> None:
        for col in self.columns.values():
            col.close()

    def __repr__(self) -> str:
        return f"FrameStore({str(self.path)!r}, frames={self.num_frames}, features={list(self.columns)})"


def _meta(ds: LeRobotDataset, key: str, fingerprint: str) -> dict:
    h, w, c = image_hwc(ds.features[key])
    return {
        "format": STORE_FORMAT, "format_version": STORE_FORMAT_VERSION, "fingerprint": fingerprint,
        "feature": key, "num_frames": int(ds.num_frames), "frame_shape": [h, w, c], "dtype": "uint8",
        "dataset": str(Path(ds.root).resolve()),
    }


def _committed(path: Path, key: str, want: dict) -> str | None:
    """None when ``key`` is committed in the store at ``path`` as ``want`` describes; else why not
    ('' when it was simply never built)."""
    meta_path, data_path = path / f"{_file_name(key)}.json", path / f"{_file_name(key)}.u8"
    if not meta_path.exists():
        return ""
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, OSError) as e:
        return f"{meta_path} is unreadable ({e})"
    stable = ("format", "format_version", "fingerprint", "feature", "num_frames", "frame_shape", "dtype")
    if not isinstance(meta, dict) or any(meta.get(k) != want[k] for k in stable):
        return f"{meta_path} describes another store"
    size = data_path.stat().st_size if data_path.exists() else -1
    expected = want["num_frames"] * int(np.prod(want["frame_shape"]))
    if size != expected:
        return f"{data_path} has {size} bytes, not {expected}"
    return None


def _pwrite_all(fd: int, data: np.ndarray, offset: int) -> None:
    view = memoryview(data).cast("B")
    while len(view):
        n = os.pwrite(fd, view, offset)
        view, offset = view[n:], offset + n


def _build(ds: LeRobotDataset, key: str, path: Path, meta: dict, progress: bool | None) -> None:
    from tqdm.auto import tqdm

    frame_bytes = int(np.prod(meta["frame_shape"]))
    total = meta["num_frames"] * frame_bytes
    (path / f"{_file_name(key)}.json").unlink(missing_ok=True)  # uncommit before touching the data
    free = shutil.disk_usage(path).free
    if free < total:
        raise ValueError(
            f"frame store: {key!r} of {ds.root} needs {total / 1e9:.2f} GB at {path}, which has {free / 1e9:.2f} GB free; "
            "free space there, choose another place (frame_store_dir) or load frames into memory (frame_store: memory)"
        )
    with atomic_file(path / f"{_file_name(key)}.u8") as tmp:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            os.ftruncate(fd, total)
            written = np.zeros(meta["num_frames"], dtype=bool)
            with tqdm(total=meta["num_frames"], desc=f"frame store {key}", unit="frame", file=sys.stderr,
                      disable=None if progress is None else not progress, dynamic_ncols=True) as bar:
                for pos, frames in ds.iter_frames(key):
                    if frames.shape[1:] != tuple(meta["frame_shape"]):
                        raise ValueError(f"{ds.root}: {key!r} frames are {frames.shape[1:]}, the features say "
                                         f"{tuple(meta['frame_shape'])}")
                    frames = np.ascontiguousarray(frames, dtype=np.uint8)
                    if len(pos) and (np.diff(pos) == 1).all():  # one write for a run of frames
                        _pwrite_all(fd, frames, int(pos[0]) * frame_bytes)
                    else:
                        for p, f in zip(pos.tolist(), frames):
                            _pwrite_all(fd, f, p * frame_bytes)
                    written[pos] = True
                    bar.update(len(pos))
            if not written.all():
                raise ValueError(f"{ds.root}: {int((~written).sum())} frames of {key!r} were not found in the dataset")
        finally:
            os.close(fd)
    atomic_write_json(meta, path / f"{_file_name(key)}.json")  # the commit


def _lock(parent: Path):
    fd = os.open(parent / LOCK_NAME, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        print(f"frame store: waiting for another process building {parent} ...", file=sys.stderr, flush=True)
        fcntl.flock(fd, fcntl.LOCK_EX)
    return fd


def open_frame_store(ds: LeRobotDataset, keys: Iterable[str], directory: str | os.PathLike | None = None, *,
                     progress: bool | None = None) -> FrameStore:
    """The store of the image/video features ``keys`` of ``ds``, built first where it is missing,
    stale or incomplete (see the module). Several processes (torchrun ranks, trainings sharing a
    dataset) may call this at once: one builds each feature, the others wait and then read it.

    ``directory``: where stores live (default ``<dataset>/.robodual``, or :func:`fallback_dir` with
    a warning when the dataset's directory cannot be written); stores of older versions of the
    dataset in the default place are removed once the new one is built. ``progress``: show a
    progress bar while building (None: when stderr is a terminal).
    """
    keys = list(dict.fromkeys(keys))
    for key in keys:
        if key not in ds.features or ds.features[key]["dtype"] not in IMAGE_DTYPES:
            raise ValueError(f"frame store: {key!r} is not an image or video feature of {ds.root}")
    fingerprint = frames_fingerprint(ds)
    default = directory is None
    path = store_path(ds, directory, fingerprint)
    if default and not _can_write(path.parent):
        fallback = fallback_dir(ds)
        warnings.warn(f"frame store: {path.parent} cannot be written; keeping the frames of {ds.root} in "
                      f"{fallback} instead (set frame_store_dir to choose the place)", stacklevel=2)
        path = store_path(ds, fallback, fingerprint)
    parent = path.parent
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(
            f"frame store: cannot create {path} ({e.strerror}); choose a writable place (frame_store_dir) or load "
            "frames into memory (frame_store: memory)"
        ) from None
    lock = _lock(parent)
    try:
        for tmp in path.glob(".*.tmp"):  # left by a build that was killed (no one else builds now)
            tmp.unlink(missing_ok=True)
        built = False
        for key in keys:
            meta = _meta(ds, key, fingerprint)
            why = _committed(path, key, meta)
            if why is None:
                continue
            if why:
                warnings.warn(f"frame store: rebuilding {key!r}: {why}", stacklevel=2)
            try:
                _build(ds, key, path, meta, progress)
            except OSError as e:
                raise ValueError(f"frame store: writing {key!r} to {path} failed: {e}") from None
            built = True
        if built and default:  # stores of earlier versions of this dataset
            for old in parent.glob(f"{STORE_PREFIX}*"):
                if old.is_dir() and old != path:
                    shutil.rmtree(old, ignore_errors=True)
        columns = {
            key: FrameColumn(path / f"{_file_name(key)}.u8", ds.num_frames, image_hwc(ds.features[key])) for key in keys
        }
    finally:
        os.close(lock)  # releases the lock
    return FrameStore(path, fingerprint, int(ds.num_frames), columns)
