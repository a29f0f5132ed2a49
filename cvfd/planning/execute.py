"""Executing a motion plan on the HAL: arm streams, then gripper actions between them.

The plan's segments run back to back from rest to rest; the arm runs every group of
segments up to the next gripper action as one 1 kHz command stream, the gripper acts
while the arm rests. A fault of the arm or a grasp that holds nothing ends the
execution right there (nothing more moves) and is reported with its typed error; it is
never reported as success.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cvfd.errors import ConfigError, CvfdError, GripperError, PlanningError
from cvfd.hal.protocols import Gripper, Robot
from cvfd.hal.types import CONTROL_PERIOD_S, GraspResult, JointTrajectory
from cvfd.planning.planner import MotionPlan, PlannedStep
from cvfd.skill.gripper_events import GripperAction


#: The Franka Hand's fastest finger speed (m/s, change of width) and largest grasp force (N).
MAX_FINGER_SPEED_M_S = 0.1
MAX_GRASP_FORCE_N = 70.0
#: A hand within this of a width is at it (m).
WIDTH_TOLERANCE_M = 1e-4


@dataclass(frozen=True)
class GripperSettings:
    """How cvfd uses the hand: speeds (m/s), grasp force (N), grasp tolerances (m)."""

    grasp_speed_m_s: float = 0.05
    grasp_force_n: float = 20.0
    epsilon_inner_m: float = 0.004
    epsilon_outer_m: float = 0.004
    open_speed_m_s: float = 0.1
    #: > 0: a release opens only this much wider than the object held (m), not as wide
    #: as the demonstration did; 0: as demonstrated.
    release_clearance_m: float = 0.02
    #: The opening the fingers approach an object with (m): a hand open wider is narrowed
    #: to it before a motion that grasps, so that the fingers are where cvfd's collision
    #: model has them (:class:`~cvfd.planning.robot_model.PandaModel`'s ``finger_width_m``).
    approach_width_m: float = 0.04
    #: > 0: where the arm moves on after a release, the release opens at rest only this
    #: much wider than the object held (m, enough for the fingers to leave it) and the
    #: rest of ``release_clearance_m`` while the arm moves; 0: all of it at rest.
    let_go_m: float = 0.006
    #: > 0: while the arm makes its last motion to a grasp, the fingers close to this much
    #: wider than the object expected (m), timed to be there as the arm arrives, so that
    #: the grasp at rest has only that much left to close; 0: all of it at rest. More than
    #: ``epsilon_outer_m``: the widest object a grasp would still hold stays clear.
    close_ahead_m: float = 0.01

    def __post_init__(self) -> None:
        if not 0.0 <= self.release_clearance_m <= 0.08:
            raise ConfigError(f"gripper.release_clearance_m: expected 0..0.08 m, got {self.release_clearance_m!r}")
        for name in ("grasp_speed_m_s", "open_speed_m_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 < v <= MAX_FINGER_SPEED_M_S:
                raise ConfigError(
                    f"gripper.{name}: expected (0, {MAX_FINGER_SPEED_M_S}] m/s (the Franka Hand's fastest), got {v!r}"
                )
        if not 0.0 <= self.let_go_m <= 0.08:
            raise ConfigError(f"gripper.let_go_m: expected 0..0.08 m, got {self.let_go_m!r}")
        if not (self.close_ahead_m == 0.0 or self.epsilon_outer_m < self.close_ahead_m <= 0.08):
            raise ConfigError(
                f"gripper.close_ahead_m: expected 0 (off) or more than epsilon_outer_m "
                f"({self.epsilon_outer_m!r} m) up to 0.08 m, got {self.close_ahead_m!r}"
            )
        if not 0.0 < self.approach_width_m <= 0.08:
            raise ConfigError(f"gripper.approach_width_m: expected (0, 0.08] m, got {self.approach_width_m!r}")
        if not 0.0 < self.grasp_force_n <= MAX_GRASP_FORCE_N:
            raise ConfigError(f"gripper.grasp_force_n: expected (0, {MAX_GRASP_FORCE_N}] N, got {self.grasp_force_n!r}")
        for name in ("epsilon_inner_m", "epsilon_outer_m"):
            if not 0.0 <= getattr(self, name) <= 0.08:
                raise ConfigError(f"gripper.{name}: expected 0..0.08 m, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class ReleaseRecord:
    """What the hand said at a release: its opening just before (m: what it still held
    then, ~0 if the object was lost on the way), the opening asked for, and where the
    fingers got to (less than asked: something blocks them)."""

    width_before_m: float
    target_m: float
    width_after_m: float


@dataclass(frozen=True)
class ExecutionReport:
    """``completed``: every segment ran and every grasp held. ``steps_done``: segments
    finished; ``executed_s``: arm motion time; ``fault``: what stopped it (a
    RobotFault or GripperError), None if completed; ``grasps``: each grasp's result;
    ``releases``: each release's widths (the evidence of what the hand held)."""

    completed: bool
    steps_done: int
    executed_s: float
    fault: CvfdError | None = None
    grasps: tuple[GraspResult, ...] = field(default_factory=tuple)
    releases: tuple[ReleaseRecord, ...] = field(default_factory=tuple)
    #: The plan's objects (step's ``object_name``) of the steps during which the robot
    #: felt a contact, in order (at most one per arm stream: its first).
    contacts_felt: tuple[str, ...] = field(default_factory=tuple)
    #: The opening a release still owes (m) where no arm stream of the motion moved after
    #: it (``leave_opening``) or the motion stopped before one did: the caller opens it
    #: during or before its next motion; None: nothing owed.
    opening_left_m: float | None = None


