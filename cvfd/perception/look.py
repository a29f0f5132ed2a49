"""Look at a slot or at the whole panel: move the wrist camera, take an image, estimate.

The view poses are tried in the order of :func:`cvfd.perception.prior.view_candidates`
until one can be reached and gives an estimate that passes every check; what each
failed try said is kept, and if none succeeds the last refusal is raised (typed), so
the caller can skip the slot with a reason. The camera's pose at the capture comes from
the joint state (forward kinematics) and the hand-eye calibration.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from cvfd.errors import CameraError, PerceptionError, PlanningError
from cvfd.hal.protocols import Camera, Robot
from cvfd.hal.types import JointTrajectory, RgbdFrame
from cvfd.cell.panel import PanelSpec
from cvfd.perception.panel_registration import (
    PanelRegistration,
    PanelRegistrationConfig,
    panel_view_cameras,
    register_panel,
)
from cvfd.perception.prior import ViewConfig, view_candidates, view_pose_camera
from cvfd.perception.slot_fit import estimate_slot_pose
from cvfd.perception.types import Segmenter, SlotEstimate, SlotObservation, SlotPrior
from cvfd.planning.cell_model import CellModel, path_contact
from cvfd.planning.path import JointPath
from cvfd.planning.planner import blended_time_scale, joint_line
from cvfd.planning.robot_model import PandaModel
from cvfd.planning.sclerp_rmrc import RmrcConfig, ScrewFollower
from cvfd.planning.self_motion import fastest_first
from cvfd.planning.timescale import TimeScalingConfig
from cvfd.planning.trajectory import Trajectory

HAND_FRAME = "panda_hand"
#: The camera approaches its view pose along its own axis over this last stretch (m).
VIEW_STANDOFF_M = 0.10
#: A camera move may not end with a wrist joint (0-based indices) closer than this to its
#: limit (rad): from there the next move (the task, the next view, the way to ready)
#: cannot be planned.
END_LIMIT_MARGIN_RAD = 0.1
WRIST_JOINTS = (4, 5, 6)
#: Shares of the largest back-out a view move tries in turn where the direct way is not
#: clear (:func:`plan_view_move`): the least that clears the panel is the quickest.
BACK_OUT_SHARES = (1.0 / 3.0, 2.0 / 3.0, 1.0)
#: A planned view move is used only if the arm is this close to its start (rad).
START_TOLERANCE_RAD = 1e-4


@dataclass
class Look:
    """The outcome of looking: the estimate (None if every view failed), the last frame
    and camera pose (for the pictures), and why the views that failed did."""

    estimate: SlotEstimate | None
    frame: RgbdFrame | None = None
    T_base_cam: pin.SE3 | None = None
    view: ViewConfig | None = None
    refusals: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class Capture:
    """One image taken at a view pose: the frame, where the camera was (from the joint
    state at capture and the hand-eye calibration), and the view it was taken from."""

    frame: RgbdFrame
    T_base_cam: object
    view: ViewConfig
    #: The move there was the ``planned`` one given (planned ahead), not planned here.
    planned_ahead: bool = False
    #: Joint angles (7,) rad at the capture (None: not known): a later look from the
    #: same view may go straight back to them.
    q: np.ndarray | None = None
    #: Wall time (s) from asking the camera for the frame to having it: the sensor's
    #: share of the capture, not this computer's (a D415 delivers at 30 Hz).
    frame_wait_s: float = 0.0


def view_label(view: ViewConfig) -> str:
    roll = f", camera turned {np.degrees(view.roll_rad):.0f} deg" if view.roll_rad else ""
    return f"view {view.distance_m:.2f} m, tilt {np.degrees(view.tilt_rad):.0f} deg{roll}"


@dataclass(frozen=True)
class ViewMove:
    """A planned move of the camera to a view pose: the command stream, from joint
    angles ``q_start`` (7,) rad, for ``view`` of slot ``slot_id``."""

    slot_id: object
    view: ViewConfig
    q_start: np.ndarray
    stream: JointTrajectory


def plan_view_move(
    model: PandaModel,
    q: np.ndarray,
    prior: SlotPrior,
    T_hand_cam,
    view: ViewConfig,
    planning: RmrcConfig = RmrcConfig(),
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    cell: CellModel | None = None,
    require_clear: bool = False,
    back_out_m: float = 0.0,
    q_goal: np.ndarray | None = None,
) -> ViewMove:
    """The move from joint angles ``q`` to ``view`` of ``prior``'s slot
    (:func:`plan_camera_move` to the view pose's camera; ``q_goal``: joint angles (7,)
    rad that put the camera there, e.g. where the same view was taken before, to go
    straight back to where the way is clear). With ``back_out_m`` > 0 and
    ``require_clear``, where the direct way is not clear: by way of the hand backed out
    along its axis first, in one motion, a third of ``back_out_m``, two thirds, then all
    of it (:data:`BACK_OUT_SHARES`; the way from there must be clear): the least that
    clears the panel."""
    T_base_cam = view_pose_camera(prior, view)
    label = f"to {view_label(view)}"
    args = (planning, time_scaling, cell, require_clear)
    try:
        stream = plan_camera_move(model, q, T_base_cam, T_hand_cam, label, *args, q_goal=q_goal)
    except PlanningError as direct:
        if not (require_clear and back_out_m > 0.0 and cell is not None):
            raise
        for share in BACK_OUT_SHARES:
            try:
                stream = plan_camera_move(
                    model, q, T_base_cam, T_hand_cam, label, *args, back_out_m=share * back_out_m, q_goal=q_goal
                )
                break
            except PlanningError:
                continue
        else:
            raise direct
    return ViewMove(prior.slot_id, view, np.asarray(q, dtype=float), stream)


def plan_camera_move(
    model: PandaModel,
    q: np.ndarray,
    T_base_cam: pin.SE3,
    T_hand_cam,
    label: str,
    planning: RmrcConfig = RmrcConfig(),
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    cell: CellModel | None = None,
    require_clear: bool = False,
    back_out_m: float = 0.0,
    q_goal: np.ndarray | None = None,
) -> JointTrajectory:
    """The command stream from joint angles ``q`` that puts the camera (on the hand at
    ``T_hand_cam``) at ``T_base_cam``. With ``cell`` (what cvfd knows is in the cell; the
    hand must be empty) and the straight joint-space line to the view keeping the
    collision margin: that line, one motion. Otherwise to a stand-off pose behind the
    view, then in along the camera's axis (one screw from afar could sweep the fingers
    through the collars next to what it looks at). With ``back_out_m`` > 0, first the
    hand backs out that far along its own axis (out of a slot it stands in front of).
    The stops between these moves are passed where
    :func:`~cvfd.planning.planner.blended_time_scale` allows.

    With ``cell``, the way to the stand-off pose is the straight joint-space line where
    that keeps the collision margin; with ``require_clear`` it must be; the screws must
    keep the margin too. Raises
    :class:`PlanningError`. Touches nothing but ``model`` (so another thread may plan
    with its own model while the robot moves)."""
    q = np.asarray(q, dtype=float)
    follower = ScrewFollower(model, planning)
    lead: list[JointPath] = []
    if back_out_m > 0.0:
        T_now = model.fk(q)
        lead = [follower.follow(q, T_now, T_now * pin.SE3(np.eye(3), np.array([0.0, 0.0, -back_out_m])), "back out")]
        q = lead[0].q[-1]
    T_hand_tcp = model.fk_frame(q, HAND_FRAME).inverse() * model.fk(q)
    T_goal = T_base_cam * T_hand_cam.inverse() * T_hand_tcp
    # The screws by way of the stand-off, else the one screw there: the way in along the
    # camera's axis, and the joint angles at the view (the same arm configuration).
    T_standoff = T_goal * pin.SE3(np.eye(3), np.array([0.0, 0.0, -VIEW_STANDOFF_M]))
    refusal: PlanningError | None = None  # why not by way of the stand-off (or at all)
    try:
        first = follower.follow(q, model.fk(q), T_standoff, label=f"{label} (stand-off)")
        paths = [first, follower.follow(first.q[-1], T_standoff, T_goal, label=label)]
    except PlanningError as e:
        refusal = e
        try:
            paths = [follower.follow(q, model.fk(q), T_goal, label=label)]
        except PlanningError as alone:
            paths, refusal = [], refusal if require_clear else alone
    direct = _direct_joint_move(model, q, T_goal, label, cell, [q_goal])
    if direct is not None:
        _check_end_room(model, direct.q[-1], label)
        _, trajectory = blended_time_scale(model, [*lead, direct], time_scaling)
        return JointTrajectory.from_trajectory(trajectory)
    if paths and cell is not None:
        fastest = _fastest_direct_move(model, q, T_goal, label, cell, lead, paths[-1].q[-1], planning, time_scaling)
        if fastest is not None:
            return JointTrajectory.from_trajectory(fastest)
    if refusal is not None and (require_clear or not paths):
        raise refusal
    if cell is not None:
        contact = cell.joint_line_contact(q, paths[0].q[-1])
        if contact is None:
            paths[0] = joint_line(
                q, paths[0].q[-1], paths[0].T_base_start, paths[0].T_base_end, f"{label} (joint move)"
            )
        elif require_clear:
            raise PlanningError(f"{label}: the direct way is not clear ({contact})")
        for path in [*lead, *paths]:  # the screws too: nothing moves into what cvfd knows is there
            leaving = any(path is first for first in (*lead[:1], paths[0]))  # each way out may start close
            contact = path_contact(cell, path.q, leaving=leaving) if path.on_screw else None
            if contact is not None:
                raise PlanningError(
                    f"{path.label}: the move would bring {contact} into contact (cvfd's model of the cell)"
                )
    _check_end_room(model, paths[-1].q[-1], label)
    _, trajectory = blended_time_scale(model, [*lead, *paths], time_scaling)
    return JointTrajectory.from_trajectory(trajectory)


#: Joint angles given as a camera move's goal are used only if they put the TCP this
#: close to it (m, rad).
GOAL_TOLERANCE = (1e-4, 1e-3)


def _direct_joint_move(
    model: PandaModel,
    q: np.ndarray,
    T_goal: pin.SE3,
    label: str,
    cell: CellModel | None,
    ends: list[np.ndarray | None],
) -> JointPath | None:
    """The straight joint-space line from ``q`` to the first of ``ends`` (joint angles (7,)
    rad; None entries skipped; one that does not put the TCP at ``T_goal`` within
    :data:`GOAL_TOLERANCE` too) where cvfd's model of the cell says that line keeps the
    collision margin: no stand-off needed. None without a cell model, or where no line
    is clear."""
    return next(_clear_lines(model, q, T_goal, label, cell, ends), None)


def _clear_lines(
    model: PandaModel,
    q: np.ndarray,
    T_goal: pin.SE3,
    label: str,
    cell: CellModel | None,
    ends: Iterable[np.ndarray | None],
) -> Iterator[JointPath]:
    """The lines of :func:`_direct_joint_move`, one for each of ``ends`` that qualifies,
    in order, each computed when it is asked for."""
    if cell is None:
        return
    T_start = model.fk(q)
    for q_end in ends:
        if q_end is None:
            continue
        err = pin.log6(model.fk(q_end).inverse() * T_goal).vector
        if np.linalg.norm(err[:3]) > GOAL_TOLERANCE[0] or np.linalg.norm(err[3:]) > GOAL_TOLERANCE[1]:
            continue
        if cell.joint_line_contact(q, q_end) is None:
            yield joint_line(q, np.asarray(q_end, dtype=float), T_start, T_goal, f"{label} (joint move)")


#: How many clear joint lines :func:`_fastest_direct_move` time-scales to keep the
#: fastest (its ranking is a bound that leaves jerk out: the first is not always it).
TIMED_ENDS = 3


def _fastest_direct_move(
    model: PandaModel,
    q: np.ndarray,
    T_goal: pin.SE3,
    label: str,
    cell: CellModel,
    lead: list[JointPath],
    q_end: np.ndarray,
    planning: RmrcConfig,
    time_scaling: TimeScalingConfig,
) -> Trajectory | None:
    """The fastest move (``lead``, then a straight joint-space line from ``q``) to the TCP
    pose ``T_goal`` that the screw ending at ``q_end`` (7,) rad reached. The candidate
    ends: ``q_end``, then the points of its self-motion (``planning.goal_self_motion``)
    fastest first (:func:`~cvfd.planning.self_motion.fastest_first`); all that leave
    each wrist joint room to its stop and do not put the arm into itself (``q_end`` if
    it does, only where none of the others has a clear line: the way it always went).
    The first :data:`TIMED_ENDS` whose lines are clear are time-scaled, the fastest is
    kept. None where no line is clear."""
    end_roomy, end_free = _roomy(model, q_end), not model.self_collision(q_end)
    others = (c for c in fastest_first(model, q, q_end, planning.goal_self_motion) if not np.array_equal(c, q_end))
    free = (c for c in others if _roomy(model, c) and not model.self_collision(c))
    ends = itertools.chain([q_end] if end_roomy and end_free else [], free)
    lines = list(itertools.islice(_clear_lines(model, q, T_goal, label, cell, ends), TIMED_ENDS))
    if not lines and end_roomy and not end_free:
        lines = list(_clear_lines(model, q, T_goal, label, cell, [q_end]))
    timed = [blended_time_scale(model, [*lead, line], time_scaling)[1] for line in lines]
    return min(timed, key=lambda t: t.duration, default=None)


def _roomy(model: PandaModel, q: np.ndarray) -> bool:
    return _wrist_room(model, q)[0] >= END_LIMIT_MARGIN_RAD


def _check_end_room(model: PandaModel, q_end: np.ndarray, label: str) -> None:
    """Refuse a camera move that would end with a wrist joint near its stop."""
    room, joint = _wrist_room(model, q_end)
    if room < END_LIMIT_MARGIN_RAD:
        # From a wrist turned to its stop nothing else can be planned: not there. (The
        # elbow near its stop is how the arm reaches the lowest slots: allowed.)
        raise PlanningError(
            f"{label}: the move would end {np.degrees(room):.1f} deg from joint "
            f"{joint + 1}'s limit (at least {np.degrees(END_LIMIT_MARGIN_RAD):.0f} deg wanted)"
        )


def _wrist_room(model: PandaModel, q: np.ndarray) -> tuple[float, int]:
    """The least room (rad) a wrist joint has to its nearer limit at ``q`` (7,) rad, and
    that joint's index."""
    room = np.minimum(q - model.limits.q_min, model.limits.q_max - q)
    wrist = list(WRIST_JOINTS)
    joint = wrist[int(np.argmin(room[wrist]))]
    return float(room[joint]), joint


