"""What the Franka backend does to a trajectory before and while it streams (no driver).

- :func:`check_trajectory`: refuse, before anything moves, a trajectory that does
  not start where the arm is (``START_MISMATCH``) or breaks the Panda's limits
  (position, and velocity / acceleration / jerk as 1 kHz finite differences with
  the arm at rest before and after, as libfranka differences position commands;
  the same rule as ``sim_backend``'s reflexes and :mod:`cvfd.planning.check`).
- :func:`command_stream`: the position commands sent, one per 1 ms tick: the
  trajectory's own samples (never re-timed), with the sub-tolerance difference
  between its start and the robot's last desired position ``q_d`` blended out by a
  quintic over the first ``blend_s``: the robot then sees a stream that begins
  exactly at its own command (libfranka rejects a start elsewhere with
  ``joint_position_motion_generator_start_pose_invalid``), and the blend adds at
  most ``1.875 d / blend_s`` rad/s, ``5.78 d / blend_s^2`` rad/s^2 and
  ``60 d / blend_s^3`` rad/s^3 for a difference ``d``: with d <= 1e-3 rad and 0.2 s,
  0.01 rad/s, 0.15 rad/s^2 and 7.5 rad/s^3, far inside the limits.
- :class:`StreamPlayer`: libfranka's motion-generator callback: at each tick it
  returns the precomputed command of the robot's elapsed time (the sum of the
  periods libfranka passes, in ms), so a late tick skips ahead instead of slowing
  the motion down; the last command carries ``motion_finished``.
- :func:`resample_width`: the hand's width, read at a modest rate while teaching,
  interpolated onto the 1 kHz joint timestamps.

The limits are the FER's published ones, :data:`cvfd.hal.limits.PANDA_LIMITS`: the
table the planner plans within.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cvfd.errors import DataError, ReflexError, RobotFault
from cvfd.hal.limits import PANDA_LIMITS
from cvfd.hal.command_stream import StreamViolation, first_violation
from cvfd.hal.types import CONTROL_PERIOD_S, FaultKind, JointTrajectory


def _start_mismatch(q0: np.ndarray, q_now: np.ndarray, tolerance_rad: float) -> RobotFault | None:
    err = np.abs(q0 - q_now)
    if err.max() <= tolerance_rad:
        return None
    j = int(np.argmax(err))
    return ReflexError(
        f"the trajectory starts {err[j]:.4f} rad away from the arm on joint {j + 1} (tolerance {tolerance_rad:g} "
        "rad); nothing moved. Plan it from the robot's current state().q.",
        kind=FaultKind.START_MISMATCH.value,
    )


def _refusal(v: StreamViolation, speed_factor: float, n_commands: int) -> RobotFault:
    """The Panda's refusal of a stream of ``n_commands`` that breaks a limit, in the
    user's terms."""
    t = min(max(v.command, 0), n_commands) * CONTROL_PERIOD_S
    end = " (the trajectory does not end at rest)" if v.command >= n_commands else ""
    if v.kind == FaultKind.JOINT_POSITION_LIMIT:
        return ReflexError(
            f"refused before moving: joint {v.joint + 1} would be commanded to {v.value:.4f} rad, beyond its limit "
            f"{v.limit:.4f} rad, at t = {t:.3f} s of the trajectory. Plan inside the joint limits.",
            kind=v.kind.value,
        )
    return ReflexError(
        f"refused before moving: joint {v.joint + 1} {v.quantity} {abs(v.value):.4g} {v.unit} at t = {t:.3f} s"
        f"{end} exceeds {speed_factor:g} x the Panda's limit {v.limit / speed_factor:g} {v.unit}. Time-scale "
        "the plan within the limits ([time_scaling] speed_factor, at most [hal.franka] max_speed_factor).",
        kind=v.kind.value,
    )


def check_trajectory(
    trajectory: JointTrajectory, q_now: np.ndarray, start_tolerance_rad: float, speed_factor: float = 1.0
) -> RobotFault | None:
    """Why the Panda must not run ``trajectory`` from the measured ``q_now`` (7,) rad, or
    None. The earliest offending command is reported; at a tie position comes before
    velocity, acceleration and jerk. A trajectory sampled at another period than 1 ms
    raises :class:`~cvfd.errors.DataError` (it cannot be streamed as it is)."""
    if abs(trajectory.period_s - CONTROL_PERIOD_S) > 1e-12:
        raise DataError(
            f"the Panda takes a command every {CONTROL_PERIOD_S * 1e3:g} ms; this trajectory is sampled every "
            f"{trajectory.period_s * 1e3:g} ms. Resample it with JointTrajectory.from_trajectory()."
        )
    mismatch = _start_mismatch(trajectory.q[0], np.asarray(q_now, dtype=float), start_tolerance_rad)
    if mismatch is not None:
        return mismatch
    f = speed_factor
    violation = first_violation(trajectory.q, PANDA_LIMITS.scaled(f, f, f), 1.0 / CONTROL_PERIOD_S)
    return None if violation is None else _refusal(violation, f, len(trajectory.q))


