"""Explicit input and output objects of the HAL (SI units; arrays documented by shape).

Joint vectors are (7,) in rad / rad/s, ordered panda_joint1..7. Images are row-major
``(height, width, ...)``; colour is RGB ``uint8``; depth is metres ``float32`` aligned to
the colour image, 0 where the sensor has no depth.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from cvfd.errors import DataError, RobotFault

#: The Panda's control period (s): commands stream at 1 kHz.
CONTROL_PERIOD_S = 0.001


class RobotMode(str, enum.Enum):
    IDLE = "idle"
    MOVING = "moving"
    GUIDING = "guiding"
    REFLEX = "reflex"  # stopped by a reflex; needs recover()
    USER_STOP = "user_stop"  # user stop engaged; released by the person, then recover()
    OFFLINE = "offline"  # no connection


class FaultKind(str, enum.Enum):
    """Why the robot stopped, in the terms of libfranka's reflexes and errors."""

    JOINT_POSITION_LIMIT = "joint_position_limit"
    JOINT_VELOCITY_LIMIT = "joint_velocity_limit"
    JOINT_ACCELERATION_DISCONTINUITY = "joint_acceleration_discontinuity"
    JOINT_JERK_DISCONTINUITY = "joint_jerk_discontinuity"
    START_MISMATCH = "start_mismatch"  # trajectory does not start where the arm is
    COLLISION = "collision"
    COMMUNICATION = "communication"
    USER_STOP = "user_stop"
    NOT_READY = "not_ready"  # a command in the wrong mode (e.g. moving while in reflex)


@dataclass(frozen=True)
class JointState:
    """``t_s`` (s, robot clock), ``q`` (7,) rad, ``dq`` (7,) rad/s, the robot's mode."""

    t_s: float
    q: np.ndarray
    dq: np.ndarray
    mode: RobotMode


@dataclass(frozen=True)
class JointTrajectory:
    """Time-stamped joint commands at the control rate.

    ``times`` (K,) s from 0, spaced ``period_s``; ``q`` (K, 7) rad; ``dq`` (K, 7) rad/s.
    The arm must be at ``q[0]`` (at rest) when it starts."""

    times: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    period_s: float = CONTROL_PERIOD_S

    def __post_init__(self) -> None:
        t, q, dq = (np.asarray(a, dtype=float) for a in (self.times, self.q, self.dq))
        if t.ndim != 1 or len(t) < 1 or q.shape != (len(t), 7) or dq.shape != q.shape:
            raise DataError(
                f"joint trajectory: times (K,), q and dq (K, 7) expected, got {t.shape}, {q.shape}, {dq.shape}"
            )
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
            raise DataError("joint trajectory: contains NaN or infinity")
        if len(t) > 1 and not np.allclose(np.diff(t), self.period_s, atol=1e-9):
            raise DataError(f"joint trajectory: samples must be {self.period_s * 1e3:g} ms apart")
        for name, a in (("times", t), ("q", q), ("dq", dq)):
            object.__setattr__(self, name, a)

    @property
    def duration_s(self) -> float:
        return float(self.times[-1] - self.times[0])

    @classmethod
    def from_trajectory(cls, trajectory, period_s: float = CONTROL_PERIOD_S) -> "JointTrajectory":
        """Command stream of a :class:`cvfd.planning.trajectory.Trajectory`."""
        times, q, dq, _ = trajectory.sample_uniform(period_s)
        return cls(times=times, q=q, dq=dq, period_s=period_s)


@dataclass(frozen=True)
class ExecutionResult:
    """Outcome of :meth:`Robot.execute`: ``completed`` or stopped by ``fault``;
    ``executed_s`` of the trajectory ran; ``q_end`` (7,) where the arm stopped;
    ``contact_at_s``: when into the trajectory (s) the robot first felt a contact below
    its reflex thresholds (libfranka's ``cartesian_contact``: something touched what the
    hand holds, or the hand), None if it felt none."""

    completed: bool
    executed_s: float
    q_end: np.ndarray
    fault: RobotFault | None = None
    contact_at_s: float | None = None


@dataclass(frozen=True)
class GuidingRecording:
    """The joint stream recorded in guiding mode: ``t`` (N,) s from 0, ``q`` (N, 7) rad,
    ``gripper_width_m`` (N,) sampled alongside, or None if no gripper was attached."""

    t: np.ndarray
    q: np.ndarray
    gripper_width_m: np.ndarray | None = None


@dataclass(frozen=True)
class GraspResult:
    """``held``: something is between the fingers at a width within the tolerances;
    ``width_m``: where the fingers stopped."""

    held: bool
    width_m: float


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the colour stream (depth is aligned to it).

    ``width``, ``height`` pixels; ``fx``, ``fy`` focal lengths and ``cx``, ``cy`` principal
    point in pixels, with pixel centres at integer coordinates (OpenCV's convention);
    ``distortion``: Brown-Conrady coefficients ``[k1, k2, p1, p2, k3]`` (zeros: none)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> np.ndarray:
        """3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) ``[u, v]`` of points (N, 3) in the camera frame (m;
        x right, y down, z forward), ignoring distortion."""
        p = np.atleast_2d(p_cam)
        return np.column_stack([self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy])


@dataclass(frozen=True)
class RgbdFrame:
    """One capture: ``color`` (H, W, 3) uint8 RGB, ``depth_m`` (H, W) float32 aligned to
    colour (0 = no depth), ``t_s`` capture time (s, the camera's clock), intrinsics."""

    t_s: float
    color: np.ndarray
    depth_m: np.ndarray
    intrinsics: CameraIntrinsics
