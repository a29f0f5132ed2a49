"""The grow panel's specification: tubes, slots, collars, and the panel's nominal pose.

This is shared knowledge: the simulator builds the physical panel from it (adding the
conveyor's stopping error and manufacturing scatter), and cvfd's perception uses it as
the *rough prior* of where each slot is (pipeline step 3). It therefore lives in cvfd
and knows nothing of the simulator. Files: ``config/panels/*.toml`` (see
:func:`load_panel_spec`).

Frames (all right-handed, metres, radians)
------------------------------------------
``base``
    The robot base: x forward (towards the panel), z up.
``panel``
    Origin on the line the tubes stand on (the conveyor surface), on the axis of tube
    0. z up; x is the panel's normal pointing *away from the robot* (it equals the
    base's +x when the panel's yaw is 0); tubes stand along +y, tube ``i`` at
    ``y = i * tube_spacing_m``. ``T_base_panel`` = translation ``position_m`` and a
    rotation ``yaw_rad`` about z.
``tube``
    Tube ``i``'s foot: on its axis where it meets the panel's floor line, axes parallel
    to the panel's.
``slot``
    Origin at the centre of the slot's *mouth* (the open end of its collar, where a pod
    enters). z along the slot axis INTO the tube: away from the robot and downwards,
    ``slot_angle_rad`` below the horizontal. x = the panel's y (the base's y at yaw 0);
    y = z cross x (points into the tube and upwards). This is the frame of
    ``sim_backend.farmer.Layout.slot_pose``.

Slot geometry
-------------
A slot is a round hole (``slot_diameter_m``) through the tube's front wall (the side
facing the robot) with a collar: a short hollow cylinder on the same axis, bore
``slot_diameter_m``, outer ``collar_outer_diameter_m``, standing out of the tube
towards the robot and upwards. The slot axis lies in the tube's x-z plane. It pierces
the tube's outer surface (on the front generatrix) at the *pierce point*; the mouth is
``collar_length_m`` before that along the axis, so seen from the tube foot the mouth
centre is at ``(-(R + L cos a), 0, h)`` with R the tube's outer radius, L the collar
length, a the slot angle and h the slot's height. Slot ``j`` of a tube (0 = lowest) has
its mouth at ``h = first_slot_height_m + j * slot_spacing_m``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from cvfd.typed_config import build_section, read_toml
from cvfd.errors import ConfigError, DataError
from cvfd.screw.se3 import yaw_rad

#: A slot's identity: (tube index, slot index within the tube; 0 = lowest).
SlotId = tuple[int, int]

#: Steepest slot axis the geometry supports (rad below the horizontal): a steeper collar
#: would lie along the tube and its footprint would span several slot spacings.
MAX_SLOT_ANGLE_RAD = math.radians(80.0)
#: The mouth's upper rim must stand at least this far out of the tube's surface (m),
#: otherwise the tube wall would cover part of the mouth.
MIN_RIM_CLEARANCE_M = 0.002
#: Least vertical gap between the collar footprints of neighbouring slots (m).
MIN_COLLAR_GAP_M = 0.002
#: Least gap between the outer surfaces of neighbouring tubes (m).
MIN_TUBE_GAP_M = 0.005


def slot_name(slot_id: SlotId) -> str:
    """Name prefix of a slot's objects and records, e.g. ``"tube0/slot2"``."""
    tube, slot = slot_id
    return f"tube{tube}/slot{slot}"


def slot_rotation(angle_rad: float) -> np.ndarray:
    """(3, 3) rotation of the slot frame in the tube (or panel) frame for a slot axis
    ``angle_rad`` below the horizontal: columns x = (0, 1, 0), y = z cross x,
    z = (cos a, 0, -sin a) (into the tube, away from the robot, downwards)."""
    z_axis = np.array([math.cos(angle_rad), 0.0, -math.sin(angle_rad)])
    x_axis = np.array([0.0, 1.0, 0.0])
    return np.column_stack([x_axis, np.cross(z_axis, x_axis), z_axis])


