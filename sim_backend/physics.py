"""The little physics the workcell needs, applied when the gripper grasps or lets go.

- A plant is one body: gripping its stem carries its foliage and its pod along.
- A pod let go (or lost from the fingers, :meth:`SimGripper.lose`) comes to rest in one
  of three ways, recorded as ``pod_checks[pod]["rest"]``:

  ``"seated"``
      its lower end in a slot's bore, its axis along the bore and its lower end within
      the bore's clearance (:class:`SeatingRule`): it slides down the inclined bore to
      its seat (the slot axis points down into the tube);
  ``"on_rim"``
      near that slot's mouth but not seated (its lower end within the bore's radius
      plus the pod's bottom half-diagonal of the slot axis and no more than a pod's
      height in front of the mouth plane, or inside it but off the clearance or the
      axis): it lodges on the collar's face, lower end on the mouth plane (z = 0 in the
      slot frame), axis along the slot's, its radial offset kept (but at least where
      its lower end bears on the face): its top sticks out of the mouth by about the
      pod's height;
  ``"fell"``
      anywhere else: it drops straight down, upright, onto what is below its centre:
      the collection tray's floor, the sapling tray's top or the table top (the
      conveyor's floor line is at the table's height). Nothing on the way is hit (a
      tube or a collar below it is not modelled).

- A plant let go above the collection tray's opening falls into the tray.

This is sim-only ground truth; the judge reads what happened from :class:`CellPhysics`
(a pod on the rim or fallen is not seated: the judge's "pod not fully inserted").
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from cvfd.cell.panel import SlotId
from sim_backend.objects import (
    POD_BOTTOM_WIDTH_M,
    POD_HEIGHT_M,
    POD_PROTRUSION_M,
    T_slot_pod_seated,
)
from sim_backend.robot import SimRobot
from sim_backend.gripper import SimGripper
from sim_backend.workcell import Workcell


@dataclass(frozen=True)
class SeatingRule:
    """When a released pod slides into its seat: its lower end at least
    ``min_insertion_m`` inside the mouth along the axis, its axis within
    ``max_axis_error_rad`` of the bore's, its lower end's centre within the clearance
    between the bore and the pod's lower end (less ``clearance_margin_m``)."""

    min_insertion_m: float = 0.010
    max_axis_error_rad: float = np.radians(8.0)
    clearance_margin_m: float = 0.0005


