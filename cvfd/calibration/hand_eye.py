"""Eye-in-hand calibration: the wrist camera's pose ``T_hand_cam`` in the ``panda_hand`` frame.

The procedure (Tsai & Lenz's set-up, solved with OpenCV's ``cv2.calibrateHandEye``):

1. A ChArUco board (:class:`~cvfd.calibration.target.BoardSpec`) lies fixed in the
   cell. The camera finds it from where the arm is (or from a view of where the board
   is expected), which with the *configured* hand-eye gives a rough ``T_base_board``.
2. Around that, view poses are generated: the camera at ``distance_m`` from the
   board's centre, looking at it, tilted in several directions and rolled about its
   axis (rotations about a single axis leave the problem degenerate). Each is
   planned (ScLERP-RMRC, time-scaled within the Panda's limits, checked against the
   cell's obstacles when a :class:`~cvfd.planning.cell_model.CellModel` is given) and
   executed; poses that cannot be reached, or where the board is not detected, are
   skipped. The configured hand-eye is used only to aim the camera.
3. At each pose: ``T_base_hand`` from the joint state (forward kinematics of the
   ``panda_hand`` frame) and ``T_cam_board`` from the image (ChArUco corners, PnP).
4. ``T_base_hand_i * X * T_cam_board_i`` is the same ``T_base_board`` for every i:
   ``A X = X B``, solved for ``X = T_hand_cam`` by Tsai, Park, Horaud, Andreff and
   Daniilidis (all reported, one chosen).
5. Residuals: the spread of the board's pose predicted from each view (centre
   translation, mm; rotation, deg) and the reprojection error of the board's corners
   through the whole chain, base to image, with one board pose for all views (px).

The same code runs on the simulator and on the real cell (it sees only the HAL:
joint states and images); on the real cell the board's position need not be known.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import cv2
import numpy as np
import pinocchio as pin

from cvfd.calibration.target import DEFAULT_MIN_CORNERS, BoardDetector, BoardObservation, BoardSpec, project_points
from cvfd.errors import CameraError, ConfigError, DataError, PerceptionError, PlanningError
from cvfd.hal.protocols import Camera, Robot
from cvfd.hal.types import CameraIntrinsics, JointTrajectory
from cvfd.planning.cell_model import CellModel, path_contact
from cvfd.planning.planner import joint_line
from cvfd.planning.robot_model import PandaModel
from cvfd.planning.sclerp_rmrc import RmrcConfig, ScrewFollower
from cvfd.planning.timescale import TimeScalingConfig, time_scale
from cvfd.screw.se3 import pose_to_json

HAND_FRAME = "panda_hand"

#: OpenCV's hand-eye methods, by the names cvfd uses.
HAND_EYE_METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
#: Fewest views any method can solve from (two motions with different axes).
MIN_SOLVABLE_POSES = 3


@dataclass(frozen=True)
class HandEyeConfig:
    """Options of the hand-eye calibration (SI units).

    Attributes
    ----------
    n_poses : int
        Views to collect (the nominal one included).
    min_poses : int
        Fewest views with a detected board the calibration accepts; below it, it
        refuses (:class:`~cvfd.errors.PerceptionError`).
    candidate_rounds : int
        Rounds of view candidates around the board: a view that cannot be reached or
        shows no board is replaced by one of the next round, until ``n_poses``.
    distance_m : float
        Camera to the board's centre (m).
    tilt_min_rad, tilt_max_rad : float
        The views alternate between these tilts of the camera's axis away from the
        board's normal (rad), in evenly spread directions.
    roll_rad : float
        The views are also rolled by ± this about the camera's axis (rad).
    min_corners : int
        Fewest ChArUco corners a view must show.
    min_rotation_spread_rad : float
        The hand's rotations relative to the first view must spread at least this far
        (RMS, rad) along a second axis besides the main one; otherwise the views are
        refused as degenerate (:class:`~cvfd.errors.DataError`).
    method : str
        The method whose result is returned: ``tsai``, ``park``, ``horaud``,
        ``andreff`` or ``daniilidis`` (all five are computed and reported).
    max_translation_spread_m, max_rotation_spread_rad, max_reprojection_px : float
        Above these residuals (RMS) a result is not good enough to be written into the
        configuration (unless forced).
    settle_s : float
        Wait after each move before the capture (s): the real arm's last vibrations and
        the camera's frame queue (0 on the simulator).
    """

    n_poses: int = 12
    min_poses: int = 10
    candidate_rounds: int = 2
    distance_m: float = 0.35
    tilt_min_rad: float = math.radians(15.0)
    tilt_max_rad: float = math.radians(28.0)
    roll_rad: float = math.radians(25.0)
    min_corners: int = DEFAULT_MIN_CORNERS
    min_rotation_spread_rad: float = math.radians(5.0)
    method: str = "park"
    max_translation_spread_m: float = 0.002
    max_rotation_spread_rad: float = math.radians(0.3)
    max_reprojection_px: float = 1.5
    settle_s: float = 0.5

    def __post_init__(self) -> None:
        if self.min_poses < MIN_SOLVABLE_POSES:
            raise ConfigError(f"hand-eye: min_poses must be >= {MIN_SOLVABLE_POSES}, got {self.min_poses}")
        if self.n_poses < self.min_poses:
            raise ConfigError(f"hand-eye: n_poses ({self.n_poses}) must be >= min_poses ({self.min_poses})")
        if self.candidate_rounds < 1:
            raise ConfigError(f"hand-eye: candidate_rounds must be >= 1, got {self.candidate_rounds}")
        if not 0.16 <= self.distance_m <= 1.5:
            raise ConfigError(
                f"hand-eye: distance_m must be within 0.16..1.5 m (the D415's range), got {self.distance_m}"
            )
        if not 0.0 < self.tilt_min_rad <= self.tilt_max_rad <= math.radians(60.0):
            raise ConfigError(
                "hand-eye: tilts must satisfy 0 < tilt_min_rad <= tilt_max_rad <= 60 deg, got "
                f"{math.degrees(self.tilt_min_rad):.1f}, {math.degrees(self.tilt_max_rad):.1f} deg"
            )
        if not 0.0 <= self.roll_rad <= math.pi / 2:
            raise ConfigError(f"hand-eye: roll_rad must be within 0..90 deg, got {math.degrees(self.roll_rad):.1f}")
        if self.method not in HAND_EYE_METHODS:
            raise ConfigError(f"hand-eye: method {self.method!r} unknown; use one of {list(HAND_EYE_METHODS)}")
        for name in (
            "min_rotation_spread_rad",
            "max_translation_spread_m",
            "max_rotation_spread_rad",
            "max_reprojection_px",
            "settle_s",
        ):
            if not getattr(self, name) >= 0.0:
                raise ConfigError(f"hand-eye: {name} must be >= 0, got {getattr(self, name)!r}")


# --------------------------------------------------------------------------- samples


@dataclass(frozen=True)
class HandEyeSample:
    """One view: joint angles ``q`` (7,) rad at the capture, ``T_base_hand`` from them,
    and the board as the image showed it."""

    q: np.ndarray
    T_base_hand: pin.SE3
    observation: BoardObservation


def rotation_spread_rad(T_base_hands: list[pin.SE3]) -> np.ndarray:
    """(3,) RMS rotation (rad) of the hand relative to the first pose along the principal
    axes of those rotations, largest first (the singular values of the stacked rotation
    vectors of ``R_0^T R_i``, over sqrt(N - 1)). The second is ~0 when every rotation
    shares one axis, the case in which ``A X = X B`` has no unique solution."""
    if len(T_base_hands) < 2:
        return np.zeros(3)
    R0 = T_base_hands[0].rotation
    vectors = np.array([pin.log3(R0.T @ T.rotation) for T in T_base_hands[1:]])
    return np.linalg.svd(vectors, compute_uv=False) / math.sqrt(len(vectors))


def check_rotation_spread(samples: list[HandEyeSample], min_spread_rad: float) -> None:
    """Raise :class:`DataError` if the hand's rotations do not spread over two axes."""
    spread = rotation_spread_rad([s.T_base_hand for s in samples])
    if spread[1] < min_spread_rad:
        raise DataError(
            f"hand-eye: the {len(samples)} views are degenerate: the hand's rotations spread "
            f"{math.degrees(spread[0]):.1f} deg about one axis but only {math.degrees(spread[1]):.2f} deg about "
            f"any other (at least {math.degrees(min_spread_rad):.1f} deg needed); tilt the camera in "
            "several directions, not about one axis"
        )


