"""What cvfd knows of the cell's solid objects, to check free-space moves for collisions.

The obstacles come from what cvfd is told, never from the simulator: the panel spec at
its nominal pose (tubes as cylinders on their axes, each slot's collar as a cylinder
from its mouth into the tube; the conveyor's stopping error is what ``margin_m`` is
for) and boxes given by the cell's commissioning (the trays). The arm is the Panda's
collision geometry (pinocchio + coal), hand and fingers included; the base's first two
links stand on the table and are not checked.

A free-space move whose path is clear by ``margin_m`` may take the time-optimal way, a
straight line in joint space, instead of following a screw. What the hand holds (a pod,
a plant's stem) is one more moving part (:meth:`CellModel.holding`), fixed to the TCP.
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from cvfd.errors import ConfigError
from cvfd.cell.panel import PanelSpec
from cvfd.planning.robot_model import PandaModel

#: Arm geometries not checked: the base and first link stand on the table.
UNCHECKED_GEOMETRIES = ("panda_link0_0", "panda_link1_0")


@dataclass(frozen=True)
class CollisionConfig:
    """``margin_m``: the clearance a path must keep from every obstacle (m);
    ``max_step_rad``: the path is checked at configurations at most this far apart on
    any joint (rad)."""

    margin_m: float = 0.03
    max_step_rad: float = 0.02

    def __post_init__(self) -> None:
        if not 0.0 <= self.margin_m <= 0.2:
            raise ConfigError(f"collision margin must be 0..0.2 m, got {self.margin_m!r}")
        if not 0.0 < self.max_step_rad <= 0.1:
            raise ConfigError(f"collision check step must be in (0, 0.1] rad, got {self.max_step_rad!r}")


@dataclass(frozen=True)
class Obstacle:
    """A solid: its coal geometry, pose in the base frame, and a bounding sphere
    (``radius_m`` about the pose's origin) for the quick rejection."""

    name: str
    geometry: coal.CollisionGeometry
    T_base_obj: pin.SE3
    radius_m: float


def _transform(T: pin.SE3) -> coal.Transform3s:
    return coal.Transform3s(np.ascontiguousarray(T.rotation), np.ascontiguousarray(T.translation))


def box(name: str, centre_m, extents_m) -> Obstacle:
    """An axis-aligned box: ``centre_m`` (3,), ``extents_m`` (3,) full sizes (m)."""
    extents = np.asarray(extents_m, dtype=float)
    return Obstacle(
        name,
        coal.Box(*extents),
        pin.SE3(np.eye(3), np.asarray(centre_m, dtype=float)),
        float(np.linalg.norm(extents) / 2),
    )


def _cylinder(name: str, radius_m: float, length_m: float, T_base_centre: pin.SE3) -> Obstacle:
    return Obstacle(name, coal.Cylinder(radius_m, length_m), T_base_centre, float(np.hypot(radius_m, length_m / 2)))


@dataclass(frozen=True)
class Stems:
    """The plants' stems standing out of slots' mouths: rigid to the hand (their leaves
    are not, and are not obstacles). ``slot_ids``: the slots that may hold a plant
    (tube, slot); ``out_m``: how far a stem stands out of the mouth along the slot axis
    (m); ``diameter_m``: the stem's (m)."""

    slot_ids: frozenset = frozenset()
    out_m: float = 0.03
    diameter_m: float = 0.008


def panel_obstacles(
    spec: PanelSpec, T_base_panel: pin.SE3 | None = None, skip: tuple = (), stems: Stems | None = None
) -> list[Obstacle]:
    """Tubes and collars of ``spec`` with the panel at ``T_base_panel`` (default: the
    spec's nominal pose), and the ``stems`` standing out of their slots; the collars
    and stems of the slots in ``skip`` are left out."""
    T_panel = spec.T_base_panel if T_base_panel is None else T_base_panel
    out = []
    if stems is not None:
        for i, j in sorted(set(stems.slot_ids) - {tuple(s) for s in skip}):
            mid = (
                T_panel
                * spec.T_panel_tube(i)
                * spec.tubes[i].T_tube_slot(j)
                * pin.SE3(np.eye(3), np.array([0.0, 0.0, -stems.out_m / 2]))
            )
            out.append(_cylinder(f"tube{i}/slot{j}/stem", stems.diameter_m / 2, stems.out_m, mid))
    for i, tube in enumerate(spec.tubes):
        T_tube = T_panel * spec.T_panel_tube(i)
        centre = T_tube * pin.SE3(np.eye(3), np.array([0.0, 0.0, tube.length_m / 2]))
        out.append(_cylinder(f"tube{i}", tube.outer_diameter_m / 2, tube.length_m, centre))
        for j in range(tube.n_slots):
            if (i, j) in skip:
                continue
            # collar_length_m is to where the axis pierces the tube; the collar's upper side
            # runs on until it meets the tube, r tan(angle) further (inside the tube beyond).
            r = tube.collar_outer_diameter_m / 2
            length = tube.collar_length_m + r * np.tan(tube.slot_angle_rad) + tube.wall_thickness_m
            mid = T_tube * tube.T_tube_slot(j) * pin.SE3(np.eye(3), np.array([0.0, 0.0, length / 2]))
            out.append(_cylinder(f"tube{i}/slot{j}/collar", r, length, mid))
    return out


class CellModel:
    """The obstacles, and the check of a joint path against them."""

    def __init__(
        self,
        model: PandaModel,
        obstacles: list[Obstacle],
        config: CollisionConfig = CollisionConfig(),
        held: Obstacle | None = None,
        held_may_touch: frozenset[str] = frozenset(),
    ):
        self.model = model
        self.obstacles = list(obstacles)
        self.config = config
        #: What the hand holds: its geometry, ``T_base_obj`` read as its pose in the TCP frame.
        self.held = held
        #: Obstacles the held object goes into (its tray, the tube of its slot): not checked for it.
        self.held_may_touch = frozenset(held_may_touch)
        self._held_exempt = frozenset(n for n, o in enumerate(self.obstacles) if o.name in self.held_may_touch)
        self._geom, self._gdata = model.collision
        self._arm = [(k, g) for k, g in enumerate(self._geom.geometryObjects) if g.name not in UNCHECKED_GEOMETRIES]
        for _, g in self._arm:
            g.geometry.computeLocalAABB()  # the quick rejection's bounding spheres
        self._arm_radius = np.array([g.geometry.aabb_radius for _, g in self._arm])
        self._obs_centre = np.array([o.T_base_obj.translation for o in self.obstacles]).reshape(-1, 3)
        self._obs_radius = np.array([o.radius_m for o in self.obstacles])
        self._obs_tf = [_transform(o.T_base_obj) for o in self.obstacles]
        self._request = coal.CollisionRequest()
        self._request.security_margin = config.margin_m

    def first_contact(self, q: np.ndarray, exempt: frozenset[int] = frozenset()) -> str | None:
        """``"arm part ~ obstacle"`` for the first pair closer than the margin at joint
        angles ``q`` (7,), or None if clear; obstacles whose index is in ``exempt`` are
        not checked."""
        for name, _ in self._contacts(q, exempt, first_only=True):
            return name
        return None

    def holding(self, held: Obstacle | None, may_touch=()) -> "CellModel":
        """The same obstacles, with ``held`` (its ``T_base_obj`` read as ``T_tcp_obj``)
        moving with the hand; None: the hand is empty. ``may_touch``: names of the
        obstacles it goes into or comes out of (not checked for it), besides this model's own."""
        return CellModel(self.model, self.obstacles, self.config, held, self.held_may_touch | frozenset(may_touch))

    def without(self, names) -> "CellModel":
        """The same model less the obstacles named in ``names`` (another model checks
        them more closely)."""
        names = frozenset(names)
        return CellModel(
            self.model, [o for o in self.obstacles if o.name not in names], self.config, self.held, self.held_may_touch
        )

    def contact_indices(self, q: np.ndarray) -> frozenset[int]:
        """Indices of the obstacles closer than the margin to the arm at ``q`` (7,)."""
        return frozenset(n for _, n in self._contacts(q, frozenset(), first_only=False))

    def _moving_parts(self, q: np.ndarray):
        """(name, geometry, T_base_part, centre, radius) of the arm's parts at ``q``, and
        of what the hand holds."""
        m = self.model
        pin.updateGeometryPlacements(m.model, m.data, self._geom, self._gdata, np.asarray(q, dtype=float))
        for (k, g), r_arm in zip(self._arm, self._arm_radius):
            T = self._gdata.oMg[k]
            yield g.name, g.geometry, T, T.act(g.geometry.aabb_center), r_arm, frozenset()
        if self.held is not None:
            T = m.fk(q) * self.held.T_base_obj
            yield f"held {self.held.name}", self.held.geometry, T, T.translation, self.held.radius_m, self._held_exempt

    def _contacts(self, q: np.ndarray, exempt: frozenset[int], first_only: bool):
        parts = list(self._moving_parts(q))
        if not parts or not len(self.obstacles):
            return
        # The quick rejection for every pair at once: bounding spheres apart by more than the margin.
        centres = np.array([part[3] for part in parts])
        radii = np.array([part[4] for part in parts])
        gap = np.linalg.norm(centres[:, None, :] - self._obs_centre[None, :, :], axis=2)
        near = gap <= self._obs_radius[None, :] + radii[:, None] + self.config.margin_m
        placed: dict[int, coal.Transform3s] = {}  # each part's pose for coal, made once
        for i, n in zip(*np.nonzero(near)):  # parts in order, then obstacles: the order checked before
            name, geometry, T, _, _, its_own = parts[i]
            if n in exempt or n in its_own:
                continue
            if i not in placed:
                placed[i] = _transform(T)
            result = coal.CollisionResult()
            if coal.collide(geometry, placed[i], self.obstacles[n].geometry, self._obs_tf[n], self._request, result):
                yield f"{name} ~ {self.obstacles[n].name}", int(n)
                if first_only:
                    return

    def joint_line_contact(self, q_from: np.ndarray, q_to: np.ndarray) -> str | None:
        """The first contact along the straight joint-space line ``q_from`` → ``q_to``
        (checked every ``max_step_rad`` on the joint that moves most), or None."""
        return path_contact(self, np.stack([np.asarray(q_from, dtype=float), np.asarray(q_to, dtype=float)]))


def panel_pose_from_slot(spec: PanelSpec, slot_id, T_base_slot_estimated: pin.SE3) -> pin.SE3:
    """The panel's pose that puts ``slot_id``'s mouth where it was estimated, turned
    about the vertical by the estimate's yaw: the conveyor's stopping error (a shift and
    a turn on the floor). The slot's own tilt is not the panel's (it is the slot's
    manufacturing scatter), so it is not passed on to the other slots."""
    T_nom = spec.nominal_slot_pose(slot_id)
    x_nom, x_est = T_nom.rotation[:, 0], T_base_slot_estimated.rotation[:, 0]
    yaw = np.arctan2(x_est[1], x_est[0]) - np.arctan2(x_nom[1], x_nom[0])
    R = pin.utils.rotate("z", float(yaw))
    shift = pin.SE3(R, T_base_slot_estimated.translation - R @ T_nom.translation)
    return shift * spec.T_base_panel


def path_contact(cell: CellModel, q_path: np.ndarray, leaving: bool = False) -> str | None:
    """The first contact along a sampled joint path (M, 7), with configurations added
    between samples so that none is more than ``max_step_rad`` from the next; each
    configuration is checked once. None if clear.

    ``leaving``: the path may start within the margin of something (the hand at work
    next to a collar) and move out of it: an obstacle the arm is closer than the margin
    to at the start is not checked until the arm is clear of it; from then on it is."""
    q_path = np.asarray(q_path, dtype=float)
    dense = _densified(q_path, cell.config.max_step_rad)
    exempt = cell.contact_indices(dense[0]) if leaving else frozenset()
    for q in dense:
        if exempt:
            exempt = exempt & cell.contact_indices(q)
        contact = cell.first_contact(q, exempt)
        if contact is not None:
            return contact
    return None


def _densified(q_path: np.ndarray, max_step_rad: float) -> np.ndarray:
    """``q_path`` (M, 7) with straight-line configurations inserted where neighbours are
    more than ``max_step_rad`` apart on some joint."""
    out = [q_path[:1]]
    for a, b in zip(q_path[:-1], q_path[1:]):
        n = max(1, int(np.ceil(np.abs(b - a).max() / max_step_rad)))
        out.append(a + np.outer(np.arange(1, n + 1) / n, b - a))
    return np.concatenate(out)
