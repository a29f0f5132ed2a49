"""Random grow panels: specs drawn from physical ranges, for the bench's generalisation.

A :class:`PanelFamily` holds the ranges (tube count and pipe size, slot diameter and
angle, collars, slot and tube spacing, the panel's height, where it stops on the
conveyor and its yaw, how often a tube differs from the panel's first); a draw
(:func:`random_panel`) is valid by construction *and* checked the way a file is: the
spec is written as TOML, read back by :func:`cvfd.cell.panel.panel_spec_from_dict` (every
geometric rule of :class:`~cvfd.cell.panel.TubeSpec` and :class:`~cvfd.cell.panel.PanelSpec`)
and placed in the cell (:func:`placement_problems`: every mouth in the arm's working
band, no tube over a tray). A draw that fails is drawn again, a bounded number of times.

Units: metres and radians; ranges are ``(low, high)`` and drawn uniformly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cvfd.cell.layout import CellLayout
from cvfd.errors import ConfigError
from cvfd.cell.panel import (
    PanelSpec,
    TubeSpec,
    collar_footprint_height_m,
    min_collar_length_m,
    panel_spec_from_dict,
    panel_spec_to_toml,
    read_panel_toml,
)

#: Draws tried for one valid panel before the family is declared unusable.
MAX_DRAWS = 200


@dataclass(frozen=True)
class PanelFamily:
    """The physical ranges random panels come from (m, rad; ``(low, high)`` pairs).

    Attributes
    ----------
    n_tubes : (int, int)
        Tubes per panel, inclusive.
    tube_outer_diameters_m : tuple of float
        The pipe sizes a tube is cut from (one is picked).
    slot_diameter_m, slot_angle_rad : (float, float)
        The slot's bore and its axis below the horizontal.
    collar_wall_m : (float, float)
        Collar wall thickness: its outer diameter is the bore plus twice this.
    collar_extra_m : (float, float)
        How much longer the collar is than the shortest whose mouth clears the tube.
    n_slots : (int, int)
        Slots per tube, inclusive.
    first_slot_height_m : (float, float)
        The lowest mouth's height above the conveyor.
    collar_gap_m : (float, float)
        Vertical gap between neighbouring collars' footprints on the tube.
    tube_gap_m : (float, float)
        Gap between neighbouring tubes' outer surfaces.
    headroom_m : (float, float)
        Tube length above its highest collar.
    mixed_tube_probability : float
        Chance that a tube after the first is drawn on its own (else it copies tube 0).
    mouth_distance_m : (float, float)
        The panel's middle mouth line in front of the robot base (base x, before yaw).
    lateral_offset_m : (float, float)
        The panel's middle off the base's x axis (base y).
    yaw_rad : (float, float)
        The panel's nominal turn about z on the conveyor.
    """

    n_tubes: tuple[int, int] = (1, 4)
    tube_outer_diameters_m: tuple[float, ...] = (0.063, 0.075, 0.090)
    slot_diameter_m: tuple[float, float] = (0.025, 0.040)
    slot_angle_rad: tuple[float, float] = (math.radians(30.0), math.radians(65.0))
    collar_wall_m: tuple[float, float] = (0.002, 0.004)
    collar_extra_m: tuple[float, float] = (0.0, 0.015)
    n_slots: tuple[int, int] = (3, 6)
    first_slot_height_m: tuple[float, float] = (0.15, 0.24)
    collar_gap_m: tuple[float, float] = (0.01, 0.04)
    tube_gap_m: tuple[float, float] = (0.015, 0.05)
    headroom_m: tuple[float, float] = (0.02, 0.10)
    mixed_tube_probability: float = 0.5
    mouth_distance_m: tuple[float, float] = (0.52, 0.60)
    lateral_offset_m: tuple[float, float] = (-0.04, 0.04)
    yaw_rad: tuple[float, float] = (math.radians(-10.0), math.radians(10.0))

    def __post_init__(self) -> None:
        for name in (
            "n_tubes",
            "slot_diameter_m",
            "slot_angle_rad",
            "collar_wall_m",
            "collar_extra_m",
            "n_slots",
            "first_slot_height_m",
            "collar_gap_m",
            "tube_gap_m",
            "headroom_m",
            "mouth_distance_m",
            "lateral_offset_m",
            "yaw_rad",
        ):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ConfigError(f"panel family: {name} must be a finite (low, high) with low <= high, got {(lo, hi)}")
        if self.n_tubes[0] < 1 or self.n_slots[0] < 1:
            raise ConfigError("panel family: n_tubes and n_slots start at 1")
        if not self.tube_outer_diameters_m or min(self.tube_outer_diameters_m) <= 2 * self.slot_diameter_m[1] / 2:
            raise ConfigError("panel family: every pipe must be wider than the widest slot")
        if not 0.0 <= self.mixed_tube_probability <= 1.0:
            raise ConfigError(
                f"panel family: mixed_tube_probability must be in [0, 1], got {self.mixed_tube_probability}"
            )


#: Where a slot's mouth may be for the arm and its wrist camera (base frame, m): the
#: band the default panel's slots and their view poses sit well inside.
WORKING_BAND_M = {"x": (0.45, 0.68), "y": (-0.26, 0.26), "z": (0.12, 0.56)}
#: Least horizontal clearance between a tube and a tray's footprint (m).
TRAY_CLEARANCE_M = 0.03
#: Drawn collars are at least this much longer than the shortest valid one (m).
COLLAR_LENGTH_SPARE_M = 0.001


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(bounds[0], bounds[1]))


def _draw_tube(rng: np.random.Generator, family: PanelFamily, first_slot_height_m: float) -> TubeSpec:
    outer = float(rng.choice(family.tube_outer_diameters_m))
    bore = _uniform(rng, family.slot_diameter_m)
    angle = _uniform(rng, family.slot_angle_rad)
    collar = bore + 2 * _uniform(rng, family.collar_wall_m)
    collar = min(collar, outer - 0.01)
    collar_length = min_collar_length_m(collar, angle) + COLLAR_LENGTH_SPARE_M + _uniform(rng, family.collar_extra_m)
    footprint = collar_footprint_height_m(collar, angle)
    spacing = footprint + _uniform(rng, family.collar_gap_m)
    n_slots = int(rng.integers(family.n_slots[0], family.n_slots[1] + 1))
    # The lowest collar must stand clear of the tube's foot: its footprint's bottom above 0.
    first = max(first_slot_height_m, collar_length * math.sin(angle) + footprint / 2 + 0.01)
    highest = first + (n_slots - 1) * spacing
    top = max(highest + collar / 2, highest - collar_length * math.sin(angle) + footprint / 2)
    return TubeSpec(
        outer_diameter_m=outer,
        wall_thickness_m=0.003,
        length_m=top + _uniform(rng, family.headroom_m),
        slot_diameter_m=bore,
        slot_angle_rad=angle,
        slot_spacing_m=spacing,
        first_slot_height_m=first,
        n_slots=n_slots,
        collar_length_m=collar_length,
        collar_outer_diameter_m=collar,
    )


def _draw(rng: np.random.Generator, family: PanelFamily, name: str) -> PanelSpec:
    n_tubes = int(rng.integers(family.n_tubes[0], family.n_tubes[1] + 1))
    first_height = _uniform(rng, family.first_slot_height_m)
    tubes = [_draw_tube(rng, family, first_height)]
    for _ in range(n_tubes - 1):
        mixed = rng.uniform() < family.mixed_tube_probability
        tubes.append(_draw_tube(rng, family, first_height) if mixed else tubes[0])
    widest = max(t.outer_diameter_m for t in tubes)
    spacing = widest + _uniform(rng, family.tube_gap_m) if n_tubes > 1 else 0.0
    # The panel frame sits on tube 0's axis; place the row's middle mouth where drawn.
    t0 = tubes[0]
    reach_out = t0.outer_diameter_m / 2 + t0.collar_length_m * math.cos(t0.slot_angle_rad)
    yaw = _uniform(rng, family.yaw_rad)
    half_row = (n_tubes - 1) * spacing / 2
    middle = np.array([_uniform(rng, family.mouth_distance_m) + reach_out, _uniform(rng, family.lateral_offset_m)])
    turn = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    origin = middle - turn @ np.array([0.0, half_row])
    return PanelSpec(
        name=name,
        tubes=tuple(tubes),
        tube_spacing_m=spacing,
        position_m=(float(origin[0]), float(origin[1]), 0.0),
        yaw_rad=yaw,
    )


def placement_problems(spec: PanelSpec, layout: CellLayout = CellLayout()) -> list[str]:
    """What keeps ``spec`` (at its nominal pose) from working in the cell: slot mouths
    outside :data:`WORKING_BAND_M`, a tube standing over a tray. Empty when it fits."""
    problems = []
    for sid, T in spec.nominal_slot_poses().items():
        for k, axis in enumerate("xyz"):
            lo, hi = WORKING_BAND_M[axis]
            if not lo <= T.translation[k] <= hi:
                problems.append(
                    f"slot {sid}'s mouth at {axis} = {T.translation[k]:.3f} m is outside the arm's "
                    f"working band [{lo}, {hi}] m"
                )
    trays = [
        (
            "sapling tray",
            np.asarray(layout.sapling_tray_position_m[:2]),
            np.asarray(layout.sapling_tray_footprint_m) / 2,
        ),
        (
            "collection tray",
            np.asarray(layout.collection_tray_position_m[:2]),
            np.asarray(layout.collection_tray_extents_m[:2]) / 2,
        ),
    ]
    for i, tube in enumerate(spec.tubes):
        foot = (spec.T_base_panel * spec.T_panel_tube(i)).translation[:2]
        for name, centre, half in trays:
            outside = np.maximum(np.abs(foot - centre) - half, 0.0)
            if np.linalg.norm(outside) < tube.outer_diameter_m / 2 + TRAY_CLEARANCE_M:
                problems.append(f"tube {i} stands over the {name}")
    return problems


def random_panel(
    rng: np.random.Generator,
    family: PanelFamily = PanelFamily(),
    name: str = "random",
    layout: CellLayout = CellLayout(),
) -> PanelSpec:
    """One valid panel spec drawn from ``family``: it passes the file loader's checks
    (written as TOML and read back) and :func:`placement_problems`. Raises
    :class:`~cvfd.errors.ConfigError` when :data:`MAX_DRAWS` draws give none."""
    last = ""
    for _ in range(MAX_DRAWS):
        try:
            spec = _draw(rng, family, name)
            spec = panel_spec_from_dict(read_panel_toml(panel_spec_to_toml(spec)), name)
        except ConfigError as e:
            last = str(e)
            continue
        problems = placement_problems(spec, layout)
        if not problems:
            return spec
        last = problems[0]
    raise ConfigError(f"panel family: no valid panel in {MAX_DRAWS} draws (last: {last}); widen the ranges")


def random_panels(n: int, seed: int, family: PanelFamily = PanelFamily()) -> list[PanelSpec]:
    """``n`` panels ``random-S-K`` (S the seed, K = 0..n-1), the same for the same seed."""
    if n < 1:
        raise ConfigError(f"panel family: need at least 1 panel, got {n}")
    rng = np.random.default_rng([seed, 16])
    return [random_panel(rng, family, f"random-{seed}-{k}") for k in range(n)]