# --------------------------------------------------------------------------- solving


@dataclass(frozen=True)
class HandEyeResiduals:
    """How consistent the views are with one ``T_hand_cam`` (RMS and largest).

    ``T_base_board_i = T_base_hand_i * T_hand_cam * T_cam_board_i`` per view:
    ``translation_*_m``: distances of the board's centre from their mean (m);
    ``rotation_*_rad``: angles of the board's rotation from their mean (rad);
    ``reprojection_*_px``: the board's corners projected through the whole chain with
    the mean board pose, against the detected corners (px, over all corners);
    ``T_base_board``: that mean pose."""

    translation_rms_m: float
    translation_max_m: float
    rotation_rms_rad: float
    rotation_max_rad: float
    reprojection_rms_px: float
    reprojection_max_px: float
    T_base_board: pin.SE3

    def to_json(self) -> dict:
        return {
            "translation_rms_mm": self.translation_rms_m * 1e3,
            "translation_max_mm": self.translation_max_m * 1e3,
            "rotation_rms_deg": math.degrees(self.rotation_rms_rad),
            "rotation_max_deg": math.degrees(self.rotation_max_rad),
            "reprojection_rms_px": self.reprojection_rms_px,
            "reprojection_max_px": self.reprojection_max_px,
            "T_base_board": pose_to_json(self.T_base_board),
        }