def _groups(motion: MotionPlan) -> list[tuple[int, int]]:
    """``(first, last)`` step indices of each arm stream: up to and including a step
    followed by a gripper action."""
    groups, first = [], 0
    for k, step in enumerate(motion.steps):
        if step.action is not None or k == len(motion.steps) - 1:
            groups.append((first, k))
            first = k + 1
    return groups


def command_stream(motion: MotionPlan, first: int, last: int, period_s: float = CONTROL_PERIOD_S) -> JointTrajectory:
    """The 1 kHz commands of steps ``first..last`` of the plan's trajectory."""
    segs = motion.trajectory.segments
    t0 = segs[first].start_time
    t1 = segs[last].start_time + segs[last].duration
    n = int(round((t1 - t0) / period_s))
    times = t0 + np.arange(n + 1) * period_s
    times[-1] = min(times[-1], t1)
    q, dq = motion.trajectory.sample_many(times, order=1)
    return JointTrajectory(times=times - t0, q=q, dq=dq, period_s=period_s)


def gripper_action(
    gripper: Gripper,
    action: GripperAction | None,
    width_m: float | None,
    settings: GripperSettings,
    grasps: list[GraspResult],
    where: str,
    releases: list[ReleaseRecord] | None = None,
    then_open: list[float] | None = None,
) -> GripperError | None:
    """Do one gripper action with the arm at rest: a grasp on an object ``width_m`` wide
    (its result appended to ``grasps``), or a release (opening as wide as ``width_m``,
    or less with ``settings.release_clearance_m``; its widths appended to ``releases``).
    ``then_open`` (the arm moves on after it): a release of a held object opens at rest
    only ``settings.let_go_m`` wider than it and appends the opening still to come (m)
    for the caller to open while the arm moves. Returns the error when a grasp holds
    nothing (``where`` says where, for the message), else None."""
    if action is GripperAction.GRASP:
        width = width_m if width_m is not None else 0.0
        grasp = gripper.grasp(
            width, settings.grasp_speed_m_s, settings.grasp_force_n, settings.epsilon_inner_m, settings.epsilon_outer_m
        )
        grasps.append(grasp)
        if not grasp.held:
            return GripperError(
                f"grasp {where} holds nothing: the fingers closed to {grasp.width_m * 1e3:.1f} mm, "
                f"expected {width * 1e3:.1f} mm"
            )
    elif action is GripperAction.RELEASE:
        width = width_m if width_m is not None else gripper.max_width_m
        if settings.release_clearance_m > 0.0 and grasps and grasps[-1].held:
            # Open just enough to let go: the next grasp then has less to close.
            width = min(width, grasps[-1].width_m + settings.release_clearance_m)
        target = min(width, gripper.max_width_m)
        before = gripper.width()
        if then_open is not None and settings.let_go_m > 0.0 and grasps and grasps[-1].held:
            final, target = target, min(target, grasps[-1].width_m + settings.let_go_m)
            if final > target:
                then_open.append(final)
        gripper.move(target, settings.open_speed_m_s)
        if releases is not None:
            releases.append(ReleaseRecord(float(before), float(target), float(gripper.width())))
    return None


