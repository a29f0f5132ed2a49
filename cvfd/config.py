"""Configuration: small typed option objects, read from TOML.

Every section of the file maps onto one frozen dataclass with units in its field names
and defaults in the class; :func:`load_config` refuses unknown keys, wrong types and
out-of-range values with a :class:`~cvfd.errors.ConfigError` that names the file, the
key and the problem. ``config/cvfd.toml`` is the documented default.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cvfd.errors import ConfigError, CvfdError
from cvfd.planning.sclerp_rmrc import RmrcConfig
from cvfd.planning.timescale import TimeScalingConfig
from cvfd.skill.gripper_events import GripperEventConfig
from cvfd.skill.roi import RoiConfig
from cvfd.skill.segmentation import SegmentationConfig
from cvfd.skill.skill import SkillConfig


@dataclass(frozen=True)
class CvfdConfig:
    skill: SkillConfig = field(default_factory=SkillConfig)
    planning: RmrcConfig = field(default_factory=RmrcConfig)
    time_scaling: TimeScalingConfig = field(default_factory=TimeScalingConfig)


#: TOML section -> (path of attributes in CvfdConfig, dataclass)
_SECTIONS: dict[str, tuple[tuple[str, ...], type]] = {
    "segmentation": (("skill", "segmentation"), SegmentationConfig),
    "roi": (("skill", "roi"), RoiConfig),
    "gripper_events": (("skill", "gripper"), GripperEventConfig),
    "planning": (("planning",), RmrcConfig),
    "time_scaling": (("time_scaling",), TimeScalingConfig),
}

#: The documented default configuration shipped with the sources.
DEFAULT_CONFIG_PATH = Path(__file__).resolve().parent.parent / "config" / "cvfd.toml"


def _check_type(value: Any, annotation: Any) -> bool:
    origin = typing.get_origin(annotation)
    if origin is typing.Literal:
        return value in typing.get_args(annotation)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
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
    for key, value in table.items():
        if not _check_type(value, hints[key]):
            raise ConfigError(f"{where}.{key}: {value!r} is not a valid {hints[key]}")
    try:
        return cls(**table)
    except (CvfdError, ValueError, TypeError) as e:
        raise ConfigError(f"{where}: {e}") from e


def load_config(path: str | Path | None = None) -> CvfdConfig:
    """Configuration from a TOML file; the defaults of every dataclass fill the gaps.
    ``path=None`` reads the shipped default file if present, else pure defaults."""
    if path is None:
        if not DEFAULT_CONFIG_PATH.is_file():
            return CvfdConfig()
        path = DEFAULT_CONFIG_PATH
    path = Path(path)
    try:
        with path.open("rb") as f:
            doc = tomllib.load(f)
    except FileNotFoundError as e:
        raise ConfigError(f"configuration file {path} does not exist") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from e
    unknown = sorted(set(doc) - set(_SECTIONS))
    if unknown:
        raise ConfigError(f"{path}: unknown section(s) {unknown}; known: {sorted(_SECTIONS)}")
    cfg = CvfdConfig()
    for section, (attrs, cls) in _SECTIONS.items():
        if section not in doc:
            continue
        value = build_section(cls, doc[section], f"{path}: [{section}]")
        cfg = _replace_path(cfg, attrs, value)
    return cfg


def _replace_path(obj: Any, attrs: tuple[str, ...], value: Any) -> Any:
    if len(attrs) == 1:
        return dataclasses.replace(obj, **{attrs[0]: value})
    inner = getattr(obj, attrs[0])
    return dataclasses.replace(obj, **{attrs[0]: _replace_path(inner, attrs[1:], value)})