def solve_hand_eye(samples: list[HandEyeSample], method: str) -> pin.SE3:
    """``T_hand_cam`` from the views by ``method`` (a key of :data:`HAND_EYE_METHODS`)."""
    if method not in HAND_EYE_METHODS:
        raise ConfigError(f"hand-eye: method {method!r} unknown; use one of {list(HAND_EYE_METHODS)}")
    if len(samples) < MIN_SOLVABLE_POSES:
        raise DataError(f"hand-eye: {len(samples)} views; at least {MIN_SOLVABLE_POSES} are needed to solve")
    R_hand = [s.T_base_hand.rotation for s in samples]
    t_hand = [s.T_base_hand.translation.reshape(3, 1) for s in samples]
    R_board = [s.observation.T_cam_board.rotation for s in samples]
    t_board = [s.observation.T_cam_board.translation.reshape(3, 1) for s in samples]
    try:
        R, t = cv2.calibrateHandEye(R_hand, t_hand, R_board, t_board, method=HAND_EYE_METHODS[method])
    except cv2.error as e:
        raise DataError(
            f"hand-eye: the {method} method found no solution for these views ({str(e).strip().splitlines()[-1]})"
        ) from e
    R = np.asarray(R, dtype=float)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise DataError(f"hand-eye: the {method} method found no solution for these views")
    U, _, Vt = np.linalg.svd(R)  # to the nearest rotation: some methods return slightly non-orthonormal R
    return pin.SE3(U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt, np.asarray(t, dtype=float).reshape(3))


def _mean_rotation(rotations: list[np.ndarray]) -> np.ndarray:
    """The rotation nearest (chordal L2) to the mean of (3, 3) rotation matrices."""
    U, _, Vt = np.linalg.svd(np.sum(rotations, axis=0))
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def residuals(
    samples: list[HandEyeSample], T_hand_cam: pin.SE3, intrinsics: CameraIntrinsics, board: BoardSpec
) -> HandEyeResiduals:
    """:class:`HandEyeResiduals` of ``T_hand_cam`` over the views."""
    T_boards = [s.T_base_hand * T_hand_cam * s.observation.T_cam_board for s in samples]
    centres = np.array([T.act(board.centre_board_m) for T in T_boards])
    d = np.linalg.norm(centres - centres.mean(axis=0), axis=1)
    R_mean = _mean_rotation([T.rotation for T in T_boards])
    angles = np.array([np.linalg.norm(pin.log3(R_mean.T @ T.rotation)) for T in T_boards])
    # The mean pose: the mean rotation, placed so that it puts the centre at the mean centre.
    T_base_board = pin.SE3(R_mean, centres.mean(axis=0) - R_mean @ board.centre_board_m)
    errors = []
    for s in samples:
        T_cam_board = (s.T_base_hand * T_hand_cam).inverse() * T_base_board
        uv = project_points(intrinsics, T_cam_board, s.observation.board_points_m)
        errors.append(np.linalg.norm(uv - s.observation.image_points_px, axis=1))
    e = np.concatenate(errors)
    return HandEyeResiduals(
        float(np.sqrt(np.mean(d**2))),
        float(d.max()),
        float(np.sqrt(np.mean(angles**2))),
        float(angles.max()),
        float(np.sqrt(np.mean(e**2))),
        float(e.max()),
        T_base_board,
    )