class _Run:
    """What one execution has done so far (arm time, grasps, releases, contacts felt),
    shared by :func:`execute_motion` and :func:`execute_pick_then_place`."""

    def __init__(self, robot: Robot, gripper: Gripper, settings: GripperSettings, leave_opening: bool = False):
        self.robot, self.gripper, self.settings = robot, gripper, settings
        self.leave_opening = leave_opening
        self.executed = 0.0
        self.grasps: list[GraspResult] = []
        self.releases: list[ReleaseRecord] = []
        self.felt: list[str] = []
        #: The opening the hand is to reach while the next arm stream runs (m).
        self.opening: list[float] = []
        #: The hand's opening before it closed ahead of a grasp (m; None: it did not).
        self.closed_ahead_from: float | None = None

    def approach_width(self, motion: MotionPlan) -> None:
        """A hand open wider than ``approach_width_m`` narrowed to it when ``motion`` grasps first."""
        first_action = next((st.action for st in motion.steps if st.action is not None), None)
        if (
            first_action is GripperAction.GRASP
            and self.gripper.width() > self.settings.approach_width_m + WIDTH_TOLERANCE_M
        ):
            self.gripper.move(self.settings.approach_width_m, self.settings.open_speed_m_s)

    def stream(self, motion: MotionPlan, first: int, last: int, commands: JointTrajectory | None = None):
        """Steps ``first..last`` as one arm stream (``commands``: these instead of the
        plan's own); returns the robot's result."""
        stream = commands if commands is not None else command_stream(motion, first, last)
        if self.opening and len(stream.times) > 1:  # the rest of a release's opening, while the arm moves on
            wait = self.gripper.open_while_moving(self.opening.pop(), self.settings.open_speed_m_s)
            result = self.robot.execute(stream)
            wait()
        elif commands is None and (closing := self._close_ahead(motion.steps[last], float(stream.times[-1]))):
            result = self.robot.execute(stream)
            try:
                closing()
            except GripperError:
                pass  # something wider than expected stopped the fingers: the grasp measures it
        else:
            result = self.robot.execute(stream)
        self.executed += result.executed_s
        if result.contact_at_s is not None:
            # A stream of its own commands (the pick backwards) runs the steps' time backwards.
            felt_at = result.contact_at_s if commands is None else commands.times[-1] - result.contact_at_s
            self.felt.append(motion.steps[_step_at(motion, first, last, felt_at)].object_name)
        return result

    def _close_ahead(self, step: PlannedStep, stream_s: float) -> Callable[[], None] | None:
        """Where ``step`` ends a stream of ``stream_s`` (s) at a grasp: the fingers closing
        to ``close_ahead_m`` wider than the object, timed to end with the stream (they
        stay open as long as they can); None where there is nothing to close."""
        ahead, speed = self.settings.close_ahead_m, self.settings.grasp_speed_m_s
        if step.action is not GripperAction.GRASP or step.gripper_width_m is None or ahead <= 0.0:
            return None
        target = min(step.gripper_width_m + ahead, self.gripper.max_width_m)
        closing_s = (self.gripper.width() - target) / speed
        if closing_s <= 0.0:
            return None
        self.closed_ahead_from = self.gripper.width()
        return self.gripper.close_while_moving(target, speed, after_s=max(stream_s - closing_s, 0.0))

    def action(self, motion: MotionPlan, last: int) -> GripperError | None:
        """The gripper action after step ``last``; a release's opening partly while the
        arm moves on, where it does."""
        step = motion.steps[last]
        where = f"after segment {last} ({step.object_name})"
        moves_on = last < len(motion.steps) - 1
        return gripper_action(
            self.gripper,
            step.action,
            step.gripper_width_m,
            self.settings,
            self.grasps,
            where,
            self.releases,
            self.opening if moves_on else None,
        )

    def groups(self, motion: MotionPlan, start: int = 0) -> ExecutionReport:
        """Run ``motion``'s arm streams from the one starting at step ``start``, each with
        its gripper action."""
        for first, last in _groups(motion):
            if first < start:
                continue
            result = self.stream(motion, first, last)
            if not result.completed:  # what a release still owes is the caller's: nothing moves after a fault
                return self.report(False, first, result.fault, self.opening.pop() if self.opening else None)
            fault = self.action(motion, last)
            if fault is not None:
                return self.report(False, last + 1, fault)
        owed = None
        if self.opening:  # no stream moved after the release
            if self.leave_opening:
                owed = self.opening.pop()
            else:
                self.gripper.move(self.opening.pop(), self.settings.open_speed_m_s)
        return self.report(True, len(motion.steps), None, owed)

    def report(
        self, completed: bool, steps_done: int, fault: CvfdError | None, owed: float | None = None
    ) -> ExecutionReport:
        return ExecutionReport(
            completed,
            steps_done,
            self.executed,
            fault,
            tuple(self.grasps),
            tuple(self.releases),
            tuple(self.felt),
            owed,
        )


