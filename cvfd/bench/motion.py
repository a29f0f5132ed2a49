"""Motion plans from dense TCP pose sequences: what the baselines execute.

A baseline gives, for each stretch between gripper actions, a sequence of TCP poses
(base frame) to pass through; :func:`plan_pose_sequences` follows each sequence with
ScLERP-RMRC from pose to pose (the same inverse kinematics cvfd uses), time-scales the
result with the same ruckig time-scaling and 1 kHz check, and returns a
:class:`~cvfd.planning.planner.MotionPlan` that :func:`~cvfd.planning.execute.execute_motion`
runs like cvfd's own. The joint paths follow no single screw (``on_screw=False``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from cvfd.errors import PlanningError
from cvfd.planning.check import check_trajectory
from cvfd.planning.path import JointPath
from cvfd.planning.planner import MotionPlan, PlannedStep
from cvfd.planning.robot_model import PandaModel
from cvfd.planning.sclerp_rmrc import RmrcConfig, ScrewFollower
from cvfd.planning.timescale import TimeScalingConfig, time_scale
from cvfd.skill.gripper_events import GripperAction


@dataclass(frozen=True)
class PoseStretch:
    """TCP poses to pass through in order (the first is where the stretch starts), the
    object the stretch is about, and the gripper action once the arm rests at its end."""

    poses: tuple[pin.SE3, ...]
    object_name: str
    action: GripperAction | None = None
    gripper_width_m: float | None = None


def plan_pose_sequences(
    model: PandaModel,
    q_start: np.ndarray,
    stretches: list[PoseStretch],
    rmrc: RmrcConfig = RmrcConfig(),
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    label: str = "baseline",
) -> MotionPlan:
    """Follow every stretch from joint angles ``q_start`` (7,) rad: from the robot's
    current TCP pose to the stretch's first pose, then pose to pose. Raises
    :class:`PlanningError` if a pose cannot be reached or a limit is broken."""
    t0 = time.perf_counter()
    follower = ScrewFollower(model, rmrc)
    q = np.asarray(q_start, dtype=float)
    T_from = model.fk(q)
    steps = []
    for n, stretch in enumerate(stretches):
        if not stretch.poses:
            raise PlanningError(f"{label}: stretch {n} has no poses")
        qs = [q[None]]
        for k, T_to in enumerate(stretch.poses):
            path = follower.follow(q, T_from, T_to, label=f"{label} {n}.{k}")
            qs.append(path.q[1:])
            q, T_from = path.q[-1], T_to
        q_all = np.concatenate(qs)
        if len(q_all) < 2:
            q_all = np.vstack([q_all, q_all])
        # The path parameter by cumulative joint travel: ruckig on s sees a smooth path.
        travel = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(q_all, axis=0), axis=1))]
        keep = np.r_[True, np.diff(travel) > 1e-12]
        q_all, travel = q_all[keep], travel[keep]
        if len(q_all) < 2:
            q_all, travel = np.vstack([q_all, q_all]), np.array([0.0, 1.0])
        s = travel / travel[-1] if travel[-1] > 0 else np.linspace(0.0, 1.0, len(q_all))
        joint_path = JointPath(
            s=s,
            q=q_all,
            T_base_start=model.fk(q_all[0]),
            T_base_end=model.fk(q_all[-1]),
            label=f"{label} {n} ({stretch.object_name})",
            on_screw=False,
        )
        steps.append(PlannedStep(joint_path, True, stretch.object_name, stretch.action, stretch.gripper_width_m))
    trajectory = time_scale([st.path for st in steps], model.limits, time_scaling)
    report = check_trajectory(trajectory, model.limits)
    report.raise_if_violated()
    return MotionPlan(tuple(steps), trajectory, report, time.perf_counter() - t0)
