"""From one demonstration to a skill, and from a skill to a plan for a new task instance.

``learn_skill`` segments the demonstration into constant screws (gripper events are
forced key poses), finds the phases of the key poses in the task objects' regions of
interest, and stores each phase's key poses in its object's frame. ``transfer`` places
them on the new object poses: ``T'_w_tcp = T'_w_obj T_obj_tcp``, object by object.
Gripper events ride on the key pose where they happened. ``tilt_grasp`` holds the
same objects along the same paths with the hand tilted about its closing axis.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import Enum

import numpy as np
import pinocchio as pin

from cvfd.errors import TransferError
from cvfd.screw.se3 import pose_to_json
from cvfd.skill.demonstration import Demonstration, TaskInstance, TaskKind
from cvfd.skill.gripper_events import GripperAction, GripperEvent, GripperEventConfig, detect_gripper_events
from cvfd.skill.roi import RoiConfig, assign_phases, roi_radii
from cvfd.skill.segmentation import Segmentation, SegmentationConfig, segment_poses


@dataclass(frozen=True)
class SkillConfig:
    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    roi: RoiConfig = field(default_factory=RoiConfig)
    gripper: GripperEventConfig = field(default_factory=GripperEventConfig)


@dataclass(frozen=True)
class TaughtKeyPose:
    """A key pose inside an object's ROI, in that object's frame.

    ``action`` is done on arrival (grasp or release); ``gripper_width_m`` is the width
    the demonstration settled at after it."""

    sample_index: int
    T_obj_tcp: pin.SE3
    action: GripperAction | None = None
    gripper_width_m: float | None = None


@dataclass(frozen=True)
class ObjectPhase:
    object_name: str
    radius_m: float
    key_poses: tuple[TaughtKeyPose, ...]


@dataclass(frozen=True)
class Skill:
    """What one demonstration teaches: the constrained motion around each object."""

    kind: TaskKind
    phases: tuple[ObjectPhase, ...]
    segmentation: Segmentation
    events: tuple[GripperEvent, ...]

    @property
    def object_names(self) -> list[str]:
        return [p.object_name for p in self.phases]


@dataclass(frozen=True)
class PlanWaypoint:
    """A key pose of the transferred plan, robot base frame.

    ``enters_phase``: the motion arriving here is free space (the first key pose of
    an object's phase); otherwise it is a constrained screw of the demonstration.
    ``roi_centre_m`` (3,) base frame, m, and ``roi_radius_m`` (m): on a phase's first
    key pose, the object's region of interest the phase lies in (None, 0: not known)."""

    T_base_tcp: pin.SE3
    object_name: str
    sample_index: int
    enters_phase: bool
    action: GripperAction | None = None
    gripper_width_m: float | None = None
    roi_centre_m: np.ndarray | None = None
    roi_radius_m: float = 0.0


@dataclass(frozen=True)
class TaskPlan:
    kind: TaskKind
    waypoints: tuple[PlanWaypoint, ...]

    def to_json(self) -> dict:
        return {
            "kind": self.kind.value,
            "waypoints": [
                {
                    "object": w.object_name,
                    "sample_index": w.sample_index,
                    "enters_phase": w.enters_phase,
                    "pose": pose_to_json(w.T_base_tcp),
                    "action": None if w.action is None else w.action.value,
                    "gripper_width_m": w.gripper_width_m,
                }
                for w in self.waypoints
            ],
        }


class TaskPart(str, Enum):
    """Which waypoints of a task plan: all, up to and including the first grasp, or after it."""

    WHOLE = "whole"
    PICK = "pick"
    PLACE = "place"


def task_part(plan: TaskPlan, part: TaskPart) -> TaskPlan:
    """``plan`` cut at its first grasp: its waypoints up to and including that grasp
    (:attr:`TaskPart.PICK`), those after it (:attr:`TaskPart.PLACE`: the hand holds what
    it grasped), or all of them. Raises TransferError where a part is asked of a plan
    without a grasp, or where nothing follows it."""
    if part is TaskPart.WHOLE:
        return plan
    k = next((i for i, w in enumerate(plan.waypoints) if w.action is GripperAction.GRASP), None)
    if k is None or k == len(plan.waypoints) - 1:
        raise TransferError(f"the task plan has no grasp with motion after it: it has no {part.value} part")
    waypoints = plan.waypoints[: k + 1] if part is TaskPart.PICK else plan.waypoints[k + 1 :]
    return replace(plan, waypoints=waypoints)


def learn_skill(demo: Demonstration, config: SkillConfig = SkillConfig()) -> Skill:
    """Segment ``demo`` and tie its key poses to the task objects.

    Raises
    ------
    TransferError
        No key pose lies in any object's ROI, or a gripper event happened outside
        every ROI (the objects' poses do not belong to this demonstration, or the ROI
        radius is too small).
    """
    if not demo.task.objects:
        raise TransferError(
            "the demonstration has no task objects, so its key poses cannot be tied to any; "
            "import it with --objects (the object poses it was shown on)"
        )
    events = detect_gripper_events(demo.gripper_width, config.gripper) if demo.gripper_width is not None else []
    seg = segment_poses(demo.T_base_tcp, config.segmentation, forced=[e.index for e in events])
    keys = list(seg.poses)
    objects = demo.task.objects
    radii = roi_radii(keys, objects, config.roi)
    phases = assign_phases(keys, objects, radii)
    if not phases:
        raise TransferError(
            "no key pose of the demonstration lies within the region of interest of any object "
            f"({', '.join(f'{n}: {r:.2f} m' for n, r in radii.items())}); check the object poses"
        )
    event_at = {e.index: e for e in events}
    in_phase = {seg.indices[m] for p in phases for m in p.members}
    for e in events:
        if e.index not in in_phase:
            d = {
                n: float(np.linalg.norm(seg.poses[seg.indices.index(e.index)].translation - T.translation))
                for n, T in objects.items()
            }
            raise TransferError(
                f"the {e.action.value} at sample {e.index} (t = {demo.t[e.index]:.2f} s) is outside every "
                f"object's region of interest (distances: {', '.join(f'{n} {v:.2f} m' for n, v in d.items())}); "
                "check the object poses or increase the ROI radius"
            )
    object_phases = []
    for p in phases:
        T_base_obj_inv = objects[p.object_name].inverse()
        kps = []
        for m in p.members:
            idx = seg.indices[m]
            ev = event_at.get(idx)
            kps.append(
                TaughtKeyPose(
                    sample_index=idx,
                    T_obj_tcp=T_base_obj_inv * seg.poses[m],
                    action=None if ev is None else ev.action,
                    gripper_width_m=None if ev is None else ev.width_m,
                )
            )
        object_phases.append(ObjectPhase(p.object_name, p.radius_m, tuple(kps)))
    return Skill(kind=demo.kind, phases=tuple(object_phases), segmentation=seg, events=tuple(events))


def transfer(skill: Skill, task: TaskInstance) -> TaskPlan:
    """Key poses of ``skill`` placed on the objects of the new task instance.

    Raises
    ------
    TransferError
        The new task instance lacks an object the skill needs.
    """
    missing = [n for n in skill.object_names if n not in task.objects]
    if missing:
        raise TransferError(
            f"the new task instance has no pose for {missing}; the skill needs {skill.object_names}, got {task.names}"
        )
    waypoints = []
    for phase in skill.phases:
        T_base_obj = task.objects[phase.object_name]
        for n, kp in enumerate(phase.key_poses):
            waypoints.append(
                PlanWaypoint(
                    T_base_tcp=T_base_obj * kp.T_obj_tcp,
                    object_name=phase.object_name,
                    sample_index=kp.sample_index,
                    enters_phase=(n == 0),
                    action=kp.action,
                    gripper_width_m=kp.gripper_width_m,
                    roi_centre_m=T_base_obj.translation.copy() if n == 0 else None,
                    roi_radius_m=phase.radius_m if n == 0 else 0.0,
                )
            )
    return TaskPlan(kind=skill.kind, waypoints=tuple(waypoints))


def tilt_grasp(skill: Skill, angle_rad: float) -> Skill:
    """``skill`` with the hand tilted by ``angle_rad`` (rad) about its closing axis (the
    TCP's y axis, through the TCP) at every key pose: ``T_obj_tcp' = T_obj_tcp R_y(angle)``.

    Parallel fingers hold a round pod or stem at any tilt in the plane of their pads, so
    the tilted skill moves every object along the same path as the demonstration: the
    TCP point's path is unchanged, a held object's pose ``T_base_tcp' T_tcp'_obj`` too (it
    is grasped tilted by ``-angle`` in the hand), and the screws keep their axes. Only
    the hand's body and the arm's joints differ: where the demonstrated attitude brings
    the hand onto a neighbouring collar, or a wrist joint to its limit, a tilted one may
    not. The pivot is the TCP, between the pads, so what the demonstration held there
    stays between them.
    """
    R_tcp_tilted = pin.SE3(pin.utils.rotate("y", float(angle_rad)), np.zeros(3))
    phases = tuple(
        replace(p, key_poses=tuple(replace(k, T_obj_tcp=k.T_obj_tcp * R_tcp_tilted) for k in p.key_poses))
        for p in skill.phases
    )
    return replace(skill, phases=phases)
