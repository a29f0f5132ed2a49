"""Where a skill takes what the hand holds at an object: the held point's path along
the demonstrated screws, in the object's frame.

At a slot the hand grips a plant's stem at the mouth and pulls it out (harvest), or
lets go of a pod it has pushed in (transplant). The point held at the slot's origin
(the mouth's centre) at that gripper event must travel along the slot axis while the
pod below it is still in the collar, or the pod scrapes the collar and the stem bends.
The skill stores its key poses in the slot frame (``T_slot_tcp``) and the screws
between them do not change when transferred, turned about the axis or tilted about the
hand's closing axis, so how far out the held point stays on the axis is a property of
the demonstration alone: checked against each tube's collar before planning.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from cvfd.errors import PlanningError
from cvfd.skill.demonstration import TaskKind
from cvfd.skill.gripper_events import GripperAction
from cvfd.skill.skill import Skill

#: Points per screw where the held point is evaluated (a pull is a few cm long).
SAMPLES_PER_SCREW = 40


def held_point_path(skill: Skill, object_name: str = "slot") -> tuple[np.ndarray, GripperAction | None]:
    """The path of the point held at ``object_name``'s origin, in that object's frame.

    Returns ((N, 3) positions in m, from the gripper event at the object outwards:
    after a grasp along the screws that follow it, before a release along those that
    lead to it, in reverse; the action) or (empty (0, 3), None) when the skill has no
    gripper event at the object. Only the object's own phase: the free move out of it
    is not a demonstrated screw."""
    phase = next((p for p in skill.phases if p.object_name == object_name), None)
    if phase is None:
        return np.zeros((0, 3)), None
    keys = list(phase.key_poses)
    at = next((k for k, kp in enumerate(keys) if kp.action is not None), None)
    if at is None:
        return np.zeros((0, 3)), None
    action = keys[at].action
    held_tcp = keys[at].T_obj_tcp.actInv(np.zeros(3))  # the object's origin in the TCP frame
    chain = keys[at:] if action is GripperAction.GRASP else keys[at::-1]
    points = [keys[at].T_obj_tcp.act(held_tcp)]
    for a, b in zip(chain[:-1], chain[1:]):
        twist = pin.log6(a.T_obj_tcp.actInv(b.T_obj_tcp))
        for s in np.linspace(0.0, 1.0, SAMPLES_PER_SCREW)[1:]:
            points.append((a.T_obj_tcp * pin.exp6(twist * s)).act(held_tcp))
    return np.asarray(points), action


def straight_out_m(skill: Skill, tolerance_m: float, object_name: str = "slot") -> float:
    """How far out of the object's mouth (m, along -z of its frame) the held point of
    :func:`held_point_path` stays within ``tolerance_m`` of the object's z axis before
    it first leaves it or the demonstrated screws end; ``inf`` where the skill holds
    nothing at the object."""
    path, action = held_point_path(skill, object_name)
    if action is None:
        return float("inf")
    off = np.hypot(path[:, 0], path[:, 1]) > tolerance_m
    reach = path[: int(np.argmax(off))] if off.any() else path
    return float(max(0.0, -np.min(reach[:, 2]))) if len(reach) else 0.0


def check_straight_in_collar(skill: Skill, collar_length_m: float, tolerance_m: float) -> None:
    """Refuse (PlanningError) a skill whose held point (:mod:`cvfd.skill.held_path`)
    leaves the slot axis by more than ``tolerance_m`` (m), or whose screws at the slot
    end, while it is less than ``collar_length_m`` (m) out of the mouth: the pod below it
    would still be in the collar. Turns and tilts do not change that: no candidate is
    tried."""
    reach_m = straight_out_m(skill, tolerance_m)
    if reach_m >= collar_length_m:
        return
    what = "pull out of" if skill.kind is TaskKind.HARVEST else "push into"
    raise PlanningError(
        f"the demonstrated {what} the slot stays within {tolerance_m * 1e3:.0f} mm of its axis only "
        f"{reach_m * 1e3:.0f} mm out of the mouth, less than this tube's {collar_length_m * 1e3:.0f} mm "
        f"collar: the pod would scrape it. Teach the task again with a straight {what.split()[0]} past "
        "the collar, or on a slot of this tube"
    )
