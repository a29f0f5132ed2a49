"""A task in two parts: the pick (up to the grasp) and the place (after it), planned apart.

A transplant's pick does not depend on the slot: the arm can go for the pod while the
place is still being planned from the slot's estimate, and the grasp (a full stop, where
no blending crosses) waits for it. :func:`cvfd.skill.skill.task_part` cuts a transferred
plan there, :func:`joined` puts the two motion plans back into one, as if planned whole: the same
steps, the same time laws, the place starting ``join_dwell_periods`` control periods
after the pick ends, the whole checked at 1 kHz again; :func:`pick_of` cuts a motion plan
planned whole back to its pick.
"""

from __future__ import annotations

from dataclasses import replace

from cvfd.errors import PlanningError
from cvfd.planning.check import check_trajectory
from cvfd.planning.planner import MotionPlan
from cvfd.planning.robot_model import PandaModel
from cvfd.planning.timescale import TimeScalingConfig
from cvfd.planning.trajectory import Trajectory
from cvfd.skill.gripper_events import GripperAction


def joined(model: PandaModel, pick: MotionPlan, place: MotionPlan, time_scaling: TimeScalingConfig) -> MotionPlan:
    """One motion plan of ``pick`` (ending in its grasp) then ``place`` (planned from the
    pick's end): steps back to back, the place's segments ``time_scaling.join_dwell_periods``
    control periods after the pick's end, the turn of the place and the tilt of the pick,
    checked at 1 kHz against ``model``'s limits (raises TrajectoryLimitError otherwise)."""
    if pick.steps[-1].action is not GripperAction.GRASP:
        raise PlanningError("joined: the pick must end in its grasp")
    gap = float(abs(place.steps[0].path.q[0] - pick.q_end).max())
    if gap > time_scaling.join_tolerance_rad:
        raise PlanningError(f"joined: the place starts {gap:.2e} rad from where the pick ends")
    offset = pick.trajectory.duration + time_scaling.join_dwell_periods * time_scaling.control_period_s
    segments = pick.trajectory.segments + [
        replace(seg, start_time=seg.start_time + offset) for seg in place.trajectory.segments
    ]
    trajectory = Trajectory(segments)
    report = check_trajectory(trajectory, model.limits)
    report.raise_if_violated()
    return MotionPlan(
        pick.steps + place.steps,
        trajectory,
        report,
        pick.planning_time_s + place.planning_time_s,
        turn_rad=place.turn_rad,
        tilt_rad=pick.tilt_rad,
    )


def pick_of(model: PandaModel, whole: MotionPlan) -> MotionPlan:
    """``whole``'s pick: its steps and segments up to and including its first grasp (a
    full stop: the same as the pick planned on its own), checked at 1 kHz."""
    k = next((i for i, st in enumerate(whole.steps) if st.action is GripperAction.GRASP), None)
    if k is None:
        raise PlanningError("pick_of: the motion plan has no grasp")
    trajectory = Trajectory(whole.trajectory.segments[: k + 1])
    report = check_trajectory(trajectory, model.limits)
    report.raise_if_violated()
    return replace(whole, steps=whole.steps[: k + 1], trajectory=trajectory, report=report)