@dataclass(frozen=True)
class TubeSpec:
    """One vertical growing tube and its slots. Every field is required in a file.

    Attributes
    ----------
    outer_diameter_m : float
        Tube outer diameter (m), e.g. 0.075.
    wall_thickness_m : float
        Tube wall thickness (m); less than the outer radius.
    length_m : float
        Tube length above the panel's floor line (m); every collar lies below its top.
    slot_diameter_m : float
        Diameter of the slot's hole and of its collar's bore (m): 0.030 or 0.035 in the
        paper's trials.
    slot_angle_rad : float
        Angle of the slot axis below the horizontal (rad), in [0, 80 deg]; 45 deg is the
        common tube. In a file give ``slot_angle_deg`` (degrees, converted) or
        ``slot_angle_rad``, not both.
    slot_spacing_m : float
        Vertical distance between neighbouring slots' mouths (m).
    first_slot_height_m : float
        Height of the lowest slot's mouth centre above the panel's floor line (m).
    n_slots : int
        Number of slots, >= 1.
    collar_length_m : float
        Distance along the slot axis from the mouth centre to where the axis pierces the
        tube's outer surface (m). The mouth's upper rim must clear the tube:
        ``collar_length_m >= collar_outer_radius * tan(slot_angle) + 2 mm``.
    collar_outer_diameter_m : float
        Collar outer diameter (m): above ``slot_diameter_m``, below
        ``outer_diameter_m``.
    """

    outer_diameter_m: float
    wall_thickness_m: float
    length_m: float
    slot_diameter_m: float
    slot_angle_rad: float
    slot_spacing_m: float
    first_slot_height_m: float
    n_slots: int
    collar_length_m: float
    collar_outer_diameter_m: float

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not math.isfinite(value):
                raise ConfigError(f"{f.name} must be a finite number, got {value}")
        r_out = self.outer_diameter_m / 2
        if not self.outer_diameter_m > 0.0:
            raise ConfigError(f"outer_diameter_m must be > 0 m, got {self.outer_diameter_m}")
        if not 0.0 < self.wall_thickness_m < r_out:
            raise ConfigError(f"wall_thickness_m must be in (0, outer radius {r_out}) m, got {self.wall_thickness_m}")
        if not self.slot_diameter_m > 0.0:
            raise ConfigError(f"slot_diameter_m must be > 0 m, got {self.slot_diameter_m}")
        if not self.slot_diameter_m < self.collar_outer_diameter_m < self.outer_diameter_m:
            raise ConfigError(
                f"collar_outer_diameter_m must lie between slot_diameter_m ({self.slot_diameter_m}) and "
                f"outer_diameter_m ({self.outer_diameter_m}), got {self.collar_outer_diameter_m}"
            )
        if not 0.0 <= self.slot_angle_rad <= MAX_SLOT_ANGLE_RAD:
            raise ConfigError(
                f"slot_angle_rad must be in [0, {MAX_SLOT_ANGLE_RAD:.4f}] rad (0 to 80 deg), got {self.slot_angle_rad}"
            )
        if self.n_slots < 1:
            raise ConfigError(f"n_slots must be >= 1, got {self.n_slots}")
        min_length = self.min_collar_length_m
        if not self.collar_length_m >= min_length:
            raise ConfigError(
                f"collar_length_m {self.collar_length_m} m is too short for a {self.collar_outer_diameter_m} m "
                f"collar at {math.degrees(self.slot_angle_rad):.1f} deg: the tube would cover the mouth's "
                f"upper rim; use at least {min_length:.4f} m"
            )
        footprint = self.collar_footprint_height_m
        if self.n_slots > 1 and not self.slot_spacing_m >= footprint + MIN_COLLAR_GAP_M:
            raise ConfigError(
                f"slot_spacing_m {self.slot_spacing_m} m: neighbouring collars ({footprint:.4f} m high on the "
                f"tube) would overlap; use at least {footprint + MIN_COLLAR_GAP_M:.4f} m, a thinner collar or "
                f"a flatter slot angle"
            )
        bottom = self.pierce_height_m(0) - footprint / 2
        if not bottom > 0.0:
            raise ConfigError(
                f"first_slot_height_m {self.first_slot_height_m} m: the lowest collar would reach below the "
                f"tube's foot (by {-bottom:.4f} m)"
            )
        top = max(
            self.pierce_height_m(self.n_slots - 1) + footprint / 2,
            self.mouth_height_m(self.n_slots - 1) + self.collar_outer_diameter_m / 2,
        )
        if not top < self.length_m:
            raise ConfigError(
                f"length_m {self.length_m} m: the highest collar reaches {top:.4f} m; make the tube longer "
                f"or lower the slots"
            )

    # Derived geometry ------------------------------------------------------------------
    @property
    def min_collar_length_m(self) -> float:
        """Shortest collar (m) for this collar and slot angle (:func:`min_collar_length_m`)."""
        return min_collar_length_m(self.collar_outer_diameter_m, self.slot_angle_rad)

    @property
    def collar_footprint_height_m(self) -> float:
        """The collar's footprint on the tube (m; :func:`collar_footprint_height_m`)."""
        return collar_footprint_height_m(self.collar_outer_diameter_m, self.slot_angle_rad)

    def mouth_height_m(self, slot_index: int) -> float:
        """Nominal height of slot ``slot_index``'s mouth centre above the tube foot (m)."""
        return self.first_slot_height_m + slot_index * self.slot_spacing_m

    def pierce_height_m(self, slot_index: int) -> float:
        """Nominal height (m) where slot ``slot_index``'s axis pierces the tube's outer
        surface: below the mouth by ``collar_length_m * sin(angle)``."""
        return self.mouth_height_m(slot_index) - self.collar_length_m * math.sin(self.slot_angle_rad)

    def T_tube_slot(self, slot_index: int) -> pin.SE3:
        """Nominal pose of slot ``slot_index``'s frame in the tube frame."""
        if not 0 <= slot_index < self.n_slots:
            raise DataError(f"slot index {slot_index} out of range: the tube has {self.n_slots} slots")
        return slot_frame_in_tube(self, self.pierce_height_m(slot_index), self.slot_angle_rad)


