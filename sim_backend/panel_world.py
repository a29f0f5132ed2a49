"""The physical grow panel of the simulator: where it really stopped, what it really is.

cvfd knows the panel only by its :class:`~cvfd.cell.panel.PanelSpec` (the rough prior). The
panel that arrives here differs from it in two ways, as a real one does:

- the conveyor's stopping error: the whole panel is shifted in the base's x and y and
  turned about the vertical through the middle of its row of tubes (uniform, default up
  to +-10 mm and +-2 deg);
- manufacturing scatter, per tube and per slot (Gaussian, clipped at 3 sigma so that
  neighbouring collars stay apart): each tube's position along the row, each slot's
  height on its tube, its axis angle and its azimuth about the tube.

:func:`arrive` draws one such panel (:class:`PanelTruth`: the TRUE ``T_base_slot`` of every
slot; sim only, for the devices and the judge); :func:`add_panel_to_world` builds its
meshes: per tube a hollow cylinder with the slot holes cut out, per slot a collar.
Meshes come from trimesh primitives and manifold3d booleans (watertight); their
resolution (``*_SECTIONS``) keeps the whole panel near 16k triangles for the renderer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
import trimesh
from trimesh.creation import annulus, box, cylinder

from cvfd.errors import ConfigError, DataError
from cvfd.cell.panel import PanelSpec, SlotId, TubeSpec, slot_frame_in_tube, slot_name
from sim_backend.world import World, WorldObject

#: Segments around the tube (chord error 0.08 mm on a 75 mm tube).
TUBE_SECTIONS = 48
#: Segments around the bore and the collar (chord error under 0.1 mm on a 35 mm bore).
SLOT_SECTIONS = 32
#: How far the cutting tools reach past the surfaces they cut (m): booleans need
#: overlaps, not coincident faces.
BOOLEAN_OVERLAP_M = 0.002
TUBE_COLOUR = (0.92, 0.92, 0.90)  # white PVC
COLLAR_COLOUR = (0.80, 0.80, 0.78)  # a shade darker, so the rim shows in colour images


@dataclass(frozen=True)
class PanelArrival:
    """How a real panel differs from its spec. Angles in rad, lengths in m.

    Attributes
    ----------
    position_error_m : float
        Conveyor stopping error: the panel's centre lands within +-this of its nominal
        place in the base's x and in y (uniform), m.
    yaw_error_rad : float
        Conveyor stopping error: turn about the vertical through the panel's centre,
        uniform in +-this, rad.
    tube_spacing_sigma_m : float
        Manufacturing: each tube's position along the panel's y, sigma (m).
    slot_height_sigma_m : float
        Manufacturing: each slot's height on its tube (where its axis pierces the
        tube), sigma (m). Independent per slot (holes drilled from a jig), so the
        spacing between two slots scatters by sqrt(2) sigma.
    slot_angle_sigma_rad : float
        Manufacturing: each slot axis's angle below the horizontal, sigma (rad).
    slot_azimuth_sigma_rad : float
        Manufacturing: each slot's turn about its tube's axis, sigma (rad).
    clip_sigmas : float
        Gaussian scatter is clipped at this many sigmas (keeps collars apart).
    """

    position_error_m: float = 0.010
    yaw_error_rad: float = math.radians(2.0)
    tube_spacing_sigma_m: float = 0.001
    slot_height_sigma_m: float = 0.001
    slot_angle_sigma_rad: float = math.radians(1.0)
    slot_azimuth_sigma_rad: float = math.radians(0.5)
    clip_sigmas: float = 3.0

    def __post_init__(self) -> None:
        for name in (
            "position_error_m",
            "yaw_error_rad",
            "tube_spacing_sigma_m",
            "slot_height_sigma_m",
            "slot_angle_sigma_rad",
            "slot_azimuth_sigma_rad",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"panel arrival: {name} must be a finite number >= 0, got {value}")
        if not (math.isfinite(self.clip_sigmas) and self.clip_sigmas > 0.0):
            raise ConfigError(f"panel arrival: clip_sigmas must be > 0, got {self.clip_sigmas}")

    @classmethod
    def exact(cls) -> PanelArrival:
        """A panel exactly as specified, exactly where it should be (tests)."""
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SlotTruth:
    """One slot as built and as it stands.

    Attributes
    ----------
    slot_id : SlotId
    T_base_slot : pin.SE3
        True slot frame (mouth centre, z along the axis into the tube) in the base frame.
    T_tube_slot : pin.SE3
        True slot frame in its tube's (true) foot frame.
    pierce_height_m, angle_rad, azimuth_rad : float
        The drawn parameters of :func:`cvfd.cell.panel.slot_frame_in_tube` (m, rad, rad).
    """

    slot_id: SlotId
    T_base_slot: pin.SE3
    T_tube_slot: pin.SE3
    pierce_height_m: float
    angle_rad: float
    azimuth_rad: float


@dataclass(frozen=True)
class PanelTruth:
    """Ground truth of one panel arrival (sim only: cvfd never sees it).

    Attributes
    ----------
    spec : PanelSpec
        What the panel was meant to be.
    T_base_panel : pin.SE3
        True panel frame in the base frame (nominal pose plus stopping error).
    T_base_tube : tuple of pin.SE3
        True foot frame of each tube in the base frame.
    slots : dict SlotId -> SlotTruth
    """

    spec: PanelSpec
    T_base_panel: pin.SE3
    T_base_tube: tuple[pin.SE3, ...]
    slots: dict[SlotId, SlotTruth] = field(repr=False)

    def T_base_slot(self, slot_id: SlotId) -> pin.SE3:
        """True slot frame in the base frame (a copy)."""
        if slot_id not in self.slots:
            raise DataError(f"panel {self.spec.name!r} has no slot {slot_id}")
        return pin.SE3(self.slots[slot_id].T_base_slot)

    def slot_poses(self) -> dict[SlotId, pin.SE3]:
        """True ``T_base_slot`` of every slot."""
        return {sid: self.T_base_slot(sid) for sid in self.slots}


def _clipped_normal(rng: np.random.Generator, sigma: float, clip: float) -> float:
    return float(np.clip(rng.normal(0.0, sigma), -clip * sigma, clip * sigma)) if sigma > 0.0 else 0.0


def arrive(spec: PanelSpec, rng: np.random.Generator, arrival_cfg: PanelArrival = PanelArrival()) -> PanelTruth:
    """Draw one arrival of a panel built to ``spec``: the true panel, tube and slot
    poses. Reproducible for a given ``rng`` state (draws in a fixed order)."""
    if not isinstance(spec, PanelSpec):
        raise DataError(f"arrive needs a PanelSpec, got {type(spec).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise DataError("arrive needs a numpy Generator (np.random.default_rng(seed))")
    cfg = arrival_cfg
    dx, dy = rng.uniform(-cfg.position_error_m, cfg.position_error_m, 2) if cfg.position_error_m else (0.0, 0.0)
    dyaw = float(rng.uniform(-cfg.yaw_error_rad, cfg.yaw_error_rad)) if cfg.yaw_error_rad else 0.0
    # Turn about the panel's centre, then shift: the centre moves by exactly (dx, dy).
    centre = pin.SE3(np.eye(3), spec.centre_in_panel_m)
    turn = pin.SE3(pin.utils.rotate("z", dyaw), np.zeros(3))
    shift = pin.SE3(np.eye(3), np.array([dx, dy, 0.0]))
    T_nominal = spec.T_base_panel
    T_base_panel = shift * T_nominal * centre * turn * centre.inverse()

    clip = cfg.clip_sigmas
    tubes, slots = [], {}
    for i, tube in enumerate(spec.tubes):
        offset = pin.SE3(np.eye(3), np.array([0.0, _clipped_normal(rng, cfg.tube_spacing_sigma_m, clip), 0.0]))
        T_base_tube = T_base_panel * spec.T_panel_tube(i) * offset
        tubes.append(T_base_tube)
        for j in range(tube.n_slots):
            h = tube.pierce_height_m(j) + _clipped_normal(rng, cfg.slot_height_sigma_m, clip)
            a = tube.slot_angle_rad + _clipped_normal(rng, cfg.slot_angle_sigma_rad, clip)
            psi = _clipped_normal(rng, cfg.slot_azimuth_sigma_rad, clip)
            T_tube_slot = slot_frame_in_tube(tube, h, a, psi)
            slots[(i, j)] = SlotTruth((i, j), T_base_tube * T_tube_slot, T_tube_slot, h, a, psi)
    return PanelTruth(spec, T_base_panel, tuple(tubes), slots)


# Meshes ----------------------------------------------------------------------------------
def _tube_solid(tube: TubeSpec, radius_m: float, extra_m: float = 0.0) -> trimesh.Trimesh:
    """Solid cylinder on the tube's axis, foot frame, from -extra to length + extra."""
    solid = cylinder(radius=radius_m, height=tube.length_m + 2 * extra_m, sections=TUBE_SECTIONS)
    solid.apply_translation([0.0, 0.0, tube.length_m / 2])
    return solid


