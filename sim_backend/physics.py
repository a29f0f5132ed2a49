"""The little physics the workcell needs, applied when the gripper grasps or lets go.

- A plant is one body: gripping its stem carries its foliage and its pod along.
- A pod let go with its lower end in a slot's bore, its axis along the bore and its
  lower end within the bore's clearance, slides down the inclined bore to its seat
  (the slot axis points down into the tube); anywhere else it stays where it was let go.
- A plant let go above the collection tray's opening falls into the tray.

This is sim-only ground truth; the judge reads what happened from :class:`CellPhysics`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from cvfd.panel import SlotId
from sim_backend.objects import POD_BOTTOM_WIDTH_M, POD_HEIGHT_M, T_slot_pod_seated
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
    def _plant_parts(self, stem_name: str) -> list[str]:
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

    # -- pods slide into their seat ------------------------------------------------------
    def _settle_pod(self, pod: str) -> None:
        world = self.workcell.world
        T_base_pod = world.objects[pod].T_base_obj
        bottom = T_base_pod.act(np.array([0.0, 0.0, -POD_HEIGHT_M]))
        best = None
        for sid in self.workcell.slot_ids():
            T_slot = self.workcell.slot_pose(sid)
            p = T_slot.actInv(bottom)
            if best is None or np.linalg.norm(p) < best[1]:
                best = (sid, float(np.linalg.norm(p)), T_slot, p)
        sid, _, T_slot, p_bottom = best
        tube = self.workcell.spec.tube_of(sid)
        axis_pod_in_slot = T_slot.rotation.T @ T_base_pod.rotation[:, 2]
        axis_error = float(np.arccos(np.clip(-axis_pod_in_slot[2], -1.0, 1.0)))
        clearance = tube.slot_diameter_m / 2 - POD_BOTTOM_WIDTH_M / np.sqrt(2) - self.rule.clearance_margin_m
        radial = float(np.hypot(p_bottom[0], p_bottom[1]))
        check = {"slot": sid, "insertion_m": float(p_bottom[2]), "axis_error_rad": axis_error,
                 "radial_offset_m": radial, "clearance_m": clearance}
        self.pod_checks[pod] = check
        if p_bottom[2] >= self.rule.min_insertion_m and axis_error <= self.rule.max_axis_error_rad and radial <= clearance:
            world.move(pod, T_slot * T_slot_pod_seated())
            self.seated[pod] = sid

    # -- plants fall into the collection tray ----------------------------------------------
    def _drop_into_tray(self, parts: list[str], stem: str) -> None:
        world = self.workcell.world
        T_tray = self.workcell.T_base_collection_tray
        extents = np.asarray(self.workcell.layout.collection_tray_extents_m)
        p = T_tray.actInv(world.objects[stem].T_base_obj.translation)
        if abs(p[0]) < extents[0] / 2 and abs(p[1]) < extents[1] / 2 and p[2] > -extents[2]:
            floor = T_tray.translation[2] - extents[2]
            lowest = min(world.objects[n].mesh.copy().apply_transform(world.objects[n].T_base_obj.homogeneous).bounds[0][2]
                         for n in parts)
            drop = pin.SE3(np.eye(3), np.array([0.0, 0.0, floor - lowest]))
            for n in parts:
                world.move(n, drop * world.objects[n].T_base_obj)
            self.in_tray.add(stem)
