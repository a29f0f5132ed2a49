"""From a transferred task plan to a checked, time-scaled joint trajectory.

The arm starts wherever it is (``q_start``); it goes to the first key pose of each
object's phase directly (free space, one ScLERP screw), then follows the demonstrated
screws between the phase's key poses. Every segment keeps its screw (ScLERP-RMRC),
is time-scaled along its own path (ruckig), and the whole trajectory is checked at
1 kHz against the Panda's limits before anyone may execute it.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, replace

import coal
import numpy as np
import pinocchio as pin

from cvfd.errors import (
    FreeMoveBlockedError,
    ContactForeseenError,
    JointLimitError,
    PlanningError,
    TrajectoryLimitError,
    UnreachablePoseError,
)
from cvfd.planning.cell_model import CellModel, Obstacle, path_contact
from cvfd.planning.blend import blend_joins
from cvfd.planning.check import TrajectoryReport, check_trajectory
from cvfd.planning.path import JointPath
from cvfd.planning.phase_entry import joined_entry
from cvfd.planning.robot_model import PandaModel
from cvfd.planning.sclerp_rmrc import RmrcConfig, ScrewFollower
from cvfd.planning.timescale import TimeScalingConfig, joint_spline, time_scale
from cvfd.planning.trajectory import Trajectory
from cvfd.skill.gripper_events import GripperAction
from cvfd.skill.demonstration import TaskInstance
from cvfd.skill.skill import PlanWaypoint, Skill, TaskPart, TaskPlan, task_part, tilt_grasp, transfer


#: Waypoint spacing of joint-space moves (rad).
JOINT_MOVE_STEP_RAD = 0.05


@dataclass(frozen=True)
class PlannedStep:
    """One motion, then optionally a gripper action once the arm is at rest.

    ``constrained``: the motion is a demonstrated screw (inside an object's ROI);
    otherwise it is the direct free-space move to the next object's phase."""

    path: JointPath
    constrained: bool
    object_name: str
    action: GripperAction | None = None
    gripper_width_m: float | None = None


@dataclass(frozen=True)
class MotionPlan:
    steps: tuple[PlannedStep, ...]
    trajectory: Trajectory
    report: TrajectoryReport
    planning_time_s: float
    #: The task's turn about the slot axis this plan was made at (rad; see :func:`plan_task`).
    turn_rad: float = 0.0
    #: The grasp's tilt about the hand's closing axis (rad; see :func:`plan_task`).
    tilt_rad: float = 0.0
    #: A free-space move joined a phase's first screw inside its object's region of
    #: interest (:func:`plan_motion`'s ``join_inside_roi``).
    joined_inside_roi: bool = False

    @property
    def q_end(self) -> np.ndarray:
        return self.steps[-1].path.q[-1]

    def summary(self) -> dict:
        return {
            "segments": len(self.steps),
            "constrained_segments": sum(s.constrained for s in self.steps),
            "waypoints": int(sum(len(s.path.s) for s in self.steps)),
            "duration_s": float(self.trajectory.duration),
            "planning_time_s": float(self.planning_time_s),
            "turn_about_slot_axis_rad": float(self.turn_rad),
            "grasp_tilt_rad": float(self.tilt_rad),
            "gripper_actions": [
                {"after_segment": i, "action": s.action.value, "width_m": s.gripper_width_m}
                for i, s in enumerate(self.steps)
                if s.action is not None
            ],
            "check": self.report.summary(),
        }


def plan_motion(
    model: PandaModel,
    q_start: np.ndarray,
    plan: TaskPlan,
    rmrc: RmrcConfig = RmrcConfig(),
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    check_path_deviation: bool = False,
    cell: CellModel | None = None,
    panel: CellModel | None = None,
    tray: CellModel | None = None,
    held: Obstacle | None = None,
    collection: CellModel | None = None,
    ways_in: Sequence[float] | None = None,
    hand_empty: bool = True,
    join_inside_roi: bool = False,
) -> MotionPlan:
    """Joint trajectory that executes ``plan`` from joint angles ``q_start`` (7,) rad,
    the hand empty at the start or (``hand_empty`` False: the place part of a task,
    :func:`~cvfd.skill.skill.task_part`) holding ``held``.

    With ``cell`` (what cvfd knows of the cell's obstacles), a free-space move made
    with an empty hand becomes a straight line in joint space to the same joint angles
    where that line keeps the collision margin: the same end, in less time; where it
    does not, the screw must (else :class:`~cvfd.errors.PlanningError`: the caller may
    start from elsewhere, e.g. the ready pose). Screws inside the regions of interest
    are never replaced.

    With ``panel`` (the panel's tubes and collars where the slot estimate puts them),
    every motion of the slot's phase (the way in and the demonstrated screws) is checked
    against it: a demonstration that
    would bring the hand into a neighbouring collar is refused
    (:class:`~cvfd.errors.PlanningError` naming the part and the collar) before
    anything moves. With ``tray`` (the sapling tray and the pods still in it), every
    motion of the pod's phase likewise, and with ``collection`` (the collection tray's
    floor and walls) every motion of the tray's phase. ``held``: what the hand holds after the plan's first grasp
    (its ``T_base_obj`` read as its pose in the TCP frame); from then on it moves with
    the hand in every check, and a free-space move with it is checked against ``cell``
    too (the screw: it may leave the margin of the tray it comes from). A free-space move
    with something grasped but not modelled (a harvested plant) checks the arm and hand
    against ``cell`` likewise; the way into the collection tray leaves its solid block
    to ``collection``. ``ways_in``: None, the free-space moves into a phase as above;
    a sequence of distances (m), other ways in where that move would touch the cell
    (:class:`_FreeMove`): the move checked against the phase's own model (the panel where
    the estimate puts it, at the task's margin) instead of the cell's nominal copy of
    it, then by way of a standoff, the phase's first key pose moved back by each
    distance in turn along the phase's first demonstrated motion, and in along that
    line. The demonstrated screws stay as they are. ``join_inside_roi``: where the arm
    already stands inside an object's region of interest when it sets out for that
    object's phase, the free-space move joins the phase's first screw at its point
    nearest the TCP instead of at the screw's start
    (:func:`~cvfd.planning.phase_entry.joined_entry`).

    The limits check at 1 kHz always runs (a failed one raises); the check of the
    TCP's deviation from the screws costs one forward kinematics per millisecond of
    motion and runs only if ``check_path_deviation``.

    Raises
    ------
    PlanningError (or a subclass)
        A key pose is unreachable, a joint limit blocks a screw, or the trajectory
        breaks a limit. Nothing partial is returned.
    """
    t0 = time.perf_counter()
    if not plan.waypoints:
        raise PlanningError("the task plan has no waypoints")
    follower = ScrewFollower(model, rmrc)
    q = np.asarray(q_start, dtype=float)
    T_from = model.fk(q)
    steps, carrying = [], []
    joined_any = False
    checks = {"slot": (panel, "panel"), "pod": (tray, "sapling tray"), "tray": (collection, "collection tray")}
    for n, wp in enumerate(plan.waypoints):
        carrying.append(not hand_empty)  # during the motion that comes here
        model_here, what = checks.get(wp.object_name, (None, ""))
        move = _FreeMove(follower, cell, tray, held, hand_empty, wp.object_name)
        kind = "screw" if not wp.enters_phase else "free"
        label = f"{n}: {kind} to {wp.object_name} (demo sample {wp.sample_index})"

        # Where the arm already stands inside the object's ROI: join its first screw there
        # first; where that way is not clear, the demonstration's own entry.
        targets = [(wp, label)]
        if join_inside_roi and n + 1 < len(plan.waypoints):
            joined = joined_entry(T_from, wp, plan.waypoints[n + 1])
            if joined is not wp:
                targets.insert(0, (joined, f"{label}, joining its first screw"))
        for k, (target, target_label) in enumerate(targets):
            try:
                if not target.enters_phase:
                    paths = [follower.follow(q, T_from, target.T_base_tcp, label=target_label)]
                elif ways_in is None:
                    paths = [move.checked(q, T_from, target.T_base_tcp, target_label)]
                else:
                    direction = _approach_direction(plan, n)
                    paths = move.other_way_in(
                        q, T_from, target.T_base_tcp, target_label, model_here, direction, ways_in
                    )
                # Every motion at an object (the way in and the demonstrated screws), checked
                # as soon as it is planned: a refused pod's phase costs no slot phase.
                if model_here is not None:
                    _check_at_object(paths, model_here.holding(held if carrying[-1] else None), what, target)
                joined_any = joined_any or target is not wp
                wp = target
                break
            except PlanningError:
                if k == len(targets) - 1:
                    raise
        if wp.action is GripperAction.GRASP:
            hand_empty = False
        elif wp.action is GripperAction.RELEASE:
            hand_empty = True
        steps += [PlannedStep(path, False, wp.object_name) for path in paths[:-1]]  # the way to a standoff
        steps.append(PlannedStep(paths[-1], not wp.enters_phase, wp.object_name, wp.action, wp.gripper_width_m))
        q, T_from = paths[-1].q[-1], wp.T_base_tcp
    steps, trajectory = _blended(model, steps, time_scaling)
    planning_time = time.perf_counter() - t0
    report = check_trajectory(trajectory, model.limits, model if check_path_deviation else None)
    report.raise_if_violated()
    return MotionPlan(tuple(steps), trajectory, report, planning_time, joined_inside_roi=joined_any)


def _check_at_object(paths: Sequence[JointPath], model_here: CellModel, what: str, wp: PlanWaypoint) -> None:
    """Raise ContactForeseenError where one of ``paths`` (the motion to ``wp``) would touch
    ``model_here`` (the ``what`` around ``wp``'s object)."""
    for path in paths:
        contact = path_contact(model_here, path.q)
        if contact is not None:
            raise ContactForeseenError(
                f"{path.label}: the demonstrated motion would bring {contact} into "
                f"contact (cvfd's model of the {what}); this {wp.object_name} cannot "
                f"be done with this demonstration",
                what,
            )


def blended_time_scale(
    model: PandaModel,
    paths: Sequence[JointPath],
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    may_pass: Sequence[bool] | None = None,
    on_axis: Sequence[bool] | None = None,
) -> tuple[list[JointPath], Trajectory]:
    """:func:`~cvfd.planning.timescale.time_scale` of ``paths`` (P,) with the joins
    passed without stopping where :func:`~cvfd.planning.blend.blend_joins` allows
    (``time_scaling.blend_joins``): ``may_pass`` (P - 1,), the joins the caller allows
    (default all), ``on_axis`` (P - 1,), those between two demonstrated screws (default
    none). Returns the paths as time-scaled (waypoints added near each join passed) and
    the trajectory; where stopping at every join would be faster, ``paths`` as given and
    that trajectory."""
    n = len(paths) - 1
    may_pass = [True] * n if may_pass is None else list(may_pass)
    on_axis = [False] * n if on_axis is None else list(on_axis)
    if not time_scaling.blend_joins or n == 0:
        return list(paths), time_scale(paths, model.limits, time_scaling)
    dq_max = model.limits.dq_max
    splines = [joint_spline(p, "arc_length", dq_max) for p in paths]
    for _ in range(2):
        blended, passed = blend_joins(model, paths, may_pass, on_axis, splines, dq_max, time_scaling.blending)
        try:
            trajectory = time_scale(blended, model.limits, time_scaling, passed)
        except TrajectoryLimitError:
            if not any(passed):
                raise
            # The curve through a passed join (or the waypoints added near it) can leave
            # the joint range the segments' own curves keep, by a fraction of a mrad: a
            # join passed must never fail a plan that stops there.
            return list(paths), time_scale(paths, model.limits, time_scaling)
        # A join the time scaler found faster to stop at (its group was slower) is planned
        # again without the waypoints added for it: they would only bend the segments.
        stopped = [j for j in range(n) if passed[j] and trajectory.segments[j].time_law.at_rest]
        if not stopped:
            break
        may_pass = [ok and j not in stopped for j, ok in enumerate(may_pass)]
    if any(passed):
        # Never slower than a stop at every join: the waypoints added near the joins passed
        # bend the segments next to them, and the 1 kHz check may slow a group it tightens.
        rest_to_rest = time_scale(paths, model.limits, time_scaling)
        if rest_to_rest.duration < trajectory.duration:
            return list(paths), rest_to_rest
    return blended, trajectory


def _blended(
    model: PandaModel, steps: list[PlannedStep], time_scaling: TimeScalingConfig
) -> tuple[list[PlannedStep], Trajectory]:
    """The steps (with waypoints added near the key poses passed) and their trajectory,
    the joins passed without stopping where :func:`blended_time_scale` allows: never where
    a gripper action waits; between two demonstrated screws only within the planner's own
    tolerance of them."""
    paths, trajectory = blended_time_scale(
        model,
        [s.path for s in steps],
        time_scaling,
        may_pass=[s.action is None for s in steps[:-1]],
        on_axis=[a.constrained and b.constrained for a, b in zip(steps[:-1], steps[1:])],
    )
    return [replace(s, path=p) for s, p in zip(steps, paths)], trajectory


@dataclass(frozen=True)
class _FreeMove:
    """How :func:`plan_motion` makes and checks a free-space move into an object's phase
    (``object_name``): with an empty hand, the straight joint line where it keeps clear
    of ``cell``, else the screw if that does; with something in the hand, the screw,
    with the held thing, clear of ``cell`` and ``tray`` (it may leave the sapling tray;
    the way into the collection tray leaves its solid block to the tray's phase)."""

    follower: ScrewFollower
    cell: CellModel | None
    tray: CellModel | None
    held: Obstacle | None
    hand_empty: bool
    object_name: str

    def checked(self, q: np.ndarray, T_from: pin.SE3, T_to: pin.SE3, label: str) -> JointPath:
        """The move from joint angles ``q`` (at ``T_from``) to TCP pose ``T_to``; raises
        FreeMoveBlockedError when it would touch the cell."""
        cell = self.cell
        path = self.follower.follow(q, T_from, T_to, label=label)
        if self.hand_empty:
            if cell is None:
                return path
            if cell.joint_line_contact(q, path.q[-1]) is None:
                return joint_line(q, path.q[-1], T_from, T_to, label.replace(": free to", ": joint move to", 1))
            contact = path_contact(cell, path.q)
            if contact is not None:
                raise FreeMoveBlockedError(
                    f"{label}: the free-space move would bring {contact} into contact "
                    f"(cvfd's model of the cell), by the straight joint line and by the screw"
                )
            return path
        for model_here in (m for m in (cell, self.tray) if m is not None):
            if self.object_name == "tray":
                model_here = model_here.without(("collection_tray",))
            contact = path_contact(model_here.holding(self.held, may_touch=("sapling_tray",)), path.q, leaving=True)
            if contact is not None:
                what = f"the {self.held.name}" if self.held is not None else "what it grasped"
                raise FreeMoveBlockedError(
                    f"{label}: the free-space move with {what} in the hand would bring "
                    f"{contact} into contact (cvfd's model of the cell)"
                )
        return path

    def other_way_in(
        self,
        q: np.ndarray,
        T_from: pin.SE3,
        T_to: pin.SE3,
        label: str,
        near: CellModel | None,
        direction: np.ndarray | None,
        standoffs_m: Sequence[float],
    ) -> list[JointPath]:
        """The move to ``T_to`` checked against ``near`` (the phase's own model, which
        the caller checks it against) in place of the cell's copy of those obstacles;
        or, where that still touches, by way of ``T_to`` moved back ``d`` (m) along the
        unit ``direction`` (3,) base frame, the phase's first demonstrated motion, for
        each ``d`` of ``standoffs_m`` in turn, then straight in along that line. Raises
        the first FreeMoveBlockedError when none clears."""
        move = self
        if self.cell is not None and near is not None:
            move = replace(self, cell=self.cell.without(o.name for o in near.obstacles))
        try:
            return [move.checked(q, T_from, T_to, label)]
        except FreeMoveBlockedError as blocked:
            if direction is None:
                raise
            for d in standoffs_m:
                T_via = pin.SE3(T_to.rotation, T_to.translation - d * direction)
                try:
                    to_via = move.checked(q, T_from, T_via, f"{label} by a standoff {d * 1e3:.0f} mm back")
                    return [to_via, move.checked(to_via.q[-1], T_via, T_to, f"{label} from the standoff")]
                except PlanningError:
                    continue
            raise blocked


#: A phase's first demonstrated motion shorter than this (m) gives no approach line.
MIN_APPROACH_LINE_M = 0.005


def _approach_direction(plan: TaskPlan, n: int) -> np.ndarray | None:
    """(3,) unit vector, base frame: from the phase entry ``plan.waypoints[n]`` towards
    the first of the phase's later key poses at least :data:`MIN_APPROACH_LINE_M` away
    (the line the demonstration goes in along); None when the phase has none."""
    entry = plan.waypoints[n]
    for wp in plan.waypoints[n + 1 :]:
        if wp.enters_phase:
            break
        d = wp.T_base_tcp.translation - entry.T_base_tcp.translation
        if np.linalg.norm(d) >= MIN_APPROACH_LINE_M:
            return d / np.linalg.norm(d)
    return None


def plan_task(
    model: PandaModel,
    q_start: np.ndarray,
    skill: Skill,
    objects: dict[str, pin.SE3],
    rmrc: RmrcConfig = RmrcConfig(),
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    cell: CellModel | None = None,
    panel: CellModel | None = None,
    turns_rad: Sequence[float] = (0.0,),
    turn_object: str = "slot",
    tilts_rad: Sequence[float] = (0.0,),
    first: tuple[float, float] | None = None,
    tray: CellModel | None = None,
    pod_size_m: tuple[float, float] | None = None,
    collection: CellModel | None = None,
    other_ways_in: Sequence[float] | None = None,
    part: TaskPart = TaskPart.WHOLE,
    join_inside_roi: bool = False,
) -> MotionPlan:
    """:func:`plan_motion` of ``skill`` transferred onto ``objects`` (name -> ``T_base_obj``),
    trying each turn of ``turns_rad`` about the z axis of ``objects[turn_object]`` and,
    at each turn, each grasp tilt of ``tilts_rad`` (:func:`~cvfd.skill.skill.tilt_grasp`),
    in that order, until one plans.

    A slot is a round bore: the pod goes in, the stem comes out, along its axis
    whatever the hand's roll about it, so the demonstration may be done at any turn
    about that axis; and the fingers hold the round pod or stem at any tilt in the plane
    of their pads. Where the demonstrated attitude brings the hand onto a neighbouring
    collar (``panel``), past a joint limit or out of reach, another may not. ``panel``
    stays where the slot estimate puts it (it does not turn). The plan made records its
    turn and tilt (``MotionPlan.turn_rad``, ``MotionPlan.tilt_rad``). ``first``, a
    ``(turn, tilt)`` (rad) that planned for a similar slot, is tried before the others.
    ``tray``: the pods left in the sapling tray (the pod's phase is checked against
    them); ``pod_size_m``: (width, height) of the pod, held from the grasp on at the
    pose the transferred grasp puts it in the hand (:func:`plan_motion`'s ``held``).
    ``collection``: the collection tray's floor and walls (a harvest's tray phase).
    ``other_ways_in``: when no candidate plans, those whose free-space move into a phase
    was blocked are tried again with :func:`plan_motion`'s other ways in (its
    ``ways_in``: these standoffs, m); None: never. ``part``: the whole task, or only its
    pick (up to its first grasp; the turn does not change it, so only the first is
    tried) or its place (from ``q_start`` where the pick ends, the hand holding the pod):
    :mod:`cvfd.planning.task_parts` joins the two. ``join_inside_roi``: as
    :func:`plan_motion`'s; where a candidate joins inside an ROI it is also planned as
    demonstrated, and the faster of the two is kept (never slower than the
    demonstration's own way in).

    Raises
    ------
    PlanningError
        When no turn and tilt plans; the message gives each one's reason.
    """
    if turn_object not in objects:
        raise PlanningError(f"the task has no {turn_object!r} to turn about (objects: {sorted(objects)})")
    if len(turns_rad) == 0 or len(tilts_rad) == 0:
        raise PlanningError("plan_task: no turns or no grasp tilts to try")
    if part is TaskPart.PICK:
        turns_rad = [first[0] if first is not None else turns_rad[0]]
    candidates = [(float(turn), float(tilt)) for turn in turns_rad for tilt in tilts_rad]
    if first is not None:
        first = (float(first[0]), float(first[1]))
        candidates = [first] + [c for c in candidates if c != first]
    tilted = {tilt: tilt_grasp(skill, tilt) if tilt else skill for _, tilt in candidates}  # once per tilt
    why = []
    tray_refused: set[float] = set()  # the pod's phase does not turn with the slot

    def attempt(turn: float, tilt: float, ways_in: Sequence[float] | None) -> MotionPlan:
        turned = dict(objects)
        turned[turn_object] = objects[turn_object] * pin.SE3(pin.utils.rotate("z", turn), np.zeros(3))
        plan = transfer(tilted[tilt], TaskInstance(turned))

        def planned(join: bool) -> MotionPlan:
            return plan_motion(
                model,
                q_start,
                task_part(plan, part),
                rmrc,
                time_scaling,
                cell=cell,
                panel=panel,
                tray=tray,
                held=_held_pod(plan, objects, pod_size_m),
                collection=collection,
                ways_in=ways_in,
                hand_empty=part is not TaskPart.PLACE,
                join_inside_roi=join,
            )

        motion = planned(join_inside_roi)
        if motion.joined_inside_roi:
            # Joined inside the ROI, the arm's configuration along the screws differs from the
            # demonstration's way in: where that makes the task slower, the demonstration's.
            try:
                taught = planned(False)
            except PlanningError:
                taught = motion
            if taught.trajectory.duration < motion.trajectory.duration:
                motion = taught
        return replace(motion, turn_rad=turn, tilt_rad=tilt)

    for turn, tilt in candidates:
        if tilt in tray_refused:
            continue
        try:
            return attempt(turn, tilt, None)
        except PlanningError as e:
            why.append((turn, tilt, e))
            if refused_by_tray(e):
                tray_refused.add(tilt)
    # Only then another way in: the demonstrated one serves most slots, and faster.
    blocked = [(turn, tilt) for turn, tilt, e in why if isinstance(e, FreeMoveBlockedError)]
    by_standoff: Counter[str] = Counter()
    for turn, tilt in blocked if other_ways_in is not None else ():
        try:
            return attempt(turn, tilt, other_ways_in)
        except PlanningError as e:
            by_standoff[_refusal_kind(e)] += 1
    if len(why) == 1 and not by_standoff:
        raise why[0][2]
    turn, tilt, error = why[0]
    others = Counter(_refusal_kind(e) for _, _, e in why[1:])
    summary = (
        f"no roll about the {turn_object} axis and no grasp tilt plans ({len(why)} tried). Turned "
        f"{np.degrees(turn):+.0f} deg, tilted {np.degrees(tilt):+.0f} deg: {error}. The others: "
        + ", ".join(f"{n} {kind}" for kind, n in others.most_common())
    )
    if by_standoff:
        summary += (
            f". Another way in (checked against the panel where the estimate puts it; standoffs "
            f"{', '.join(f'{d * 1e3:.0f}' for d in other_ways_in or ())} mm back) "
            f"{sum(by_standoff.values())} tried: " + ", ".join(f"{n} {kind}" for kind, n in by_standoff.most_common())
        )
    in_the_way = {r.what for _, _, r in why if isinstance(r, ContactForeseenError)}
    if "sapling tray" in in_the_way:  # what the caller can change: another pod
        raise ContactForeseenError(summary, "sapling tray")
    raise ContactForeseenError(summary, error.what) if isinstance(error, ContactForeseenError) else type(error)(summary)


def refused_by_tray(error: Exception) -> bool:
    """Whether :func:`plan_task` refused (at some turn or tilt) because the pod's phase
    would touch the sapling tray or a pod left in it: another pod may plan."""
    return isinstance(error, ContactForeseenError) and error.what == "sapling tray"


def _held_pod(plan: TaskPlan, objects: dict[str, pin.SE3], pod_size_m: tuple[float, float] | None) -> Obstacle | None:
    """The pod as the hand holds it from the plan's grasp at the pod on: a box
    (``pod_size_m``: width, height) hanging from its top, in the TCP frame."""
    grasp = next((w for w in plan.waypoints if w.action is GripperAction.GRASP and w.object_name == "pod"), None)
    if pod_size_m is None or grasp is None or "pod" not in objects:
        return None
    width, height = pod_size_m
    T_tcp_centre = grasp.T_base_tcp.actInv(objects["pod"]) * pin.SE3(np.eye(3), np.array([0.0, 0.0, -height / 2]))
    return Obstacle(
        "pod", coal.Box(width, width, height), T_tcp_centre, float(np.linalg.norm([width, width, height]) / 2)
    )


def _refusal_kind(error: PlanningError) -> str:
    """Why one candidate of :func:`plan_task` did not plan, in a few words."""
    if refused_by_tray(error):
        return "would touch the sapling tray or a pod in it"
    if isinstance(error, ContactForeseenError) and error.what == "collection tray":
        return "would touch the collection tray"
    if "into contact" in str(error):
        return "would touch the panel"
    if isinstance(error, (JointLimitError, TrajectoryLimitError)):
        return "at a joint limit"
    if isinstance(error, UnreachablePoseError):
        return "cannot follow a screw"
    return "other: " + type(error).__name__


def joint_line(
    q_from: np.ndarray, q_to: np.ndarray, T_base_start: pin.SE3, T_base_end: pin.SE3, label: str
) -> JointPath:
    """The straight joint-space line from ``q_from`` to ``q_to`` (7,) rad, sampled every
    :data:`JOINT_MOVE_STEP_RAD` on the joint that moves most; the TCP follows no screw."""
    n = max(2, int(np.ceil(np.abs(q_to - q_from).max() / JOINT_MOVE_STEP_RAD)) + 1)
    s = np.linspace(0.0, 1.0, n)
    return JointPath(
        s=s,
        q=q_from + np.outer(s, q_to - q_from),
        T_base_start=T_base_start,
        T_base_end=T_base_end,
        label=label,
        on_screw=False,
    )


def plan_joint_move(
    model: PandaModel,
    q_from: np.ndarray,
    q_to: np.ndarray,
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    label: str = "joint move",
) -> Trajectory:
    """A straight line in joint space (e.g. back to the ready pose after a task), time
    scaled like every other segment. It keeps no Cartesian constraint: use it only for
    moves whose TCP path does not matter, away from the objects."""
    q_from, q_to = np.asarray(q_from, dtype=float), np.asarray(q_to, dtype=float)
    for name, q in (("start", q_from), ("goal", q_to)):
        if q.shape != (model.nq,) or not model.limits.within_position(q):
            raise PlanningError(f"{label}: {name} joint angles are not {model.nq} angles within the joint limits")
    path = joint_line(q_from, q_to, model.fk(q_from), model.fk(q_to), label)
    trajectory = time_scale([path], model.limits, time_scaling)
    check_trajectory(trajectory, model.limits).raise_if_violated()
    return trajectory