@dataclass(frozen=True)
class MethodResult:
    """One method's ``T_hand_cam`` and its residuals, or (both None) why it failed:
    OpenCV's Andreff, for one, finds no rotation for some well-spread view sets."""

    method: str
    T_hand_cam: pin.SE3 | None
    residuals: HandEyeResiduals | None
    error: str = ""

    def to_json(self) -> dict:
        if self.T_hand_cam is None:
            return {"error": self.error}
        assert self.residuals is not None, "a solved method has its residuals (both None only on failure)"
        return {"hand_eye": pose_to_json(self.T_hand_cam), "residuals": self.residuals.to_json()}


@dataclass(frozen=True)
class HandEyeResult:
    """The calibration: the chosen method's ``T_hand_cam`` (the camera's OpenCV frame in
    ``panda_hand``), its residuals, every method's result, the views used and why the
    others were skipped, and the configured hand-eye it started from."""

    method: str
    T_hand_cam: pin.SE3
    residuals: HandEyeResiduals
    methods: tuple[MethodResult, ...]
    samples: tuple[HandEyeSample, ...]
    skipped: tuple[str, ...] = ()
    T_hand_cam_configured: pin.SE3 | None = None
    rotation_spread_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    elapsed_s: float = 0.0

    @property
    def n_poses(self) -> int:
        return len(self.samples)

    def change_from_configured(self) -> tuple[float, float] | None:
        """(m, rad) between the result and the configured hand-eye, None if not known."""
        if self.T_hand_cam_configured is None:
            return None
        return pose_difference(self.T_hand_cam_configured, self.T_hand_cam)

    def problems(self, config: HandEyeConfig) -> list[str]:
        """Why the result is not good enough to write (empty: it is)."""
        r, out = self.residuals, []
        if r.translation_rms_m > config.max_translation_spread_m:
            out.append(
                f"board translation spread {r.translation_rms_m * 1e3:.2f} mm RMS > "
                f"{config.max_translation_spread_m * 1e3:.2f} mm"
            )
        if r.rotation_rms_rad > config.max_rotation_spread_rad:
            out.append(
                f"board rotation spread {math.degrees(r.rotation_rms_rad):.3f} deg RMS > "
                f"{math.degrees(config.max_rotation_spread_rad):.3f} deg"
            )
        if r.reprojection_rms_px > config.max_reprojection_px:
            out.append(f"reprojection {r.reprojection_rms_px:.2f} px RMS > {config.max_reprojection_px:.2f} px")
        return out

    def to_json(self) -> dict:
        change = self.change_from_configured()
        return {
            "method": self.method,
            "hand_eye": pose_to_json(self.T_hand_cam),
            "residuals": self.residuals.to_json(),
            "n_poses": self.n_poses,
            "rotation_spread_deg": [math.degrees(v) for v in self.rotation_spread_rad],
            "single_view_reprojection_rms_px": [s.observation.reprojection_rms_px for s in self.samples],
            "corners_per_view": [s.observation.n_corners for s in self.samples],
            "skipped": list(self.skipped),
            "change_from_configured": None
            if change is None
            else {"translation_mm": change[0] * 1e3, "rotation_deg": math.degrees(change[1])},
            "methods": {m.method: m.to_json() for m in self.methods},
            "elapsed_s": self.elapsed_s,
        }


def pose_difference(T_a: pin.SE3, T_b: pin.SE3) -> tuple[float, float]:
    """Translation (m) and rotation angle (rad) between two poses."""
    return (
        float(np.linalg.norm(T_a.translation - T_b.translation)),
        float(np.linalg.norm(pin.log3(T_a.rotation.T @ T_b.rotation))),
    )