def _quintic_fade(n: int, blend_samples: int) -> np.ndarray:
    """(n,) weights from 1 down to 0 over the first ``blend_samples`` samples, with zero
    first and second derivatives at both ends (1 - smoothstep of order 5)."""
    s = np.clip(np.arange(n) / max(blend_samples, 1), 0.0, 1.0)
    return 1.0 - s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


def command_stream(trajectory: JointTrajectory, q_desired_now: np.ndarray, blend_s: float) -> np.ndarray:
    """(K, 7) position commands (rad), one per 1 ms tick: ``trajectory.q`` with the
    difference ``q_desired_now - q[0]`` added and faded out over ``blend_s`` (module
    doc; over the whole trajectory if it is shorter), so that command 0 equals the
    robot's own last desired position and the last one the trajectory's."""
    offset = np.asarray(q_desired_now, dtype=float) - trajectory.q[0]
    n = len(trajectory.q)
    fade = _quintic_fade(n, min(int(round(blend_s / CONTROL_PERIOD_S)), n - 1))
    return trajectory.q + fade[:, None] * offset[None, :]


class StreamPlayer:
    """libfranka's joint-position motion-generator callback over precomputed commands.

    Parameters
    ----------
    commands : sequence
        The driver's command objects (``JointPositions``), one per 1 ms tick; the last
        one has ``motion_finished`` set (:func:`driver_commands`).

    ``player(robot_state, period)`` returns the command of the robot's elapsed time:
    the sum of ``period.to_msec()`` since the first call (0 on it), clamped to the
    last. ``index`` is the last command returned (-1 before the first call);
    ``state`` the last robot state libfranka passed (None before the first call);
    ``contact_index``: the first index at which the state's ``cartesian_contact`` flags
    said the robot felt a contact (None: it felt none).
    """

    def __init__(self, commands):
        if not len(commands):
            raise DataError("an empty command stream cannot be played")
        self._commands = commands
        self._last = len(commands) - 1
        self._elapsed_ms = 0
        self.index = -1
        self.state = None
        self.contact_index: int | None = None

    def __call__(self, robot_state, period):
        self.state = robot_state
        self._elapsed_ms += int(period.to_msec())
        self.index = min(self._elapsed_ms, self._last)
        if self.contact_index is None and any(getattr(robot_state, "cartesian_contact", ())):
            self.contact_index = self.index
        return self._commands[self.index]


def driver_commands(commands_q: np.ndarray, joint_positions_type) -> list:
    """The driver's command objects of a (K, 7) stream: ``joint_positions_type(row)`` for
    each row (libfranka's ``JointPositions``), the last with ``motion_finished = True``.
    Built once before the motion so that each 1 ms tick only looks one up."""
    out = [joint_positions_type(row) for row in np.asarray(commands_q, dtype=float).tolist()]
    out[-1].motion_finished = True
    return out


@dataclass(frozen=True)
class WidthSamples:
    """Gripper widths ``width_m`` (n,) m read at times ``t_s`` (n,) s of the robot's clock."""

    t_s: np.ndarray
    width_m: np.ndarray


def resample_width(t_joint_s: np.ndarray, samples: WidthSamples) -> np.ndarray | None:
    """The gripper width at each joint timestamp ``t_joint_s`` (N,) s: linear
    interpolation between the samples, held constant before the first and after the
    last; None if there are no samples. Samples need not be sorted; repeated times
    keep their mean."""
    t = np.asarray(samples.t_s, dtype=float)
    w = np.asarray(samples.width_m, dtype=float)
    if t.size == 0:
        return None
    order = np.argsort(t, kind="stable")
    t, w = t[order], w[order]
    unique_t, inverse = np.unique(t, return_inverse=True)
    mean_w = np.bincount(inverse, weights=w) / np.bincount(inverse)
    return np.interp(np.asarray(t_joint_s, dtype=float), unique_t, mean_w)
