"""Free-space moves of the arm between tasks: back out of the panel, go to the ready pose.

The ready configuration (:data:`~cvfd.planning.robot_model.Q_READY`) is where every
task starts and ends. The way there: first back out along the hand's own approach
axis (a joint-space line next to the tubes would swing the fingers into them), then
one constant screw to the ready pose's TCP pose, then the last small joint-space move
onto the ready configuration (the screw ends at the right pose, not necessarily at the
same joint angles). Where the screw would run into a joint limit, the joint-space move
takes over from where the retreat ended. With a model of the cell, the screw and the
joint-space move are checked against it (a screw's helix can swing the hand back into
the panel): where the screw is not clear the joint-space line is tried, and where
neither is, no way is planned. The retreat is not checked: it leaves the way the hand
came in, and starts inside the margin of what the hand was working at; the moves after
it may start there too, and must leave it (:func:`~cvfd.planning.cell_model.path_contact`
``leaving``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from cvfd.errors import PlanningError
from cvfd.hal.protocols import Robot
from cvfd.hal.types import JointTrajectory
from cvfd.planning.cell_model import CellModel, path_contact
from cvfd.planning.planner import plan_joint_move
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.planning.sclerp_rmrc import RmrcConfig, ScrewFollower
from cvfd.planning.timescale import TimeScalingConfig, time_scale


@dataclass(frozen=True)
class ReadyMoveConfig:
    """``retreat_m``: how far the hand backs out along its approach axis first (m);
    ``at_ready_rad``: closer than this to the ready configuration on every joint, the arm
    is already there (rad)."""

    retreat_m: float = 0.15
    at_ready_rad: float = 1e-3


def plan_to_ready(
    model: PandaModel,
    q: np.ndarray,
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    planning: RmrcConfig = RmrcConfig(),
    config: ReadyMoveConfig = ReadyMoveConfig(),
    q_ready: np.ndarray = Q_READY,
    cell: CellModel | None = None,
) -> list[JointTrajectory]:
    """The 1 kHz command streams from joint angles ``q`` (7,) rad to ``q_ready``:
    empty if the arm is there already. ``cell``: what the way must keep clear of (see
    the module docstring). Raises :class:`PlanningError` if no way is found."""
    q = np.asarray(q, dtype=float)
    if np.max(np.abs(q - q_ready)) < config.at_ready_rad:
        return []
    follower = ScrewFollower(model, planning)
    T_now = model.fk(q)
    paths = []
    try:
        T_back = T_now * pin.SE3(np.eye(3), np.array([0.0, 0.0, -config.retreat_m]))
        paths.append(follower.follow(q, T_now, T_back, label="retreat"))
        q, T_now = paths[-1].q[-1], T_back
    except PlanningError:
        pass  # cannot back out further (e.g. at a view pose, already clear): go straight
    try:
        screw = follower.follow(q, T_now, model.fk(q_ready), label="to ready")
        if cell is None or path_contact(cell, screw.q, leaving=True) is None:
            paths.append(screw)
    except PlanningError:
        # The screw runs into a joint limit (e.g. from a view pose, with the wrist far
        # turned): the rest of the way in joint space, already clear of the panel.
        pass
    q_end = paths[-1].q[-1] if paths else q
    if (
        np.max(np.abs(q_end - q_ready)) >= config.at_ready_rad
        and cell is not None
        and path_contact(cell, np.stack([q_end, q_ready]), leaving=True) is not None
    ):
        # Neither straight way is clear from here: first a straight move away, then in
        # joint space.
        paths.append(_escape(follower, cell, q_end, model.fk(q_end), q_ready))
        q_end = paths[-1].q[-1]
    streams = [JointTrajectory.from_trajectory(time_scale(paths, model.limits, time_scaling))] if paths else []
    if np.max(np.abs(q_end - q_ready)) >= config.at_ready_rad:
        streams.append(
            JointTrajectory.from_trajectory(plan_joint_move(model, q_end, q_ready, time_scaling, label="onto ready"))
        )
    return streams


#: The straight moves the way to the ready pose may start with when neither straight way
#: from where the hand is keeps clear of the cell, in order: further back along the
#: hand's axis, away from the panel (base -x), up (base z); (label, in the TCP frame,
#: translation m).
ESCAPES: tuple[tuple[str, bool, tuple[float, float, float]], ...] = (
    ("back 0.10 m", True, (0.0, 0.0, -0.10)),
    ("back 0.20 m", True, (0.0, 0.0, -0.20)),
    ("away 0.10 m", False, (-0.10, 0.0, 0.0)),
    ("away 0.20 m", False, (-0.20, 0.0, 0.0)),
    ("up 0.10 m", False, (0.0, 0.0, 0.10)),
    ("up 0.20 m", False, (0.0, 0.0, 0.20)),
    ("away and up 0.15 m", False, (-0.15, 0.0, 0.15)),
)


def _escape(follower: ScrewFollower, cell: CellModel, q: np.ndarray, T_now: pin.SE3, q_ready: np.ndarray):
    """A straight move of the TCP (:data:`ESCAPES`) after which the joint-space line to
    the ready pose is clear; PlanningError if none is."""
    why = []
    for label, in_tcp, shift in ESCAPES:
        move = pin.SE3(np.eye(3), np.array(shift))
        T_to = T_now * move if in_tcp else move * T_now
        try:
            path = follower.follow(q, T_now, T_to, label=label)
        except PlanningError as e:
            why.append(f"{label}: {type(e).__name__}")
            continue
        contact = path_contact(cell, path.q, leaving=True) or path_contact(
            cell, np.stack([path.q[-1], q_ready]), leaving=True
        )
        if contact is None:
            return path
        why.append(f"{label}: {contact}")
    raise PlanningError(
        "no clear way to the ready pose (cvfd's model of the cell): by the screw, the joint-space "
        "line, or after a straight move (" + "; ".join(why) + "); move the arm clear by hand"
    )


def move_to_ready(
    robot: Robot,
    model: PandaModel,
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    planning: RmrcConfig = RmrcConfig(),
    config: ReadyMoveConfig = ReadyMoveConfig(),
    cell: CellModel | None = None,
) -> float:
    """Plan and execute :func:`plan_to_ready` from where the robot is; returns the arm's
    motion time (s). Raises :class:`PlanningError`, or the robot's fault if it stopped."""
    executed = 0.0
    for stream in plan_to_ready(model, robot.state().q, time_scaling, planning, config, cell=cell):
        result = robot.execute(stream)
        executed += result.executed_s
        if not result.completed:
            if result.fault is not None:
                raise result.fault
            raise PlanningError("the move to the ready pose was stopped before it ended")
    return executed


def back_out(
    robot: Robot,
    model: PandaModel,
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    planning: RmrcConfig = RmrcConfig(),
    config: ReadyMoveConfig = ReadyMoveConfig(),
) -> float:
    """Back the hand out along its approach axis by ``config.retreat_m`` (the first leg
    of :func:`plan_to_ready`), if the arm can; returns the motion time (s), 0 if it
    cannot. Raises the robot's fault if it stopped."""
    q = robot.state().q
    T_now = model.fk(q)
    T_back = T_now * pin.SE3(np.eye(3), np.array([0.0, 0.0, -config.retreat_m]))
    try:
        path = ScrewFollower(model, planning).follow(q, T_now, T_back, label="back out")
    except PlanningError:
        return 0.0
    result = robot.execute(JointTrajectory.from_trajectory(time_scale([path], model.limits, time_scaling)))
    if not result.completed:
        if result.fault is not None:
            raise result.fault
        raise PlanningError("backing out was stopped before it ended")
    return result.executed_s