def capture_view(
    robot: Robot,
    camera: Camera,
    model: PandaModel,
    prior: SlotPrior,
    view: ViewConfig,
    planning: RmrcConfig = RmrcConfig(),
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    cell: CellModel | None = None,
    require_clear: bool = False,
    planned: ViewMove | None = None,
    back_out_m: float = 0.0,
    q_goal: np.ndarray | None = None,
) -> Capture:
    """Move the camera to ``view`` of ``prior``'s slot (:func:`plan_view_move`, with
    ``back_out_m`` and ``q_goal``; or the ``planned`` move if it starts where the arm is)
    and take an image.

    Raises :class:`PlanningError` (the view pose cannot be reached, before anything
    moves), the robot's :class:`~cvfd.errors.RobotFault` if the move stopped,
    :class:`CameraError` if no frame came."""
    q = robot.state().q
    move = planned
    reused = move is not None and move.view == view and np.max(np.abs(move.q_start - q)) <= START_TOLERANCE_RAD
    if move is None or not reused:  # (reused implies a move)
        move = plan_view_move(
            model, q, prior, camera.T_hand_cam, view, planning, time_scaling, cell, require_clear, back_out_m, q_goal
        )
    result = robot.execute(move.stream)
    if not result.completed:
        if result.fault is not None:
            raise result.fault
        raise PlanningError(f"the move to {view_label(view)} was stopped before it ended")
    t_ask = time.perf_counter()
    frame = camera.capture()
    frame_wait_s = time.perf_counter() - t_ask
    q = robot.state().q
    T_base_cam = model.fk_frame(q, HAND_FRAME) * camera.T_hand_cam
    return Capture(frame, T_base_cam, view, planned_ahead=reused, q=q.copy(), frame_wait_s=frame_wait_s)


