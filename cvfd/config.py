"""Configuration: small typed option objects, read from TOML.

Every section of the file maps onto one frozen dataclass with units in its field names
and defaults in the class; :func:`load_config` refuses unknown keys, wrong types and
out-of-range values with a :class:`~cvfd.errors.ConfigError` that names the file, the
key and the problem. ``config/cvfd.toml`` is the documented default.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from cvfd.calibration.drift import MountCheckConfig
from cvfd.errors import ConfigError
from cvfd.bus.transport import BusConfig
from cvfd.daemon.settings import CellConfig, CvfdConfig, DaemonConfig
from cvfd.hal.factory import HalConfig
from cvfd.planning.execute import GripperSettings
from cvfd.perception.panel_registration import PanelRegistrationConfig
from cvfd.perception.segmenters import PerceptionConfig
from cvfd.perception.slot_contents import ContentsConfig
from cvfd.planning.sclerp_rmrc import RmrcConfig
from cvfd.planning.timescale import TimeScalingConfig
from cvfd.skill.gripper_events import GripperEventConfig
from cvfd.skill.roi import RoiConfig
from cvfd.skill.segmentation import SegmentationConfig
from cvfd.typed_config import build_section, read_toml


#: TOML section -> (path of attributes in CvfdConfig, dataclass)
_SECTIONS: dict[str, tuple[tuple[str, ...], type]] = {
    "segmentation": (("skill", "segmentation"), SegmentationConfig),
    "roi": (("skill", "roi"), RoiConfig),
    "gripper_events": (("skill", "gripper"), GripperEventConfig),
    "planning": (("planning",), RmrcConfig),
    "time_scaling": (("time_scaling",), TimeScalingConfig),
    "hal": (("hal",), HalConfig),
    "perception": (("perception",), PerceptionConfig),
    "daemon": (("daemon",), DaemonConfig),
    "cell": (("cell",), CellConfig),
    "zenoh": (("zenoh",), BusConfig),
    "gripper": (("gripper",), GripperSettings),
    "observe": (("observe",), ContentsConfig),
    "mount_check": (("mount_check",), MountCheckConfig),
    "panel_registration": (("panel_registration",), PanelRegistrationConfig),
}

#: The documented default configuration shipped with the sources.
DEFAULT_CONFIG_PATH = Path(__file__).resolve().parent.parent / "config" / "cvfd.toml"


def load_config(path: str | Path | None = None) -> CvfdConfig:
    """Configuration from a TOML file; the defaults of every dataclass fill the gaps.
    ``path=None`` reads the shipped default file if present, else pure defaults."""
    if path is None:
        if not DEFAULT_CONFIG_PATH.is_file():
            return CvfdConfig()
        path = DEFAULT_CONFIG_PATH
    path = Path(path)
    doc = read_toml(path, "configuration")
    unknown = sorted(set(doc) - set(_SECTIONS))
    if unknown:
        raise ConfigError(f"{path}: unknown section(s) {unknown}; known: {sorted(_SECTIONS)}")
    cfg = CvfdConfig()
    for section, (attrs, cls) in _SECTIONS.items():
        if section not in doc:
            continue
        value = build_section(cls, doc[section], f"{path}: [{section}]")
        cfg = _replace_path(cfg, attrs, value)
    _check_speed_cap(cfg, path)
    return cfg


def _check_speed_cap(cfg: CvfdConfig, path: Path) -> None:
    """One speed factor, one cap: on the Panda, motions planned faster than the driver
    accepts would all be refused at the first move; say so when the file is read."""
    planned, cap = cfg.time_scaling.speed_factor, cfg.hal.franka.max_speed_factor
    if cfg.hal.robot == "franka" and planned > cap:
        raise ConfigError(
            f"{path}: [time_scaling] speed_factor = {planned:g} is above [hal.franka] "
            f"max_speed_factor = {cap:g}: the driver would refuse every motion; lower the one "
            f"or raise the other"
        )


def _replace_path(obj: Any, attrs: tuple[str, ...], value: Any) -> Any:
    if len(attrs) == 1:
        return dataclasses.replace(obj, **{attrs[0]: value})
    inner = getattr(obj, attrs[0])
    return dataclasses.replace(obj, **{attrs[0]: _replace_path(inner, attrs[1:], value)})