def calibrate_from_samples(
    samples: list[HandEyeSample],
    intrinsics: CameraIntrinsics,
    board: BoardSpec,
    config: HandEyeConfig = HandEyeConfig(),
    skipped: tuple[str, ...] = (),
    T_hand_cam_configured: pin.SE3 | None = None,
) -> HandEyeResult:
    """Solve every method on the views, keep ``config.method``'s result.

    Raises :class:`PerceptionError` if fewer than ``config.min_poses`` views,
    :class:`DataError` if their rotations are degenerate."""
    if len(samples) < config.min_poses:
        why = ("; skipped: " + " | ".join(skipped[-4:])) if skipped else ""
        raise PerceptionError(
            f"hand-eye: the board was seen from {len(samples)} view(s), at least {config.min_poses} are needed"
            f"{why}. Check that the board lies where the camera can see it from about {config.distance_m:.2f} m "
            "with the arm tilted around it, then run the calibration again"
        )
    check_rotation_spread(samples, config.min_rotation_spread_rad)
    methods = []
    for name in HAND_EYE_METHODS:
        try:
            T = solve_hand_eye(samples, name)
        except DataError as e:
            if name == config.method:
                raise
            methods.append(MethodResult(name, None, None, str(e)))
            continue
        methods.append(MethodResult(name, T, residuals(samples, T, intrinsics, board)))
    chosen = next(m for m in methods if m.method == config.method)
    assert chosen.T_hand_cam is not None and chosen.residuals is not None, "the chosen method's failure is raised"
    s1, s2, s3 = (float(v) for v in rotation_spread_rad([s.T_base_hand for s in samples]))
    return HandEyeResult(
        chosen.method,
        chosen.T_hand_cam,
        chosen.residuals,
        tuple(methods),
        tuple(samples),
        tuple(skipped),
        T_hand_cam_configured,
        (s1, s2, s3),
    )


# --------------------------------------------------------------------------- view poses