def slot_axis_angle_rad(T_tube_slot: pin.SE3) -> float:
    """Angle of a slot's axis below the horizontal (rad), from its pose in the tube."""
    z_axis = T_tube_slot.rotation[:, 2]
    return math.atan2(-z_axis[2], math.hypot(z_axis[0], z_axis[1]))


def _hole_cutter(tube: TubeSpec, T_tube_slot: pin.SE3) -> trimesh.Trimesh:
    """The bore's cylinder, tube frame, limited to the tube's front half: it cuts the
    front wall only, never the back wall that a steep axis runs on to."""
    r_out = tube.outer_diameter_m / 2
    # From the mouth past the plane of the tube's axis (where the half-space clips it).
    reach = tube.collar_length_m + 2 * r_out / math.cos(slot_axis_angle_rad(T_tube_slot))
    bore = cylinder(
        radius=tube.slot_diameter_m / 2,
        sections=SLOT_SECTIONS,
        segment=[[0.0, 0.0, -BOOLEAN_OVERLAP_M], [0.0, 0.0, reach]],
    )
    bore.apply_transform(T_tube_slot.homogeneous)
    # The tube's front half-space (x < 0), turned with the slot's azimuth.
    depth = r_out + BOOLEAN_OVERLAP_M
    half = box(extents=[depth, 2 * depth, tube.length_m + 2 * depth])
    half.apply_translation([-depth / 2, 0.0, tube.length_m / 2])
    azimuth = math.atan2(T_tube_slot.rotation[1, 2], T_tube_slot.rotation[0, 2])
    half.apply_transform(pin.SE3(pin.utils.rotate("z", azimuth), np.zeros(3)).homogeneous)
    return trimesh.boolean.intersection([bore, half], engine="manifold")


