"""The judge: success or failure of each executed task, from ground truth only.

cvfd never sees this. For a transplant the pod must end seated in the slot (it slides
into its seat only if it was let go in the bore, along the axis, deep enough: see
:mod:`sim_backend.physics`), and neither the hand nor the fingers may have touched
the tube or collar, nor the pod the slot's rim. For a harvest the plant must end in the
collection tray, taken by its stem, pulled out along the slot axis, without a
neighbour's foliage caught between the fingers. Each failure has a reason; the
paper's were: pod not fully inserted, fingertip hit the slot, neighbour plant pulled.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from cvfd.cell.panel import SlotId
from sim_backend.physics import CellPhysics
from sim_backend.robot import ExecutionRecord


class Failure(str, enum.Enum):
    ROBOT_FAULT = "the robot stopped on a fault"
    POD_NOT_PICKED = "pod not picked from the tray"
    POD_STILL_HELD = "pod still in the gripper"
    POD_NOT_INSERTED = "pod not fully inserted"
    POD_HIT_RIM = "pod hit the slot rim"
    FINGER_HIT_SLOT = "fingertip hit the slot"
    ARM_HIT_CELL = "arm or hand hit the cell"
    PLANT_NOT_TAKEN = "plant not taken"
    NOT_BY_STEM = "plant not taken by its stem"
    NOT_ALONG_AXIS = "plant not pulled along the slot axis"
    NOT_IN_TRAY = "plant not in the collection tray"
    NEIGHBOUR_CAUGHT = "neighbour plant caught between the fingers"


#: A leaf pinched beside the stem (m).
LEAF_THICKNESS_M = 0.002
#: Every how many 1 kHz samples the stem's pull-out is checked.
PULL_CHECK_STRIDE = 5


@dataclass(frozen=True)
class JudgeConfig:
    """``max_pull_deviation_m``: how far the stem may leave the slot axis while it is
    still in the collar (m): further off, the pod drags along the bore's wall (the bore
    leaves 11 mm around an 8 mm stem in a 30 mm slot)."""

    max_pull_deviation_m: float = 0.006


@dataclass(frozen=True)
class Verdict:
    success: bool
    failures: tuple[Failure, ...]
    details: dict = field(default_factory=dict)

    @property
    def reason(self) -> str:
        return "success" if self.success else "; ".join(f.value for f in self.failures)


def _contact_failures(records: list[ExecutionRecord], slot_prefix: str) -> list[Failure]:
    out = []
    for rec in records:
        for c in rec.contacts:
            out.append(
                Failure.FINGER_HIT_SLOT
                if "finger" in c.robot_part and ("collar" in c.world_object or "tube" in c.world_object)
                else Failure.ARM_HIT_CELL
            )
        if rec.fault is not None and not rec.contacts:
            out.append(Failure.ROBOT_FAULT)
    return out


def judge_transplant(
    physics: CellPhysics, slot_id: SlotId, pod: str, records: list[ExecutionRecord], config: JudgeConfig = JudgeConfig()
) -> Verdict:
    """Verdict on a transplant of ``pod`` into ``slot_id``; ``records``: the robot's
    executions during the task."""
    world = physics.workcell.world
    failures = _contact_failures(records, "")
    tube_names = {f"tube{slot_id[0]}", f"tube{slot_id[0]}/slot{slot_id[1]}/collar"}
    if any(h.held_object == pod and h.world_object in tube_names for r in records for h in r.held_contacts):
        failures.append(Failure.POD_HIT_RIM)
    details = dict(physics.pod_checks.get(pod, {}))
    if world.objects[pod].attached_to is not None:
        failures.append(Failure.POD_STILL_HELD)
    elif physics.seated.get(pod) != slot_id:
        picked = any(pod in names for _, names, _ in physics.grasped)
        failures.append(Failure.POD_NOT_INSERTED if picked else Failure.POD_NOT_PICKED)
    failures = list(dict.fromkeys(failures))
    return Verdict(not failures, tuple(failures), details)


def _caught_neighbours(physics: CellPhysics, T_base_hand: pin.SE3, own_stem: str, width_m: float) -> list[str]:
    """Foliage of other plants between the pads (closed to ``width_m``, plus a leaf's
    thickness) when the stem was gripped: pinched leaves that pull the neighbour along."""
    caught = []
    gap = width_m / 2 + LEAF_THICKNESS_M
    fingers = physics.robot.config.fingers
    (z_min, z_max), hx = fingers.pad_z_range_m, fingers.pad_half_x_m
    lo = np.array([-hx, -gap, z_min])
    hi = np.array([hx, gap, z_max])
    for plant in physics.workcell.plants.values():
        if plant.stem_name == own_stem:
            continue
        obj = physics.workcell.world.objects.get(plant.foliage_name)
        if obj is None:
            continue
        V = np.asarray(obj.mesh.vertices) @ obj.T_base_obj.rotation.T + obj.T_base_obj.translation
        V_hand = (V - T_base_hand.translation) @ T_base_hand.rotation
        if np.any(np.all((V_hand >= lo) & (V_hand <= hi), axis=1)):
            caught.append(plant.foliage_name)
    return caught


def judge_harvest(
    physics: CellPhysics, slot_id: SlotId, records: list[ExecutionRecord], config: JudgeConfig = JudgeConfig()
) -> Verdict:
    """Verdict on harvesting the plant of ``slot_id``; ``records``: the robot's
    executions during the task."""
    wc = physics.workcell
    plant = wc.plants.get(slot_id)
    failures = _contact_failures(records, "")
    details: dict = {}
    if plant is None:
        return Verdict(False, (Failure.PLANT_NOT_TAKEN,), details)
    t_start = records[0].t_start_s if records else 0.0
    grasps = [(names, T) for t, names, T in physics.grasped if t >= t_start - 1e-9]
    if not any(plant.stem_name in names for names, _ in grasps):
        failures.append(Failure.NOT_BY_STEM if grasps else Failure.PLANT_NOT_TAKEN)
    grasp_hand_pose = next((T for names, T in grasps if plant.stem_name in names), None)
    if grasp_hand_pose is not None:
        caught = _caught_neighbours(physics, grasp_hand_pose, plant.stem_name, wc.plant_shape.stem_diameter_m)
        if caught:
            failures.append(Failure.NEIGHBOUR_CAUGHT)
            details["caught"] = caught
        # The stem's root must travel along the slot axis while inside the collar.
        T_slot = wc.slot_pose(slot_id)
        T_hand_stem = grasp_hand_pose.inverse() * T_slot  # the stem's frame is the slot's when gripped
        deviation = _pull_deviation(physics, records, T_slot, T_hand_stem, wc.spec.tube_of(slot_id).collar_length_m)
        details["pull_deviation_m"] = deviation
        if deviation > config.max_pull_deviation_m:
            failures.append(Failure.NOT_ALONG_AXIS)
    if plant.stem_name not in physics.in_tray:
        failures.append(Failure.NOT_IN_TRAY)
    failures = list(dict.fromkeys(failures))
    return Verdict(not failures, tuple(failures), details)


def _pull_deviation(
    physics: CellPhysics,
    records: list[ExecutionRecord],
    T_base_slot: pin.SE3,
    T_hand_stem_at_grasp: pin.SE3,
    collar_length_m: float,
) -> float:
    """Largest distance (m) of the stem's origin (at the mouth when planted) from the
    slot axis while it is still within the collar, over the executions after the grasp;
    ``T_hand_stem_at_grasp``: the stem in the hand frame when the fingers closed."""
    robot = physics.robot
    worst = 0.0
    t_grasp = physics.grasped[-1][0] if physics.grasped else 0.0
    for rec in records:
        for k in range(0, len(rec.q), PULL_CHECK_STRIDE):
            if rec.t_start_s + k * 1e-3 < t_grasp - 1e-9:
                continue
            stem = (robot.hand_pose_at(rec.q[k]) * T_hand_stem_at_grasp).translation
            root = T_base_slot.actInv(stem)
            if root[2] < -collar_length_m:
                return worst  # out of the collar: from here on it may go anywhere
            worst = max(worst, float(np.hypot(root[0], root[1])))
    return worst