def min_collar_length_m(collar_outer_diameter_m: float, slot_angle_rad: float) -> float:
    """Shortest collar (m) of outer diameter ``collar_outer_diameter_m`` (m) at
    ``slot_angle_rad`` below the horizontal whose mouth's upper rim clears the tube by
    ``MIN_RIM_CLEARANCE_M``."""
    return collar_outer_diameter_m / 2 * math.tan(slot_angle_rad) + MIN_RIM_CLEARANCE_M


def collar_footprint_height_m(collar_outer_diameter_m: float, slot_angle_rad: float) -> float:
    """Vertical extent (m) of a collar where it meets the tube's front: the ellipse a
    cylinder tilted ``slot_angle_rad`` from the horizontal cuts in a vertical plane."""
    return collar_outer_diameter_m / math.cos(slot_angle_rad)


def slot_frame_in_tube(tube: TubeSpec, pierce_height_m: float, angle_rad: float, azimuth_rad: float = 0.0) -> pin.SE3:
    """``T_tube_slot`` of a slot whose axis pierces the tube's outer surface at height
    ``pierce_height_m`` (m) with its axis ``angle_rad`` below the horizontal; the whole
    slot turned by ``azimuth_rad`` about the tube's axis (0 = facing the robot).

    The mouth is ``tube.collar_length_m`` back along the axis from the pierce point.
    This is the one place the slot geometry is defined; the simulator calls it with the
    true (scattered) parameters."""
    R = slot_rotation(angle_rad)
    pierce = np.array([-tube.outer_diameter_m / 2, 0.0, pierce_height_m])
    mouth = pierce - tube.collar_length_m * R[:, 2]
    turn = pin.utils.rotate("z", azimuth_rad)
    return pin.SE3(turn @ R, turn @ mouth)


