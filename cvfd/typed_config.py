"""Typed option objects from TOML tables: checked keys, types and ranges.

A small module with no dependencies inside cvfd, so that every layer can read its
own section (the panel spec, the pipeline options) without importing the others.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any

from cvfd.errors import ConfigError, CvfdError


def _check_type(value: Any, annotation: Any) -> bool:
    origin = typing.get_origin(annotation)
    if origin is typing.Literal:
        return value in typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        return any(_check_type(value, a) for a in typing.get_args(annotation))
    if annotation is type(None):
        return value is None
    if annotation is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if annotation is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if annotation is bool:
        return isinstance(value, bool)
    if annotation is str:
        return isinstance(value, str)
    return True


def build_section(cls: type, table: dict, where: str) -> Any:
    """Instance of dataclass ``cls`` from a TOML table, with checked keys and types."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table of options")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - fields)
    if unknown:
        raise ConfigError(f"{where}: unknown option(s) {unknown}; known: {sorted(fields)}")
    table = dict(table)
    for key, value in list(table.items()):
        if dataclasses.is_dataclass(hints[key]):
            # a sub-table, e.g. [hal.franka]
            table[key] = build_section(hints[key], value, f"{where}.{key}")
        elif not _check_type(value, hints[key]):
            raise ConfigError(f"{where}.{key}: {value!r} is not a valid {hints[key]}")
    try:
        return cls(**table)
    except (CvfdError, ValueError, TypeError) as e:
        raise ConfigError(f"{where}: {e}") from e


def check_number(
    where: str, value: Any, low: float = -math.inf, high: float = math.inf, *, low_open: bool = False
) -> float:
    """``value`` as a float if it is a finite number (not a bool) in ``[low, high]``
    (``(low, high]`` with ``low_open``); else a ConfigError naming ``where`` (the key)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value > high or value < low or (low_open and value == low):
        if math.isinf(high):
            span = f"> {low:g}" if low_open else f">= {low:g}"
        else:
            span = f"in {'(' if low_open else '['}{low:g}, {high:g}]"
        raise ConfigError(f"{where}: expected a number {span}, got {value!r}")
    return float(value)


def check_int(where: str, value: Any, low: int, high: int | None = None) -> int:
    """``value`` if it is a whole number (not a bool) in ``[low, high]`` (no upper bound
    if ``high`` is None); else a ConfigError naming ``where``."""
    ok = isinstance(value, int) and not isinstance(value, bool) and value >= low and (high is None or value <= high)
    if not ok:
        span = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ConfigError(f"{where}: expected a whole number {span}, got {value!r}")
    return value


def read_toml(path: str | Path, what: str) -> dict:
    """The TOML document in ``path``; ConfigError naming the file if it is missing or
    not valid TOML (``what``: "configuration", "panel spec", ... for the message)."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError as e:
        raise ConfigError(f"{what} file {path} does not exist") from e
    except IsADirectoryError as e:
        raise ConfigError(f"{what} file {path} is a folder") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from e
