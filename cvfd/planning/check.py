"""Validation of a joint trajectory the way a 1 kHz controller sees it.

The positions are sampled at ``rate_hz`` exactly like the commands a real-time
controller receives (``t = 0, 1/rate, 2/rate, ...``, the last one on the end), with the
robot at rest before and after; velocity, acceleration and jerk are the first, second
and third finite differences of those position commands, as libfranka's
discontinuity checks compute them. The whole stream is differenced in one piece, so
the joins of back-to-back segments (at rest, same angles) produce no spikes.

With a robot model, the check also measures how far the TCP leaves the planned
screws: for each sample, ``model.fk(q(t))`` against the segment's
``T_base_planned(s(t))``, in position (m) and rotation angle (rad). The deviation is
reported, not judged (:attr:`TrajectoryReport.ok` is about the limits): what is close
enough depends on the task, so the caller decides.

:func:`check_command_stream` checks any stream of position commands (a recording, a
hand-made stream); :func:`check_trajectory` a :class:`~cvfd.planning.trajectory.Trajectory`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from cvfd.errors import TrajectoryLimitError
from cvfd.hal.command_stream import REST_PADDING, padded_differences
from cvfd.planning.limits import CONTROL_PERIOD_S, JointLimits
from cvfd.screw.batch import ScrewPath, quat_multiply

if TYPE_CHECKING:
    from cvfd.planning.robot_model import PandaModel
    from cvfd.planning.trajectory import Trajectory

#: Default command rate (Hz): the Panda's real-time interface.
DEFAULT_RATE_HZ = 1.0 / CONTROL_PERIOD_S
#: Quantities in the order of the per-segment ratio columns.
QUANTITIES = ("velocity", "acceleration", "jerk")
_UNITS = {"position": "rad", "velocity": "rad/s", "acceleration": "rad/s^2", "jerk": "rad/s^3"}


@dataclass
class TrajectoryReport:
    """What :func:`check_trajectory` found.

    Attributes
    ----------
    rate_hz : float
        Sampling rate of the command stream (Hz).
    n_samples : int
        Position commands checked (without the rest padding).
    duration_s : float
    peak_velocity, peak_acceleration, peak_jerk : ndarray (n,)
        Largest finite-difference magnitude per joint (rad/s, rad/s^2, rad/s^3).
    max_velocity_ratio, max_acceleration_ratio, max_jerk_ratio : float
        Largest ``peak / limit`` over the joints; <= 1 is within the limits.
    position_limit_ok : bool
        Every command within ``[q_min, q_max]``.
    min_position_margin_rad : float
        Smallest distance of a command to its position limit (negative: outside).
    segment_ratios : ndarray (N, 3)
        Per segment the largest velocity, acceleration and jerk ratio (columns in
        :data:`QUANTITIES` order); a difference belongs to the segment that holds the
        middle of its stencil. Empty (0, 3) for a bare sample stream.
    max_path_deviation_m, max_path_deviation_rad : float
        Largest TCP distance from the planned screw, position (m) and rotation angle
        (rad); NaN when no model was given.
    deviation_samples : int
        Samples the deviation was measured on (0 without a model).
    worst : str
        The worst offender (the largest ratio, or a position outside the range), for
        people: quantity, joint (1-based), value, limit, time, segment.
    """

    rate_hz: float
    n_samples: int
    duration_s: float
    peak_velocity: np.ndarray
    peak_acceleration: np.ndarray
    peak_jerk: np.ndarray
    max_velocity_ratio: float
    max_acceleration_ratio: float
    max_jerk_ratio: float
    position_limit_ok: bool
    min_position_margin_rad: float
    segment_ratios: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    max_path_deviation_m: float = float("nan")
    max_path_deviation_rad: float = float("nan")
    deviation_samples: int = 0
    worst: str = ""

    @property
    def ok(self) -> bool:
        """All velocity, acceleration and jerk ratios <= 1 and positions in range."""
        return (
            self.position_limit_ok
            and self.max_velocity_ratio <= 1.0
            and self.max_acceleration_ratio <= 1.0
            and self.max_jerk_ratio <= 1.0
        )

    def summary(self) -> str:
        """One line for people."""
        verdict = "ok" if self.ok else "VIOLATED"
        line = (
            f"{verdict}: {self.duration_s:.3f} s, {self.n_samples} commands at {self.rate_hz:g} Hz; "
            f"peak/limit velocity {self.max_velocity_ratio:.2f}, acceleration {self.max_acceleration_ratio:.2f}, "
            f"jerk {self.max_jerk_ratio:.2f}; positions {'in range' if self.position_limit_ok else 'OUT OF RANGE'}"
        )
        if self.deviation_samples:
            line += (
                f"; off the screw by at most {self.max_path_deviation_m * 1e3:.3f} mm, "
                f"{np.degrees(self.max_path_deviation_rad):.4f} deg"
            )
        if not self.ok:
            line += f"; worst: {self.worst}"
        return line

    def raise_if_violated(self) -> None:
        """Raise :class:`TrajectoryLimitError` unless :attr:`ok`."""
        if not self.ok:
            raise TrajectoryLimitError(
                f"the trajectory breaks the robot's limits: {self.worst}. Nothing was sent to the robot; "
                "plan it again with a lower speed factor, or check the path."
            )


# --------------------------------------------------------------------------- streams


def finite_differences(q: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Backward differences of position commands ``q`` (K, n) at ``rate_hz``:
    velocity (K-1, n), acceleration (K-2, n), jerk (K-3, n)."""
    dq = np.diff(q, axis=0) * rate_hz
    ddq = np.diff(dq, axis=0) * rate_hz
    dddq = np.diff(ddq, axis=0) * rate_hz
    return dq, ddq, dddq