@dataclass(frozen=True)
class PanelSpec:
    """A grow panel: its tubes side by side and where it stops at the workstation.

    Attributes
    ----------
    name : str
        Identifies the spec (logs, the store).
    tubes : tuple of TubeSpec
        Tube 0 first, along the panel's +y; tubes may differ.
    tube_spacing_m : float
        Distance between neighbouring tube axes (m); ignored for a single tube.
    position_m : tuple of 3 floats
        Nominal position of the panel frame's origin in the base frame (m).
    yaw_rad : float
        Nominal rotation of the panel frame about the base's z (rad); 0 = the panel's x
        is the base's x. In a file: ``yaw_deg`` or ``yaw_rad``.
    """

    name: str
    tubes: tuple[TubeSpec, ...]
    tube_spacing_m: float
    position_m: tuple[float, float, float]
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "tubes", tuple(self.tubes))
        object.__setattr__(self, "position_m", tuple(float(v) for v in self.position_m))
        if not self.name:
            raise ConfigError("name must be a non-empty string")
        if not self.tubes:
            raise ConfigError("a panel needs at least one tube")
        if not all(isinstance(t, TubeSpec) for t in self.tubes):
            raise ConfigError("tubes must be TubeSpec instances")
        if len(self.position_m) != 3 or not all(math.isfinite(v) for v in self.position_m):
            raise ConfigError(f"position_m must be 3 finite numbers (m), got {self.position_m}")
        if not math.isfinite(self.yaw_rad):
            raise ConfigError(f"yaw_rad must be finite, got {self.yaw_rad}")
        for i in range(len(self.tubes) - 1):
            a, b = self.tubes[i], self.tubes[i + 1]
            least = (a.outer_diameter_m + b.outer_diameter_m) / 2 + MIN_TUBE_GAP_M
            if not self.tube_spacing_m >= least:
                raise ConfigError(
                    f"tube_spacing_m {self.tube_spacing_m} m: tubes {i} and {i + 1} would touch; "
                    f"use at least {least:.4f} m"
                )

    @property
    def T_base_panel(self) -> pin.SE3:
        """Nominal pose of the panel frame in the base frame."""
        return pin.SE3(pin.utils.rotate("z", self.yaw_rad), np.array(self.position_m))

    def placed_at(self, T_base_panel: pin.SE3) -> "PanelSpec":
        """This spec standing at ``T_base_panel`` (its position and its turn about z;
        a panel stands on the floor): e.g. where it was registered."""
        x, y, z = (float(v) for v in T_base_panel.translation)
        return dataclasses.replace(self, position_m=(x, y, z), yaw_rad=yaw_rad(T_base_panel.rotation))

    @property
    def centre_in_panel_m(self) -> np.ndarray:
        """(3,) middle of the row of tube feet, panel frame (m): the point the
        conveyor's yaw error turns about."""
        return np.array([0.0, (len(self.tubes) - 1) * self.tube_spacing_m / 2, 0.0])

    def T_panel_tube(self, tube_index: int) -> pin.SE3:
        """Nominal pose of tube ``tube_index``'s foot frame in the panel frame."""
        if not 0 <= tube_index < len(self.tubes):
            raise DataError(f"tube index {tube_index} out of range: the panel has {len(self.tubes)} tubes")
        return pin.SE3(np.eye(3), np.array([0.0, tube_index * self.tube_spacing_m, 0.0]))

    def slot_ids(self) -> list[SlotId]:
        """Every slot, tube by tube, lowest slot first."""
        return [(i, j) for i, tube in enumerate(self.tubes) for j in range(tube.n_slots)]

    def tube_of(self, slot_id: SlotId) -> TubeSpec:
        """The spec of the tube holding ``slot_id`` (checks the id)."""
        tube_index, slot_index = slot_id
        if not 0 <= tube_index < len(self.tubes) or not 0 <= slot_index < self.tubes[tube_index].n_slots:
            raise DataError(f"panel {self.name!r} has no slot {slot_id}")
        return self.tubes[tube_index]

    def nominal_slot_pose(self, slot_id: SlotId) -> pin.SE3:
        """``T_base_slot`` of one slot from the spec and the nominal panel pose."""
        tube = self.tube_of(slot_id)
        tube_index, slot_index = slot_id
        return self.T_base_panel * self.T_panel_tube(tube_index) * tube.T_tube_slot(slot_index)

    def nominal_slot_poses(self) -> dict[SlotId, pin.SE3]:
        """``T_base_slot`` of every slot: the rough prior (no stopping error, no
        manufacturing scatter)."""
        return {sid: self.nominal_slot_pose(sid) for sid in self.slot_ids()}


# Loading ---------------------------------------------------------------------------------
_TOP_KEYS = {"name", "tube_spacing_m", "pose", "tube_defaults", "tubes"}
_POSE_KEYS = {"position_m", "yaw_rad", "yaw_deg"}


def _degrees_to_radians(table: dict, where: str) -> dict:
    """Copy of ``table`` with every ``X_deg`` key replaced by ``X_rad`` (converted)."""
    out = dict(table)
    for key in [k for k in table if k.endswith("_deg")]:
        rad_key = key[: -len("_deg")] + "_rad"
        if rad_key in table:
            raise ConfigError(f"{where}: give {key} or {rad_key}, not both")
        value = out.pop(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}.{key}: {value!r} is not a number of degrees")
        out[rad_key] = math.radians(value)
    return out


def _tube_from_table(table: dict, where: str) -> TubeSpec:
    table = _degrees_to_radians(table, where)
    required = [f.name for f in dataclasses.fields(TubeSpec)]
    missing = [k for k in required if k not in table]
    if missing:
        raise ConfigError(f"{where}: missing key(s) {missing} (every tube needs {required})")
    return build_section(TubeSpec, table, where)


def _pose_from_table(table: Any, where: str) -> tuple[tuple[float, float, float], float]:
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table with position_m and yaw_deg (or yaw_rad)")
    unknown = sorted(set(table) - _POSE_KEYS)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(_POSE_KEYS)}")
    table = _degrees_to_radians(table, where)
    position = table.get("position_m")
    if (
        not isinstance(position, list)
        or len(position) != 3
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in position)
    ):
        raise ConfigError(f"{where}.position_m: expected [x, y, z] in metres, got {position!r}")
    yaw = table.get("yaw_rad", 0.0)
    if isinstance(yaw, bool) or not isinstance(yaw, (int, float)):
        raise ConfigError(f"{where}.yaw_rad: {yaw!r} is not a number")
    return (float(position[0]), float(position[1]), float(position[2])), float(yaw)


