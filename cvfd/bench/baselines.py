"""What a user could do instead of cvfd, planned through the same IK and time-scaling.

Every planner here has the signature of :data:`Planner`: the demonstration, the skill
cvfd learnt from it, the new task instance (object poses, base frame), the robot model,
the start joint angles, and the planning options; it returns a
:class:`~cvfd.planning.planner.MotionPlan` to execute.

- :func:`plan_cvfd`: cvfd itself (screw segmentation, ROI transfer, ScLERP-RMRC, ruckig).
- :func:`plan_replay`: the demonstrated joint trajectory as it was recorded, at its
  recorded timing (a :class:`Replay`, run by :func:`execute_replay`).
- :func:`plan_rigid`: the whole demonstration moved by ``g'_s g_s^-1`` of the slot (no
  segmentation, no regions of interest): right at the slot, wrong at the pod or tray
  unless they moved with it.
- :func:`cvfd.bench.dmp.plan_dmp`: Cartesian DMPs, one per stretch between
  gripper actions, with the transferred goals.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pinocchio as pin

from cvfd.errors import TransferError
from cvfd.bench.motion import PoseStretch, plan_pose_sequences
from cvfd.planning.cell_model import CellModel
from cvfd.hal.types import CONTROL_PERIOD_S, GraspResult, JointTrajectory
from cvfd.planning.execute import ExecutionReport, GripperSettings, gripper_action
from cvfd.planning.planner import MotionPlan, plan_joint_move, plan_task
from cvfd.planning.robot_model import PandaModel
from cvfd.planning.sclerp_rmrc import RmrcConfig
from cvfd.planning.timescale import TimeScalingConfig
from cvfd.skill.demonstration import Demonstration, TaskInstance
from cvfd.skill.gripper_events import GripperAction
from cvfd.skill.held_path import check_straight_in_collar
from cvfd.skill.skill import Skill


@dataclass(frozen=True)
class PlanningOptions:
    rmrc: RmrcConfig = RmrcConfig()
    time_scaling: TimeScalingConfig = TimeScalingConfig()
    cell: CellModel | None = None
    #: cvfd only: its check of the task's motion at the slot against the panel, of the
    #: pod's phase against the pods left in the tray, of a harvest's tray phase against
    #: the collection tray's walls, and the held pod's size (m).
    panel: CellModel | None = None
    tray: CellModel | None = None
    collection: CellModel | None = None
    pod_size_m: tuple[float, float] | None = None
    #: Baselines that follow the demonstrated TCP path keep a pose every this far (m, rad).
    pose_step_m: float = 0.005
    pose_step_rad: float = 0.05
    #: cvfd only: the task's turns about the slot axis it may try (rad; see plan_task).
    slot_turns_rad: tuple[float, ...] = (0.0,)
    #: cvfd only: the grasp tilts about the hand's closing axis it may try (rad; see plan_task).
    grasp_tilts_rad: tuple[float, ...] = (0.0,)
    #: cvfd only: other ways into a phase it may try (standoffs, m; None: never; see plan_task).
    other_ways_in: tuple[float, ...] | None = None
    #: cvfd only: the slot's collar (m) and how far off the axis the held point may be in
    #: it (m): the daemon's check of the demonstration on that tube (None: not checked).
    collar_length_m: float | None = None
    max_off_axis_in_collar_m: float = 0.004


Planner = Callable[[Demonstration, Skill, TaskInstance, PandaModel, np.ndarray, PlanningOptions], "MotionPlan | Replay"]


def plan_cvfd(demo, skill, task, model, q_start, options: PlanningOptions) -> MotionPlan:
    if options.collar_length_m is not None:
        check_straight_in_collar(skill, options.collar_length_m, options.max_off_axis_in_collar_m)
    return plan_task(
        model,
        q_start,
        skill,
        task.objects,
        options.rmrc,
        options.time_scaling,
        cell=options.cell,
        panel=options.panel,
        turns_rad=options.slot_turns_rad,
        tilts_rad=options.grasp_tilts_rad,
        tray=options.tray,
        pod_size_m=options.pod_size_m,
        collection=options.collection,
        other_ways_in=options.other_ways_in,
    )


def _stretches(skill: Skill, n_samples: int) -> list[tuple[int, int, GripperAction | None, float | None, str]]:
    """(first, last sample, action at the end, width, object) of each stretch between
    gripper events, from the skill's events and its phases' key poses."""
    by_index = {kp.sample_index: (kp, ph.object_name) for ph in skill.phases for kp in ph.key_poses}
    out: list[tuple[int, int, GripperAction | None, float | None, str]] = []
    first = 0
    for e in skill.events:
        kp, obj = by_index.get(e.index, (None, skill.phases[0].object_name))
        out.append((first, e.index, e.action, kp.gripper_width_m if kp else None, obj))
        first = e.index
    out.append((first, n_samples - 1, None, None, skill.phases[-1].object_name))
    return [s for s in out if s[1] > s[0]]


@dataclass(frozen=True)
class Replay:
    """The replay baseline's "plan": 1 kHz command streams, each followed by the gripper
    action the farmer did there (``None``: no action)."""

    streams: tuple[tuple[JointTrajectory, GripperAction | None, float | None], ...]
    planning_time_s: float = 0.0

    @property
    def duration_s(self) -> float:
        return float(sum(st.times[-1] for st, _, _ in self.streams))


def plan_replay(demo, skill, task, model, q_start, options: PlanningOptions) -> Replay:
    """The recorded joints at their recorded timing (slowed uniformly just enough to
    keep within the limits, if the resampling needs it), stretch by stretch (gripper
    actions where the farmer did them), after a joint-space move from ``q_start`` to
    where the recording starts. ``task`` is ignored: that is the point of the baseline."""
    from scipy.interpolate import CubicSpline

    if demo.q is None:
        raise TransferError("replay needs the demonstration's joint angles (a pose-only recording has none)")
    t0 = time.perf_counter()
    q = np.asarray(demo.q, dtype=float)
    streams: list[tuple[JointTrajectory, GripperAction | None, float | None]] = []
    if np.max(np.abs(q[0] - q_start)) > 1e-6:
        move = plan_joint_move(model, q_start, q[0], options.time_scaling, label="replay: to the recording's start")
        streams.append((JointTrajectory.from_trajectory(move), None, None))
    spline = CubicSpline(demo.t, q, axis=0)
    slow = _slow_down(
        spline,
        demo.t,
        model.limits.scaled(
            options.time_scaling.speed_factor, options.time_scaling.speed_factor, options.time_scaling.speed_factor
        ),
    )
    for first, last, action, width, _ in _stretches(skill, len(q)):
        n = int(round((demo.t[last] - demo.t[first]) * slow / CONTROL_PERIOD_S))
        times = demo.t[first] + np.arange(n + 1) * CONTROL_PERIOD_S / slow
        streams.append(
            (
                JointTrajectory(times=(times - times[0]) * slow, q=spline(times), dq=spline(times, 1) / slow),
                action,
                width,
            )
        )
    return Replay(tuple(streams), time.perf_counter() - t0)


def _slow_down(spline, t: np.ndarray, limits, margin: float = 0.95) -> float:
    """The factor (>= 1) the recording's timing is stretched by so that its 1 kHz
    resampling keeps within ``margin`` of the limits: the farmer's recording is, but the
    100 Hz demonstration file re-interpolated can overshoot an acceleration a little."""
    times = np.arange(t[0], t[-1], CONTROL_PERIOD_S)
    ratio = max(
        np.max(np.abs(spline(times, 1)) / limits.dq_max),
        np.sqrt(np.max(np.abs(spline(times, 2)) / limits.ddq_max)),
        np.cbrt(np.max(np.abs(np.diff(spline(times, 2), axis=0)) / CONTROL_PERIOD_S / limits.dddq_max)),
    )
    return max(1.0, float(ratio) / margin)


def execute_replay(replay: Replay, robot, gripper, settings: GripperSettings = GripperSettings()) -> ExecutionReport:
    """Run a :class:`Replay` like :func:`cvfd.planning.execute.execute_motion` runs a plan."""
    executed = 0.0
    grasps: list[GraspResult] = []
    for k, (stream, action, width) in enumerate(replay.streams):
        result = robot.execute(stream)
        executed += result.executed_s
        if not result.completed:
            return ExecutionReport(False, k, executed, result.fault, tuple(grasps))
        fault = gripper_action(gripper, action, width, settings, grasps, f"after replayed stretch {k}")
        if fault is not None:
            return ExecutionReport(False, k + 1, executed, fault, tuple(grasps))
    return ExecutionReport(True, len(replay.streams), executed, None, tuple(grasps))


def _subsample(poses: list[pin.SE3], step_m: float, step_rad: float) -> list[pin.SE3]:
    kept = [poses[0]]
    for T in poses[1:]:
        d = kept[-1].inverse() * T
        if np.linalg.norm(d.translation) >= step_m or np.linalg.norm(pin.log3(d.rotation)) >= step_rad:
            kept.append(T)
    if kept[-1] is not poses[-1]:
        kept.append(poses[-1])
    return kept


def plan_rigid(demo, skill, task, model, q_start, options: PlanningOptions) -> MotionPlan:
    """Every demonstrated TCP pose moved by ``g'_s g_s^-1``: the new slot pose times the
    inverse of the demonstrated one."""
    if "slot" not in demo.task.objects or "slot" not in task.objects:
        raise TransferError("rigid transfer moves the demonstration with the slot: both task instances need a 'slot'")
    G = task.objects["slot"] * demo.task.objects["slot"].inverse()
    stretches = []
    for first, last, action, width, obj in _stretches(skill, demo.n_samples):
        poses = [G * T for T in demo.T_base_tcp[first : last + 1]]
        stretches.append(
            PoseStretch(tuple(_subsample(poses, options.pose_step_m, options.pose_step_rad)), obj, action, width)
        )
    return plan_pose_sequences(model, q_start, stretches, options.rmrc, options.time_scaling, label="rigid")


def planners() -> dict[str, Planner]:
    """Every method the benchmark can run, cvfd first."""
    out: dict[str, Planner] = {"cvfd": plan_cvfd, "replay": plan_replay, "rigid": plan_rigid}
    try:
        from cvfd.bench.dmp import plan_dmp
    except ImportError:  # the DMP baseline needs movement_primitives
        return out

    def dmp(demo, skill, task, model, q_start, options: PlanningOptions) -> MotionPlan:
        return plan_dmp(demo, skill, task, model, q_start, options.rmrc, options.time_scaling)

    out["dmp"] = dmp
    return out