@dataclass
class CellPhysics:
    """Listens to the gripper; keeps the log the judge reads."""

    workcell: Workcell
    robot: SimRobot
    gripper: SimGripper
    rule: SeatingRule = field(default_factory=SeatingRule)
    seated: dict[str, SlotId] = field(default_factory=dict)  # pod name -> slot it slid into
    #: every grasp that held something: (t_s, names, T_base_hand when the fingers closed)
    grasped: list[tuple[float, tuple[str, ...], pin.SE3]] = field(default_factory=list)
    in_tray: set[str] = field(default_factory=set)  # plant stems that fell into the tray
    pod_checks: dict[str, dict] = field(default_factory=dict)  # pod -> measurements at release

    def __post_init__(self) -> None:
        self.gripper.grasp_listeners.append(self._on_grasp)
        self.gripper.release_listeners.append(self._on_release)

    # -- plants move as one body ------------------------------------------------------
    def _plant_parts(self, stem_name: str) -> list[str | None]:
        for sid, plant in self.workcell.plants.items():
            if plant.stem_name == stem_name:
                return [plant.foliage_name, self.workcell.pods_in_slots.get(sid)]
        return []

    def _on_grasp(self, names: tuple[str, ...]) -> None:
        T_base_hand = self.robot.T_base_hand()
        self.grasped.append((self.robot.clock.now_s, names, T_base_hand))
        T_hand_base = T_base_hand.inverse()
        world = self.workcell.world
        for name in names:
            if world.objects[name].kind != "stem":
                continue
            for part in self._plant_parts(name):
                if part and part in world.objects:
                    self.robot.attach(part, T_hand_base * world.objects[part].T_base_obj)

    def _on_release(self, names: tuple[str, ...]) -> None:
        world = self.workcell.world
        for name in names:
            kind = world.objects[name].kind
            if kind == "pod":
                self._settle_pod(name)
            elif kind == "stem":
                parts = [p for p in self._plant_parts(name) if p and p in world.objects]
                for part in parts:
                    self.robot.detach(part)
                self._drop_into_tray([name, *parts], name)

    # -- pods slide into their seat, lodge on the rim, or fall ----------------------------
    def _settle_pod(self, pod: str) -> None:
        """Where the released pod ``pod`` comes to rest (module doc); its measurements
        against the nearest slot and the outcome go to ``pod_checks[pod]``."""
        world = self.workcell.world
        T_base_pod = world.objects[pod].T_base_obj
        bottom = T_base_pod.act(np.array([0.0, 0.0, -POD_HEIGHT_M]))  # centre of the lower face
        best = None
        for sid in self.workcell.slot_ids():
            T_slot = self.workcell.slot_pose(sid)
            p = T_slot.actInv(bottom)
            if best is None or np.linalg.norm(p) < best[1]:
                best = (sid, float(np.linalg.norm(p)), T_slot, p)
        assert best is not None, "a panel spec has at least one tube of at least one slot"
        sid, _, T_slot, p_bottom = best
        tube = self.workcell.spec.tube_of(sid)
        axis_pod_in_slot = T_slot.rotation.T @ T_base_pod.rotation[:, 2]
        axis_error = float(np.arccos(np.clip(-axis_pod_in_slot[2], -1.0, 1.0)))
        half_diagonal = POD_BOTTOM_WIDTH_M / np.sqrt(2)
        r_bore = tube.slot_diameter_m / 2
        clearance = r_bore - half_diagonal - self.rule.clearance_margin_m
        radial = float(np.hypot(p_bottom[0], p_bottom[1]))
        insertion = float(p_bottom[2])
        check = {
            "slot": sid,
            "insertion_m": insertion,
            "axis_error_rad": axis_error,
            "radial_offset_m": radial,
            "clearance_m": clearance,
        }
        self.pod_checks[pod] = check
        self.seated.pop(pod, None)
        if (
            insertion >= self.rule.min_insertion_m
            and axis_error <= self.rule.max_axis_error_rad
            and radial <= clearance
        ):
            world.move(pod, T_slot * T_slot_pod_seated())
            self.seated[pod] = sid
            check["rest"] = "seated"
        elif radial <= r_bore + half_diagonal and insertion >= -POD_HEIGHT_M:
            # Some corner of its lower end is over the bore or its lip, close to the mouth:
            # it cannot pass the collar, it lodges there.
            T_rest = T_slot * self._T_slot_pod_on_rim(T_slot, p_bottom, r_bore - half_diagonal)
            world.move(pod, T_rest)
            check["rest"] = "on_rim"
        else:
            T_rest = self._fallen_pose(T_base_pod)
            world.move(pod, T_rest)
            check["rest"] = "fell"
        check["rest_position_m"] = [float(v) for v in world.objects[pod].T_base_obj.translation]

    @staticmethod
    def _T_slot_pod_on_rim(T_base_slot: pin.SE3, p_bottom: np.ndarray, least_radial_m: float) -> pin.SE3:
        """A pod lodged on the collar's face, slot frame: its lower face's centre on the
        mouth plane at the radial offset it had (``p_bottom``, slot frame), but at least
        ``least_radial_m`` from the axis (closer in, no corner would bear on the face: it
        would drop in); axis along the slot's, top out of the mouth (as seated, pulled
        out by its depth)."""
        radial = float(np.hypot(p_bottom[0], p_bottom[1]))
        if radial > 1e-9:
            direction = np.asarray(p_bottom[:2], dtype=float) / radial
        else:
            # Dead on the axis: it tips towards the lower lip (gravity across the mouth).
            down = T_base_slot.rotation.T @ np.array([0.0, 0.0, -1.0])
            norm = float(np.hypot(down[0], down[1]))
            direction = down[:2] / norm if norm > 1e-9 else np.array([1.0, 0.0])
        r = max(radial, least_radial_m)
        T_seated = T_slot_pod_seated()
        # The pod frame is its top: the lower face is POD_HEIGHT_M along -z_pod = +z_slot.
        top = np.array([r * direction[0], r * direction[1], -POD_HEIGHT_M])
        return pin.SE3(T_seated.rotation, top)

    def _fallen_pose(self, T_base_pod: pin.SE3) -> pin.SE3:
        """Upright (top up, its heading about the vertical kept) on whatever is below the
        pod's centre: the collection tray's floor, the sapling tray's top, or the table."""
        wc = self.workcell
        centre = T_base_pod.act(np.array([0.0, 0.0, -POD_HEIGHT_M / 2]))
        surface = wc.layout.table_top_z_m
        T_tray = wc.T_base_collection_tray
        ex, ey, depth = wc.layout.collection_tray_extents_m
        p = T_tray.actInv(centre)
        wall = wc.layout.collection_tray_wall_m
        inner = (ex / 2 - wall, ey / 2 - wall)
        if abs(p[0]) < inner[0] and abs(p[1]) < inner[1] and p[2] > -depth:
            surface = T_tray.translation[2] - depth + wall
        tray = wc.sapling_tray
        q = tray.T_base_tray.actInv(centre)
        tx, ty = tray.extents_xy_m
        if abs(q[0]) < tx / 2 and abs(q[1]) < ty / 2 and q[2] > -POD_PROTRUSION_M:
            surface = tray.T_base_tray.translation[2] - POD_PROTRUSION_M
        x_axis = T_base_pod.rotation[:, 0]
        heading = float(np.arctan2(x_axis[1], x_axis[0])) if np.hypot(x_axis[0], x_axis[1]) > 1e-6 else 0.0
        return pin.SE3(pin.utils.rotate("z", heading), np.array([centre[0], centre[1], surface + POD_HEIGHT_M]))

    # -- plants fall into the collection tray ----------------------------------------------
    def _drop_into_tray(self, parts: list[str], stem: str) -> None:
        world = self.workcell.world
        T_tray = self.workcell.T_base_collection_tray
        extents = np.asarray(self.workcell.layout.collection_tray_extents_m)
        p = T_tray.actInv(world.objects[stem].T_base_obj.translation)
        if abs(p[0]) < extents[0] / 2 and abs(p[1]) < extents[1] / 2 and p[2] > -extents[2]:
            floor = T_tray.translation[2] - extents[2]
            lowest = min(
                world.objects[n].mesh.copy().apply_transform(world.objects[n].T_base_obj.homogeneous).bounds[0][2]
                for n in parts
            )
            drop = pin.SE3(np.eye(3), np.array([0.0, 0.0, floor - lowest]))
            for n in parts:
                world.move(n, drop * world.objects[n].T_base_obj)
            self.in_tray.add(stem)