def panel_spec_from_dict(doc: dict, where: str = "panel spec") -> PanelSpec:
    """A :class:`PanelSpec` from a parsed TOML document (see :func:`load_panel_spec`);
    ``where`` prefixes every error message (the file's name)."""
    if not isinstance(doc, dict):
        raise ConfigError(f"{where}: expected a table")
    unknown = sorted(set(doc) - _TOP_KEYS)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(_TOP_KEYS)}")
    name = doc.get("name")
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{where}: name must be a non-empty string, got {name!r}")
    if "pose" not in doc:
        raise ConfigError(f"{where}: missing [pose] (position_m, yaw_deg): where the panel stops")
    position, yaw = _pose_from_table(doc["pose"], f"{where}: [pose]")
    defaults = doc.get("tube_defaults", {})
    if not isinstance(defaults, dict):
        raise ConfigError(f"{where}: [tube_defaults] must be a table")
    tube_keys = {f.name for f in dataclasses.fields(TubeSpec)} | {"slot_angle_deg"}
    unknown = sorted(set(defaults) - tube_keys)
    if unknown:
        raise ConfigError(f"{where}: [tube_defaults]: unknown key(s) {unknown}; known: {sorted(tube_keys)}")
    tables = doc.get("tubes")
    if not isinstance(tables, list) or not tables or not all(isinstance(t, dict) for t in tables):
        raise ConfigError(f"{where}: expected at least one [[tubes]] table")
    tubes = []
    for i, table in enumerate(tables):
        merged = dict(defaults)
        # A tube's own angle replaces the default's, whichever unit either uses.
        if {"slot_angle_deg", "slot_angle_rad"} & set(table):
            merged.pop("slot_angle_deg", None)
            merged.pop("slot_angle_rad", None)
        merged.update(table)
        tubes.append(_tube_from_table(merged, f"{where}: tubes[{i}]"))
    spacing = doc.get("tube_spacing_m")
    if spacing is None:
        if len(tubes) > 1:
            raise ConfigError(f"{where}: missing tube_spacing_m (m) for a panel of {len(tubes)} tubes")
        spacing = 0.0
    if isinstance(spacing, bool) or not isinstance(spacing, (int, float)):
        raise ConfigError(f"{where}.tube_spacing_m: {spacing!r} is not a number")
    try:
        return PanelSpec(name=name, tubes=tuple(tubes), tube_spacing_m=float(spacing), position_m=position, yaw_rad=yaw)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from e


def load_panel_spec(path: str | Path) -> PanelSpec:
    """The panel spec in a TOML file (``config/panels/default.toml`` documents the
    format). Raises :class:`~cvfd.errors.ConfigError` naming the file and the key for a
    missing file, bad TOML, unknown, missing, mistyped or out-of-range keys."""
    path = Path(path)
    return panel_spec_from_dict(read_toml(path, "panel spec"), str(path))


#: The panel specs shipped with the sources.
PANELS_DIR = Path(__file__).resolve().parents[2] / "config" / "panels"
DEFAULT_PANEL_PATH = PANELS_DIR / "default.toml"


def panel_spec_to_toml(spec: PanelSpec) -> str:
    """``spec`` as the text of a panel spec file that :func:`load_panel_spec` reads
    back to an equal spec: every tube written out in full, angles in radians (floats
    as Python writes them, so nothing is lost on the way)."""

    def value(v: object) -> str:
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        return repr(v)

    lines = [
        "# A panel spec written by cvfd (cvfd/cell/panel.py documents the format).",
        f"name = {value(spec.name)}",
        f"tube_spacing_m = {value(spec.tube_spacing_m)}",
        "",
        "[pose]",
        f"position_m = [{', '.join(value(v) for v in spec.position_m)}]",
        f"yaw_rad = {value(spec.yaw_rad)}",
    ]
    for tube in spec.tubes:
        lines += ["", "[[tubes]]"]
        lines += [f"{f.name} = {value(getattr(tube, f.name))}" for f in dataclasses.fields(TubeSpec)]
    return "\n".join(lines) + "\n"


def read_panel_toml(text: str, where: str = "panel spec") -> dict:
    """The TOML document in ``text``; ConfigError naming ``where`` if it is not TOML."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{where}: not valid TOML: {e}") from e
