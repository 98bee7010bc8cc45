"""Feature schema: LeRobot's default features, user feature normalisation and checks, the arrow
schema of data files, the tasks table, and the validation of an episode's frames."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .images import encode_png

DEFAULT_FEATURES: dict[str, dict] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
INT_DEFAULT_KEYS = ("frame_index", "episode_index", "index", "task_index")
IMAGE_DTYPES = ("video", "image")


def image_hwc(ft: Mapping) -> tuple[int, int, int]:
    """(H, W, C) of an image/video feature whose shape is HWC (LeRobot's norm) or CHW."""
    shape = [int(s) for s in ft["shape"]]
    names = ft.get("names")
    if isinstance(names, (list, tuple)) and len(names) == 3 and str(names[0]).startswith("channel"):
        return shape[1], shape[2], shape[0]
    return shape[0], shape[1], shape[2]


# ----------------------------------------------------------------------------------------------
# features
# ----------------------------------------------------------------------------------------------
def normalize_user_features(features: Mapping, use_videos: bool) -> dict[str, dict]:
    """Check the writer's ``features`` argument and return it as ``{key: {dtype, shape, names}}``."""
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
        if dtype in IMAGE_DTYPES:
            if dtype == "video" and not use_videos:
                dtype = "image"
            if len(shape) != 3:
                raise ValueError(f"image feature {key!r} needs shape [height, width, channels], got {shape}")
            if names is None:
                names = ["height", "width", "channels"]
            h, w, c = image_hwc({"shape": shape, "names": names})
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


def feature_mismatches(stored: Mapping, user: Mapping) -> list[str]:
    """How the user features given to resume differ from a dataset's (non-default) features."""
    problems = []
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
    return problems


# ----------------------------------------------------------------------------------------------
# data files
# ----------------------------------------------------------------------------------------------
def arrow_value_type(dtype: str) -> pa.DataType:
    if dtype == "bool":
        return pa.bool_()
    return pa.from_numpy_dtype(np.dtype(dtype))


def hf_feature(ft: Mapping) -> dict | None:
    """The HF `datasets` feature (as serialized in parquet metadata) LeRobot uses for a feature."""
    if ft["dtype"] == "video":
        return None
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": ft["dtype"], "_type": "Value"}
    if list(ft["shape"]) == [1]:
        return value
    return {"feature": value, "length": int(ft["shape"][0]), "_type": "List"}


def data_schema(features: Mapping) -> pa.Schema:
    """The arrow schema (with HF feature metadata) of a data file holding ``features``' non-video columns."""
    fields = []
    hf = {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        if ft["dtype"] == "image":
            t = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        elif list(ft["shape"]) == [1]:
            t = arrow_value_type(ft["dtype"])
        else:
            t = pa.list_(arrow_value_type(ft["dtype"]), int(ft["shape"][0]))
        fields.append(pa.field(key, t))
        hf[key] = hf_feature(ft)
    meta = {b"huggingface": json.dumps({"info": {"features": hf}}).encode()}
    return pa.schema(fields, metadata=meta)


def data_table(
    schema: pa.Schema, features: Mapping, columns: Mapping[str, np.ndarray], T: int, png_level: int
) -> pa.Table:
    """One episode's ``T`` frames (``columns``: validated arrays) as a data-file table of ``schema``."""
    arrays = []
    for field in schema:
        key = field.name
        ft = features[key]
        if ft["dtype"] == "image":
            data = [encode_png(img, png_level) for img in columns[key]]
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
    return pa.Table.from_arrays(arrays, schema=schema)


def validate_frames(
    frames: Mapping[str, Any], features: Mapping, user_keys: list[str]
) -> tuple[dict[str, np.ndarray], int]:
    """Check one episode's ``{feature: (T, ...) array}`` against ``features``; (arrays as stored, T)."""
    if not isinstance(frames, Mapping):
        raise ValueError("frames must be a dict {feature key: (T, ...) array}")
    given, expected = set(frames), set(user_keys)
    if given != expected:
        msg = []
        if expected - given:
            msg.append(f"missing features {sorted(expected - given)}")
        if given - expected:
            msg.append(f"unknown features {sorted(given - expected)} (dataset has {user_keys})")
        raise ValueError("add_episode: " + "; ".join(msg))
    arrays: dict[str, np.ndarray] = {}
    lengths: dict[str, int] = {}
    for key in user_keys:
        ft = features[key]
        value = frames[key]
        if hasattr(value, "detach") and hasattr(value, "cpu"):  # torch tensor
            value = value.detach().cpu().numpy()
        arr = np.asarray(value)
        if ft["dtype"] in IMAGE_DTYPES:
            h, w, c = image_hwc(ft)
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


# ----------------------------------------------------------------------------------------------
# tasks parquet (a pandas frame indexed by task string) and episodes tables
# ----------------------------------------------------------------------------------------------
def tasks_table(tasks: list[str]) -> pa.Table:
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


def read_tasks(path: Path) -> list[str]:
    """Task strings by task_index from a tasks parquet (LeRobot's pandas frame, or a plain table)."""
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


def concat_promote(a: pa.Table | None, b: pa.Table) -> pa.Table:
    """``a`` with ``b``'s rows appended, ``b``'s columns cast to ``a``'s types where they can be."""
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