def _normalised_differences(q: np.ndarray, limits: JointLimits, rate_hz: float) -> list[np.ndarray]:
    """``|finite difference| / limit`` of velocity, acceleration, jerk, joint-major
    (n, K') each (see :func:`cvfd.hal.command_stream.padded_differences`); scaled in place, one pass each."""
    out = padded_differences(q, None)
    for i, (d, cap) in enumerate(zip(out, _caps(limits))):
        np.abs(d, out=d)
        d *= (rate_hz ** (i + 1) / cap)[:, None]
    return out


def _caps(limits: JointLimits) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return limits.dq_max, limits.ddq_max, limits.dddq_max


def peak_ratios(q: np.ndarray, limits: JointLimits, rate_hz: float = DEFAULT_RATE_HZ) -> np.ndarray:
    """Largest velocity, acceleration and jerk ratio to ``limits`` (3,) of the position
    commands ``q`` (K, n) at ``rate_hz``, robot at rest before and after."""
    normalised = _normalised_differences(np.atleast_2d(np.asarray(q, dtype=float)), limits, rate_hz)
    return np.array([r.max() for r in normalised])


def _stencil_centres(times: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time of the middle of each velocity, acceleration and jerk stencil, given the
    command times (K,); the padding extends them by whole periods."""
    dt = 1.0 / rate_hz
    pad = np.arange(1, REST_PADDING + 1) * dt
    t = np.concatenate([times[0] - pad[::-1], times, times[-1] + pad])
    return (t[1:] + t[:-1]) / 2.0, t[1:-1], (t[3:] + t[2:-1] + t[1:-2] + t[:-3]) / 4.0


def _describe(quantity: str, joint: int, value: float, limit: float, time_s: float, where: str) -> str:
    unit = _UNITS[quantity]
    return (
        f"joint {joint + 1} {quantity} {value:.4g} {unit} against a limit of {limit:.4g} {unit} "
        f"({abs(value) / limit:.2f} x) at t = {time_s:.3f} s{where}"
    )


def check_command_stream(
    q: np.ndarray, limits: JointLimits, rate_hz: float = DEFAULT_RATE_HZ, times: np.ndarray | None = None
) -> TrajectoryReport:
    """Check a stream of position commands ``q`` (K, n), rad, at ``rate_hz``.

    ``times`` (K,) are only used to say when the worst offender happens (default
    ``k / rate_hz``). The robot is taken to rest at ``q[0]`` before and at ``q[-1]``
    after the stream.
    """
    q = np.atleast_2d(np.asarray(q, dtype=float))
    if times is None:
        times = np.arange(len(q)) / rate_hz
    report, _ = _stream_report(q, np.asarray(times, dtype=float), limits, rate_hz, lambda t: "")
    return report


def _stream_report(q, times, limits, rate_hz, where) -> tuple[TrajectoryReport, list[np.ndarray]]:
    """The report of a command stream and its joint-major finite differences divided
    by their limits (``|d| / limit``, (n, K') each: computed once, used thrice)."""
    normalised = _normalised_differences(q, limits, rate_hz)
    joint_ratios = [r.max(axis=1) for r in normalised]
    peaks = [r * cap for r, cap in zip(joint_ratios, _caps(limits))]
    ratios = [float(r.max()) for r in joint_ratios]
    margin = float(min(np.min(q.min(axis=0) - limits.q_min), np.min(limits.q_max - q.max(axis=0))))
    report = TrajectoryReport(
        rate_hz=rate_hz,
        n_samples=len(q),
        duration_s=float(times[-1] - times[0]),
        peak_velocity=peaks[0],
        peak_acceleration=peaks[1],
        peak_jerk=peaks[2],
        max_velocity_ratio=ratios[0],
        max_acceleration_ratio=ratios[1],
        max_jerk_ratio=ratios[2],
        position_limit_ok=margin >= 0.0,
        min_position_margin_rad=margin,
    )
    report.worst = _worst_offender(q, times, normalised, limits, rate_hz, report, where)
    return report, normalised


def _worst_offender(q, times, normalised, limits, rate_hz, report, where) -> str:
    """Text for the worst offender: a position outside its range first, else the
    largest ratio (``normalised``: the ``|d| / limit`` arrays, (n, K') each).
    ``where(t)`` names the segment at time ``t``."""
    if not report.position_limit_ok:
        outside = np.maximum(limits.q_min - q, q - limits.q_max)  # > 0 outside
        k, j = np.unravel_index(np.argmax(outside), outside.shape)
        limit = limits.q_min[j] if q[k, j] < limits.q_min[j] else limits.q_max[j]
        t = float(times[k])
        return f"joint {j + 1} position {q[k, j]:.4f} rad beyond its limit {limit:.4f} rad at t = {t:.3f} s{where(t)}"
    ratios = [report.max_velocity_ratio, report.max_acceleration_ratio, report.max_jerk_ratio]
    which = int(np.argmax(ratios))
    r = normalised[which]  # (n, K')
    cap = _caps(limits)[which]
    j, k = np.unravel_index(np.argmax(r), r.shape)
    t = float(_stencil_centres(times, rate_hz)[which][k])
    return _describe(QUANTITIES[which], int(j), float(r[j, k] * cap[j]), float(cap[j]), t, where(t))


def _per_segment_max(values: np.ndarray, centres: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Largest of ``values`` (K',) per segment, (N,), a value belonging to the segment
    whose time span holds its stencil centre (sorted, (K',)); segments start at
    ``starts`` (N,), a centre on a start belongs to the segment that starts there (as in
    ``Trajectory.locate``); what lies before the first start belongs to the first."""
    first = np.searchsorted(centres, starts, side="left")
    first[0] = 0
    last = np.r_[first[1:], len(values)]
    out = np.zeros(len(starts))
    owns = last > first  # zero-duration segments own no samples
    out[owns] = np.maximum.reduceat(values, first[owns])
    return out


# --------------------------------------------------------------------------- trajectories


def check_trajectory(
    traj: "Trajectory",
    limits: JointLimits,
    model: "PandaModel | None" = None,
    rate_hz: float = DEFAULT_RATE_HZ,
    deviation_stride: int = 1,
) -> TrajectoryReport:
    """Check a time-scaled trajectory as a ``rate_hz`` controller would execute it.

    Parameters
    ----------
    traj : Trajectory
    limits : JointLimits
        The limits to hold (the robot's, or speed-scaled ones).
    model : PandaModel, optional
        If given, the TCP deviation from the planned screws is measured as well
        (one forward kinematics per measured sample: about 4 us a sample, 40 ms for
        a 10 s trajectory at 1 kHz; see ``deviation_stride``).
    rate_hz : float
        Command rate (Hz), 1 kHz for the Panda.
    deviation_stride : int
        Measure the deviation on every ``deviation_stride``-th command only (plus the
        last); 1 measures all. The limits are always checked on every command.

    Returns
    -------
    TrajectoryReport
    """
    if deviation_stride < 1:
        raise ValueError(f"deviation_stride must be >= 1, got {deviation_stride}")
    times = traj.uniform_times(1.0 / rate_hz)
    q = traj.positions(times)

    def where(t: float) -> str:
        i = int(traj.locate(np.array([t]))[0][0])
        return f" in segment {i} {traj.segments[i].label!r}"

    report, normalised = _stream_report(q, times, limits, rate_hz, where)
    centres = _stencil_centres(times, rate_hz)
    report.segment_ratios = np.stack(
        [_per_segment_max(r.max(axis=0), tc, traj.segment_start_times) for r, tc in zip(normalised, centres)],
        axis=1,
    )
    if model is not None:
        keep = np.unique(np.r_[np.arange(0, len(times), deviation_stride), len(times) - 1])
        dev_m, dev_rad = path_deviation(traj, model, times[keep], q[keep])
        report.max_path_deviation_m = float(dev_m.max())
        report.max_path_deviation_rad = float(dev_rad.max())
        report.deviation_samples = len(keep)
    return report


def path_deviation(
    traj: "Trajectory", model: "PandaModel", times: np.ndarray, q: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """TCP distance from the planned screw at each time (K,): position (m) and rotation
    angle (rad), each (K,); 0 on joint-space segments (``path.on_screw`` false). The planned pose is the segment's ``T_base_planned(s(t))``,
    evaluated in closed form (:class:`cvfd.screw.batch.ScrewPath`, same formula)."""
    times = np.asarray(times, dtype=float)
    if q is None:
        q = traj.positions(times)
    idx, s = traj.sample_s_many(times)
    p_fk = np.empty((len(times), 3))
    R_fk = np.empty((len(times), 3, 3))
    for k, qk in enumerate(q):
        T = model.fk(qk)
        p_fk[k] = T.translation
        R_fk[k] = T.rotation
    quat_fk = Rotation.from_matrix(R_fk).as_quat()  # [qx, qy, qz, qw], one call for all
    p_plan = np.empty_like(p_fk)
    quat_plan = np.empty_like(quat_fk)
    for i in np.unique(idx):
        mask = idx == i
        seg = traj.segments[i].path
        screw = ScrewPath(seg.T_base_start, seg.T_base_end)
        p_plan[mask] = screw.positions(s[mask])
        quat_plan[mask] = screw.quaternions(s[mask])
    dev_m = np.linalg.norm(p_fk - p_plan, axis=1)
    # Angle of the relative rotation conj(planned) * fk: 2 atan2(|vector|, |scalar|) is
    # accurate near zero, unlike an arccos of the dot product.
    rel = quat_multiply(quat_plan * np.array([-1.0, -1.0, -1.0, 1.0]), quat_fk)
    dev_rad = 2.0 * np.arctan2(np.linalg.norm(rel[:, :3], axis=1), np.abs(rel[:, 3]))
    # Joint-space moves follow no screw: nothing to deviate from.
    free = np.array([not traj.segments[i].path.on_screw for i in idx], dtype=bool)
    dev_m[free] = 0.0
    dev_rad[free] = 0.0
    return dev_m, dev_rad