def look_at_slot(
    robot: Robot,
    camera: Camera,
    model: PandaModel,
    prior: SlotPrior,
    segmenter: Segmenter,
    view: ViewConfig = ViewConfig(),
    planning: RmrcConfig = RmrcConfig(),
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    cell: CellModel | None = None,
) -> Look:
    """Move to the first view of ``prior``'s slot that works, capture and estimate
    (``cell``: every move checked against it, as :func:`capture_view`)."""
    look = Look(None)
    for candidate in view_candidates(view):
        try:
            capture = capture_view(robot, camera, model, prior, candidate, planning, time_scaling, cell=cell)
        except (PlanningError, CameraError) as e:
            look.refusals.append(f"{view_label(candidate)}: {e}")
            continue
        look.frame, look.T_base_cam, look.view = capture.frame, capture.T_base_cam, candidate
        try:
            look.estimate = estimate_slot_pose(SlotObservation(capture.frame, capture.T_base_cam, prior), segmenter)
            return look
        except PerceptionError as e:
            look.refusals.append(f"{view_label(candidate)}: {e}")
    return look


def least_turn_roll(
    T_base_cam: pin.SE3, T_base_hand: pin.SE3, T_hand_cam: pin.SE3, step_rad: float = np.radians(5.0)
) -> pin.SE3:
    """``T_base_cam`` turned about its optical axis so that the hand carrying it turns
    least from ``T_base_hand``: for a view whose image's roll does not matter, this
    keeps the wrist (joint 7) away from its stops."""
    best, best_angle = T_base_cam, np.inf
    for roll in np.arange(0.0, 2 * np.pi, step_rad):
        T = T_base_cam * pin.SE3(pin.utils.rotate("z", float(roll)), np.zeros(3))
        R_hand = (T * T_hand_cam.inverse()).rotation
        angle = float(np.linalg.norm(pin.log3(T_base_hand.rotation.T @ R_hand)))
        if angle < best_angle:
            best, best_angle = T, angle
    return best


