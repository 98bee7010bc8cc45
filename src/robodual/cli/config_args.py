"""Command-line flags generated from config dataclasses, so that a field and its flag cannot drift
apart: one flag per field (`batch_size` -> `--batch-size`), its type from the annotation, its
default from the field and its help from the class's `Args:` docstring."""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import re
import types
import typing
from typing import Any

_ARG_LINE = re.compile(r"^(\s*)(\w+):\s*(.*)$")


def field_docs(cls: type) -> dict[str, str]:
    """name -> description from the `Args:` sections of `cls` and its bases (subclasses win)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        doc = inspect.cleandoc(klass.__dict__.get("__doc__") or "")
        if "Args:" not in doc:
            continue
        current, indent = None, None
        for line in doc.split("Args:", 1)[1].splitlines():
            if not line.strip():
                continue
            m = _ARG_LINE.match(line)
            if m and (indent is None or len(m.group(1)) <= indent):
                indent = len(m.group(1))
                current = m.group(2)
                docs[current] = m.group(3).strip()
            elif current is not None and indent is not None and len(line) - len(line.lstrip()) > indent:
                docs[current] += " " + line.strip()
            else:
                break
    return docs


def _base_type(tp: Any) -> tuple[Any, bool]:
    """(the type without None, whether None is allowed)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return (args[0] if len(args) == 1 else str), True
    return tp, False


def _csv(s: str) -> list[str]:
    return [x.strip() for x in s.split(",") if x.strip()]


def _numbers(s: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in _csv(s))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be comma-separated numbers, e.g. 0.9,1.0, got {s!r}") from None


def _json_object(s: str) -> dict:
    try:
        v = json.loads(s)
    except json.JSONDecodeError as e:
        raise argparse.ArgumentTypeError(f"not JSON: {e}") from None
    if not isinstance(v, dict):
        raise argparse.ArgumentTypeError(f"must be a JSON object of config fields, e.g. '{{\"guidance_scale\": 1.0}}', "
                                         f"got {type(v).__name__}")
    return v


def add_config_args(parser: argparse.ArgumentParser, cls: type, *, rename: dict[str, str] | None = None,
                    exclude: tuple[str, ...] = (), choices: dict[str, list] | None = None) -> None:
    """Add one flag per field of the dataclass `cls` (fields without a default are required)."""
    rename, choices = rename or {}, choices or {}
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in exclude or not f.init:
            continue
        flag = "--" + rename.get(f.name, f.name).replace("_", "-")
        tp, optional = _base_type(hints[f.name])
        kw: dict[str, Any] = {"dest": f.name, "help": docs.get(f.name, "")}
        if f.default is not dataclasses.MISSING:
            kw["default"] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            kw["default"] = f.default_factory()
        else:
            kw["required"] = True
        if tp is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(tp) is list:
            kw["type"], kw["metavar"] = _csv, "A,B,..."
        elif typing.get_origin(tp) is tuple and all(a in (int, float) for a in typing.get_args(tp) if a is not Ellipsis):
            kw["type"], kw["metavar"] = _numbers, "X,Y"
        elif tp is dict or typing.get_origin(tp) is dict:
            kw["type"], kw["metavar"] = _json_object, "JSON"
        elif tp in (int, float, str):
            kw["type"] = tp
        else:
            continue  # no flag for structured fields
        if f.name in choices:
            kw["choices"] = choices[f.name]
        if "default" in kw and kw["default"] is not None and kw.get("action") is None and not isinstance(kw["default"], dict):
            kw["help"] = (kw["help"] + f" (default: {kw['default']})").strip()
        parser.add_argument(flag, **kw)


def config_from_args(cls: type, args: argparse.Namespace, **extra: Any):
    """The dataclass `cls` from parsed flags (its fields' dests), plus `extra` fields."""
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    kw = {k: v for k, v in vars(args).items() if k in names}
    kw.update(extra)
    return cls(**kw)