def tube_mesh(tube: TubeSpec, T_tube_slots: list[pin.SE3]) -> trimesh.Trimesh:
    """Hollow cylinder of ``tube`` in its foot frame (z from 0 to ``length_m``) with a
    hole of ``slot_diameter_m`` through the front wall for each slot pose given."""
    r_out = tube.outer_diameter_m / 2
    wall = annulus(r_min=r_out - tube.wall_thickness_m, r_max=r_out, height=tube.length_m, sections=TUBE_SECTIONS)
    wall.apply_translation([0.0, 0.0, tube.length_m / 2])
    if not T_tube_slots:
        return wall
    cutters = [_hole_cutter(tube, T) for T in T_tube_slots]
    return trimesh.boolean.difference([wall, *cutters], engine="manifold")


def collar_mesh(tube: TubeSpec, T_tube_slot: pin.SE3) -> trimesh.Trimesh:
    """The collar of a slot in the slot frame: a hollow cylinder on the z axis from the
    mouth (z = 0, the open end) inwards to where it meets the tube's outer surface;
    bore ``slot_diameter_m``, outer ``collar_outer_diameter_m``."""
    r_collar = tube.collar_outer_diameter_m / 2
    angle = slot_axis_angle_rad(T_tube_slot)
    # Far enough along the axis that the far end lies inside the tube everywhere (then
    # cut away), near enough that it does not come out of the tube again.
    far = tube.collar_length_m + r_collar * math.tan(angle) + tube.wall_thickness_m
    outer = cylinder(radius=r_collar, segment=[[0.0, 0.0, 0.0], [0.0, 0.0, far]], sections=SLOT_SECTIONS)
    bore = cylinder(
        radius=tube.slot_diameter_m / 2,
        sections=SLOT_SECTIONS,
        segment=[[0.0, 0.0, -BOOLEAN_OVERLAP_M], [0.0, 0.0, far + BOOLEAN_OVERLAP_M]],
    )
    solid = _tube_solid(tube, tube.outer_diameter_m / 2, BOOLEAN_OVERLAP_M)
    solid.apply_transform(T_tube_slot.inverse().homogeneous)
    return trimesh.boolean.difference([outer, bore, solid], engine="manifold")


def tube_name(tube_index: int) -> str:
    return f"tube{tube_index}"


def collar_name(slot_id: SlotId) -> str:
    return f"{slot_name(slot_id)}/collar"


def add_panel_to_world(world: World, truth: PanelTruth) -> list[WorldObject]:
    """Add the panel's tubes (kind ``tube``, named ``tube{i}``, frame = the tube's foot)
    and collars (kind ``collar``, named ``tube{i}/slot{j}/collar``, frame = the true slot
    frame) to ``world``; returns the objects added. All collide with the arm."""
    added = []
    for i, tube in enumerate(truth.spec.tubes):
        poses = [truth.slots[(i, j)].T_tube_slot for j in range(tube.n_slots)]
        added.append(
            world.add(
                WorldObject(tube_name(i), "tube", tube_mesh(tube, poses), pin.SE3(truth.T_base_tube[i]), TUBE_COLOUR)
            )
        )
        for j in range(tube.n_slots):
            s = truth.slots[(i, j)]
            added.append(
                world.add(
                    WorldObject(
                        collar_name((i, j)),
                        "collar",
                        collar_mesh(tube, s.T_tube_slot),
                        pin.SE3(s.T_base_slot),
                        COLLAR_COLOUR,
                    )
                )
            )
    return added


def remove_panel_from_world(world: World, truth: PanelTruth) -> None:
    """Remove the tubes and collars :func:`add_panel_to_world` added for ``truth``."""
    for i, tube in enumerate(truth.spec.tubes):
        world.remove(tube_name(i))
        for j in range(tube.n_slots):
            world.remove(collar_name((i, j)))