def view_poses(
    T_base_board: pin.SE3, board: BoardSpec, config: HandEyeConfig = HandEyeConfig(), roll0_rad: float = 0.0
) -> list[pin.SE3]:
    """Camera poses ``T_base_cam`` (OpenCV frame) looking at the board's centre from
    ``config.distance_m``: first straight along the board's normal, then
    ``config.candidate_rounds`` rounds of ``n_poses - 1`` tilted ones, their tilt
    directions evenly spread (each round half a step on from the last), tilts
    alternating between ``tilt_max_rad`` and ``tilt_min_rad``, rolls by ±``roll_rad``
    (changing sign every second view). ``roll0_rad``: the nominal camera x axis, in the
    board's plane, from the board's x (rad; choose the camera's present one to keep the
    wrist near where it is)."""
    n = config.n_poses - 1
    centre = pin.SE3(np.eye(3), board.centre_board_m)
    back = pin.SE3(np.eye(3), np.array([0.0, 0.0, -config.distance_m]))

    def pose(tilt: float, azimuth: float, roll: float) -> pin.SE3:
        axis = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
        R = pin.exp3(tilt * axis) @ pin.utils.rotate("z", roll0_rad + roll)
        return T_base_board * centre * pin.SE3(R, np.zeros(3)) * back

    out = [pose(0.0, 0.0, 0.0)]
    for r in range(config.candidate_rounds):
        for k in range(n):
            tilt = config.tilt_max_rad if (k + r) % 2 == 0 else config.tilt_min_rad
            roll = config.roll_rad * (1.0 if (k // 2 + r) % 2 == 0 else -1.0)
            out.append(pose(tilt, 2.0 * math.pi * (k + 0.5 * r) / n, roll))
    return out


def camera_roll_on_board(T_board_cam: pin.SE3) -> float:
    """The angle (rad) of the camera's x axis projected on the board's plane, from the
    board's x: the roll that keeps the wrist where it is."""
    x = T_board_cam.rotation[:, 0]
    return math.atan2(x[1], x[0])


# --------------------------------------------------------------------------- the robot's part


@dataclass
class _Mover:
    """Plans and executes the camera's moves: one screw of the TCP to the view pose, or
    the straight joint line where the cell model finds that clear; with a cell model a
    screw that comes too near an obstacle is refused before anything moves."""

    robot: Robot
    model: PandaModel
    planning: RmrcConfig
    time_scaling: TimeScalingConfig
    cell: CellModel | None

    def move_camera(self, T_base_cam: pin.SE3, T_hand_cam: pin.SE3, label: str) -> None:
        q = self.robot.state().q
        T_hand_tcp = self.model.fk_frame(q, HAND_FRAME).inverse() * self.model.fk(q)
        T_goal = T_base_cam * T_hand_cam.inverse() * T_hand_tcp
        path = ScrewFollower(self.model, self.planning).follow(q, self.model.fk(q), T_goal, label=label)
        if self.cell is not None:
            if self.cell.joint_line_contact(q, path.q[-1]) is None:
                path = joint_line(q, path.q[-1], path.T_base_start, path.T_base_end, f"{label} (joint move)")
            else:
                contact = path_contact(self.cell, path.q)
                if contact is not None:
                    raise PlanningError(f"{label}: the way there comes too near {contact}")
        stream = JointTrajectory.from_trajectory(time_scale([path], self.model.limits, self.time_scaling))
        result = self.robot.execute(stream)
        if not result.completed:
            if result.fault is not None:
                raise result.fault
            raise PlanningError(f"the move to {label} was stopped before it ended")


def _capture(
    robot: Robot, camera: Camera, model: PandaModel, detector: BoardDetector, settle_s: float
) -> HandEyeSample:
    if settle_s > 0.0:
        time.sleep(settle_s)
    frame = camera.capture()
    q = np.array(robot.state().q, dtype=float)
    return HandEyeSample(q, model.fk_frame(q, HAND_FRAME), detector.detect(frame.color))


def collect_samples(
    robot: Robot,
    camera: Camera,
    model: PandaModel,
    board: BoardSpec,
    T_hand_cam_aim: pin.SE3,
    config: HandEyeConfig = HandEyeConfig(),
    planning: RmrcConfig = RmrcConfig(),
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    cell: CellModel | None = None,
    T_base_board_expected: pin.SE3 | None = None,
    progress=None,
) -> tuple[list[HandEyeSample], list[str]]:
    """Move the camera around the board and take the views (see the module's steps 1-3).

    ``T_hand_cam_aim``: the configured hand-eye, used only to aim the camera.
    ``T_base_board_expected``: where the board is thought to be (the camera first goes
    to the nominal view of it); None: the board must be in view from where the arm is.
    ``progress(i, label, outcome)`` is called after each view, if given.

    Returns the views with a detected board and the reasons the others were skipped.
    Raises :class:`PerceptionError` if the board is not found at the start, the
    robot's :class:`~cvfd.errors.RobotFault` if a move stopped (the calibration stops:
    a fault is never skipped), :class:`CameraError` if the camera gives no frame."""
    detector = BoardDetector(board, camera.intrinsics, config.min_corners)
    mover = _Mover(robot, model, planning, time_scaling, cell)
    if T_base_board_expected is not None:
        T_nominal = view_poses(T_base_board_expected, board, config)[0]
        mover.move_camera(T_nominal, T_hand_cam_aim, "the nominal view of the expected board")
    try:
        first = _capture(robot, camera, model, detector, config.settle_s)
    except PerceptionError as e:
        raise PerceptionError(
            f"hand-eye: the board is not in view at the start ({e}); guide the arm so that the "
            f"camera sees the whole board from about {config.distance_m:.2f} m, then run the "
            "calibration again"
        ) from e
    T_base_board = first.T_base_hand * T_hand_cam_aim * first.observation.T_cam_board
    roll0 = camera_roll_on_board(first.observation.T_cam_board.inverse())
    samples: list[HandEyeSample] = []
    skipped: list[str] = []
    for i, T_base_cam in enumerate(view_poses(T_base_board, board, config, roll0)):
        if len(samples) >= config.n_poses:
            break
        label = f"view {i}"
        try:
            mover.move_camera(T_base_cam, T_hand_cam_aim, label)
            samples.append(_capture(robot, camera, model, detector, config.settle_s))
            outcome = "ok"
        except (PlanningError, PerceptionError, CameraError) as e:
            outcome = f"skipped: {e}"
            skipped.append(f"{label}: {e}")
        if progress is not None:
            progress(i, label, outcome)
    return samples, skipped


def calibrate_hand_eye(
    robot: Robot,
    camera: Camera,
    model: PandaModel,
    board: BoardSpec,
    T_hand_cam_aim: pin.SE3,
    config: HandEyeConfig = HandEyeConfig(),
    planning: RmrcConfig = RmrcConfig(),
    time_scaling: TimeScalingConfig = TimeScalingConfig(),
    cell: CellModel | None = None,
    T_base_board_expected: pin.SE3 | None = None,
    progress=None,
) -> HandEyeResult:
    """The whole calibration: :func:`collect_samples`, then :func:`calibrate_from_samples`.
    ``T_hand_cam_aim`` (the configured hand-eye) aims the camera and is reported as the
    value the result changes; it never enters the solution."""
    t0 = time.perf_counter()
    samples, skipped = collect_samples(
        robot,
        camera,
        model,
        board,
        T_hand_cam_aim,
        config,
        planning,
        time_scaling,
        cell,
        T_base_board_expected,
        progress,
    )
    result = calibrate_from_samples(samples, camera.intrinsics, board, config, tuple(skipped), T_hand_cam_aim)
    return replace(result, elapsed_s=time.perf_counter() - t0)