def look_at_panel(
    robot: Robot,
    camera: Camera,
    model: PandaModel,
    spec: PanelSpec,
    config: PanelRegistrationConfig = PanelRegistrationConfig(),
    planning: RmrcConfig = RmrcConfig(),
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    cell: CellModel | None = None,
    T_expected_base_panel: pin.SE3 | None = None,
) -> tuple[PanelRegistration, list[Capture]]:
    """Move the camera to each of :func:`panel_view_cameras`, take an image at each and
    register the panel (:func:`register_panel`, with ``T_expected_base_panel``). Raises
    :class:`PlanningError` (a view cannot be reached, before that move), the robot's
    fault, :class:`CameraError`, or :class:`PanelRegistrationError`."""
    captures = []
    for k, T_base_cam in enumerate(panel_view_cameras(spec, camera.intrinsics, config)):
        q = robot.state().q
        T_base_cam = least_turn_roll(T_base_cam, model.fk_frame(q, HAND_FRAME), camera.T_hand_cam)
        stream = plan_camera_move(
            model,
            robot.state().q,
            T_base_cam,
            camera.T_hand_cam,
            f"to panel view {k + 1}",
            planning,
            time_scaling,
            cell,
        )
        result = robot.execute(stream)
        if not result.completed:
            if result.fault is not None:
                raise result.fault
            raise PlanningError(f"the move to panel view {k + 1} was stopped before it ended")
        frame = camera.capture()
        captures.append(
            Capture(
                frame,
                model.fk_frame(robot.state().q, HAND_FRAME) * camera.T_hand_cam,
                ViewConfig(distance_m=config.view_distance_m),
            )
        )
    return register_panel([(c.frame, c.T_base_cam) for c in captures], spec, config, T_expected_base_panel), captures