def execute_motion(
    motion: MotionPlan,
    robot: Robot,
    gripper: Gripper,
    settings: GripperSettings = GripperSettings(),
    leave_opening: bool = False,
) -> ExecutionReport:
    """Run ``motion`` on ``robot`` and ``gripper`` (blocking). A hand open wider than
    ``settings.approach_width_m`` is narrowed to it first when the motion grasps; with
    ``settings.close_ahead_m`` the fingers close further while the arm makes its last
    motion to a grasp (to that much wider than the object, as the arm arrives). A
    release's opening beyond ``settings.let_go_m`` runs during the next arm stream that
    moves; where none follows, at rest at the end, or with ``leave_opening`` it is left
    to the caller (``ExecutionReport.opening_left_m``: open it during the next motion)."""
    run = _Run(robot, gripper, settings, leave_opening)
    run.approach_width(motion)
    return run.groups(motion)


@dataclass(frozen=True)
class PickThenPlace:
    """What :func:`execute_pick_then_place` did: the motion it ran (the whole task, or
    the pick where the place could not be planned), its report, how long the arm stood
    at the grasp waiting for the place's plan (wall clock, s), and that error (None: it
    was planned)."""

    motion: MotionPlan
    report: ExecutionReport
    waited_s: float
    place_error: CvfdError | None = None


def execute_pick_then_place(
    pick: MotionPlan,
    whole: Callable[[], MotionPlan],
    robot: Robot,
    gripper: Gripper,
    settings: GripperSettings = GripperSettings(),
    leave_opening: bool = False,
) -> PickThenPlace:
    """Run ``pick`` (a task's motion up to its grasp, the grasp its only gripper action)
    while the rest is planned, then the task: ``whole()`` returns the whole task's plan
    (the pick's steps first; it may block until it is planned) or raises CvfdError.
    Called with the arm at the grasp pose, before the fingers close: where it raises,
    the arm goes back along the pick to where it started, the hand opening again to
    where it was before it closed ahead of the grasp (``report.completed`` False,
    ``place_error`` set; plan the task afresh from there).
    Otherwise the grasp and the rest of the task run as :func:`execute_motion` would
    (``leave_opening`` as there)."""
    actions = [k for k, st in enumerate(pick.steps) if st.action is not None]
    if actions != [len(pick.steps) - 1] or pick.steps[-1].action is not GripperAction.GRASP:
        raise PlanningError("execute_pick_then_place: the pick must end in its grasp, its only gripper action")
    run = _Run(robot, gripper, settings, leave_opening)
    run.approach_width(pick)
    last = len(pick.steps) - 1
    result = run.stream(pick, 0, last)
    if not result.completed:
        return PickThenPlace(pick, run.report(False, 0, result.fault), 0.0)
    t0 = time.perf_counter()
    try:
        motion = whole()
    except CvfdError as e:
        waited = time.perf_counter() - t0
        there = command_stream(pick, 0, last)
        back = JointTrajectory(times=there.times, q=there.q[::-1].copy(), dq=-there.dq[::-1], period_s=there.period_s)
        if run.closed_ahead_from is not None:  # back the way it came, the hand as open as it came
            run.opening.append(run.closed_ahead_from)
        result = run.stream(pick, 0, last, commands=back)
        return PickThenPlace(pick, run.report(False, 0, result.fault), waited, e)
    waited = time.perf_counter() - t0
    fault = run.action(motion, last)
    if fault is not None:
        return PickThenPlace(motion, run.report(False, last + 1, fault), waited)
    return PickThenPlace(motion, run.groups(motion, start=last + 1), waited)


def _step_at(motion: MotionPlan, first: int, last: int, t_s: float) -> int:
    """The step of steps ``first..last`` (one arm stream) running ``t_s`` into the stream."""
    segs = motion.trajectory.segments
    t = segs[first].start_time + t_s
    return next((k for k in range(first, last + 1) if t <= segs[k].start_time + segs[k].duration), last)


def may_be_holding(motion: MotionPlan, report: ExecutionReport) -> bool:
    """Whether the hand may hold the object when the execution stopped: the last gripper
    action of the steps that ran was a grasp that held (a reflex after the release, on
    the way back, leaves the hand empty)."""
    actions = [st.action for st in motion.steps[: report.steps_done] if st.action is not None]
    if report.grasps and not report.grasps[-1].held:
        return False
    return bool(actions) and actions[-1] is GripperAction.GRASP
