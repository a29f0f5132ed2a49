"""Time scaling along the path parameter (ruckig, 1 DoF) and the 1 kHz trajectory check."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest
from ruckig import InputParameter, Result, Ruckig
from ruckig import Trajectory as RuckigTrajectory

from cvfd.errors import PlanningError, TrajectoryLimitError
from cvfd.planning.check import check_command_stream, check_trajectory, path_deviation
from cvfd.planning.limits import CONTROL_PERIOD_S, PANDA_LIMITS, JointLimits
from cvfd.planning.path import JointPath
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.planning.path_rates import derivative_bounds, rest_to_rest_duration
from cvfd.planning.time_law import TimeLaw
from cvfd.planning.timescale import TimeScalingConfig, joint_spline, time_scale
from cvfd.planning.trajectory import Trajectory
from cvfd.screw.batch import ScrewPath
from cvfd.screw.sclerp import sclerp

#: Joint offsets from Q_READY (rad) of a few configurations to move between.
OFFSETS = np.array(
    [
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.4, 0.2, -0.3, 0.3, 0.2, -0.2, 0.5],
        [-0.3, 0.1, 0.2, -0.2, -0.3, 0.3, -0.4],
        [0.1, -0.2, 0.1, 0.1, 0.4, 0.1, 0.2],
    ]
)
WAYPOINTS = 100
#: Joint 7 turn of the screw test paths (rad): well below pi, so ScLERP takes it as is.
JOINT7_TURN = 1.2
#: Bend of the curved test paths: mid-waypoint offset (rad) from the chord.
BEND_RAD = 0.1
SPEED_FACTORS = (1.0, 0.3)
DT = CONTROL_PERIOD_S
#: Numerical zero for the deviation of the joint-7 screw path (m, rad).
SCREW_TOLERANCE = 1e-9
#: A time-optimal rest-to-rest motion of one joint may not be beaten by more than the
#: sampling allows, nor missed by more than the safety margin and rounding do.
OPTIMALITY_BAND = (0.95, 1.10)
#: The tests that compare with the Panda's own limits plan at them (the default is 0.5).
FULL_SPEED = TimeScalingConfig(speed_factor=1.0)


@pytest.fixture(scope="module")
def panda_model() -> PandaModel:
    return PandaModel()


def curved_path(model: PandaModel, q_from, q_to, bend: np.ndarray, m: int = WAYPOINTS, label: str = "") -> JointPath:
    """A parabola in joint space from ``q_from`` to ``q_to`` bulging by ``bend`` midway."""
    s = np.linspace(0.0, 1.0, m)
    q = q_from + s[:, None] * (q_to - q_from) + 4.0 * (s * (1.0 - s))[:, None] * bend
    return JointPath(s, q, model.fk(q[0]), model.fk(q[-1]), label)


def joint7_path(model: PandaModel, q0: np.ndarray, turn: float, s: np.ndarray, label: str = "") -> JointPath:
    """Joint 7 alone, linear in ``s``: the TCP turns about the joint-7 axis, a constant screw."""
    q = np.repeat(q0[None, :], len(s), axis=0)
    q[:, 6] += turn * s
    return JointPath(s, q, model.fk(q[0]), model.fk(q[-1]), label)


def chain(model: PandaModel, n_segments: int, m: int = WAYPOINTS, scale: float = 1.0) -> list[JointPath]:
    """``n_segments`` consecutive curved paths between the OFFSETS configurations."""
    rng = np.random.default_rng(7)
    paths, q = [], Q_READY + scale * OFFSETS[0]
    for i in range(n_segments):
        q_next = Q_READY + scale * OFFSETS[1 + i % (len(OFFSETS) - 1)]
        bend = scale * rng.normal(0.0, BEND_RAD, 7)
        paths.append(curved_path(model, q, q_next, bend, m, label=f"segment {i}"))
        q = q_next
    return paths


def fast_limits(factor: float) -> JointLimits:
    """PANDA_LIMITS with the dynamic limits multiplied by ``factor`` (> 1 allowed)."""
    L = PANDA_LIMITS
    return JointLimits(L.q_min, L.q_max, L.dq_max * factor, L.ddq_max * factor, L.dddq_max * factor)


def assert_within(report, what: str) -> None:
    assert report.ok, f"{what}: {report.summary()}"
    for ratio in (report.max_velocity_ratio, report.max_acceleration_ratio, report.max_jerk_ratio):
        assert ratio <= 1.0, f"{what}: {report.summary()}"


# --------------------------------------------------------------------------- building blocks


def test_closed_form_duration_matches_ruckig():
    """The closed form that ranks candidate path rates is ruckig's time-optimal duration."""
    rng = np.random.default_rng(1)
    otg, inp, out = Ruckig(1), InputParameter(1), RuckigTrajectory(1)
    inp.current_position, inp.target_position = [0.0], [1.0]
    for _ in range(50):
        v, a, j = 10 ** rng.uniform(-1, 2), 10 ** rng.uniform(-1, 3), 10 ** rng.uniform(0, 5)
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = [v], [a], [j]
        assert otg.calculate(inp, out) == Result.Working
        assert rest_to_rest_duration(v, a, j) == pytest.approx(out.duration, rel=1e-9)


def test_a_compressed_time_law_is_the_same_law_run_faster():
    """One law type for every law: ruckig's profile compressed by k reaches every s at
    1/k of the time, with s_d, s_dd, s_ddd grown by k, k^2, k^3."""
    otg, inp, out = Ruckig(1), InputParameter(1), RuckigTrajectory(1)
    inp.current_position, inp.target_position = [0.0], [1.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [2.0], [10.0], [200.0]
    assert otg.calculate(inp, out) == Result.Working
    law = TimeLaw.from_ruckig(out)
    assert law.duration == pytest.approx(out.duration)
    k = 1.7
    fast = law.compressed(k)
    assert fast.duration == pytest.approx(law.duration / k) and fast.capped() is fast
    tau = np.linspace(0.0, law.duration, 301)
    slow_s, slow_sd, slow_sdd, slow_sddd = law.evaluate(tau)
    s, sd, sdd, sddd = fast.evaluate(tau / k)
    np.testing.assert_allclose(s, slow_s, atol=1e-12)
    np.testing.assert_allclose(sd, k * slow_sd, atol=1e-9)
    np.testing.assert_allclose(sdd[1:-1], k**2 * slow_sdd[1:-1], atol=1e-6)
    np.testing.assert_allclose(fast.positions(tau / k), s, atol=1e-12)
    assert np.max(np.abs(sddd)) == pytest.approx(k**3 * np.max(np.abs(slow_sddd)))
    assert TimeLaw.still().positions(np.array([0.0, 1.0]))[0] == 1.0


def test_derivative_bounds_are_the_dense_maxima(panda_model):
    path = chain(panda_model, 1, m=12)[0]
    spline = joint_spline(path)
    bounds = derivative_bounds(spline)
    s = np.linspace(0.0, 1.0, 20001)
    for order, exact in ((1, bounds.d1), (2, bounds.d2), (3, bounds.d3)):
        dense = np.abs(spline(s, order)).max(axis=0)
        assert np.all(dense <= exact * (1 + 1e-9) + 1e-12)
        assert np.allclose(dense, exact, rtol=1e-3, atol=1e-9)


def test_joint7_rotation_is_a_constant_screw(panda_model):
    """FK of the joint-7 path equals ScLERP between its ends: a valid screw reference."""
    s = np.linspace(0.0, 1.0, 11)
    path = joint7_path(panda_model, Q_READY, JOINT7_TURN, s)
    screw = ScrewPath(path.T_base_start, path.T_base_end)  # the checker's closed form of T_base_planned
    for sk, qk, p, quat in zip(s, path.q, screw.positions(s), screw.quaternions(s)):
        T = panda_model.fk(qk)
        T_ref = sclerp(path.T_base_start, path.T_base_end, sk)
        assert np.linalg.norm(pin.log6(T_ref.inverse() * T).vector) < SCREW_TOLERANCE
        T_planned = path.T_base_planned(sk)
        assert np.allclose(p, T_planned.translation, atol=1e-12)
        assert abs(quat @ pin.Quaternion(T_planned.rotation).coeffs()) == pytest.approx(1.0, abs=1e-12)


def test_config_validation():
    for bad in (
        {"speed_factor": 0.0},
        {"speed_factor": 1.5},
        {"safety_margin": 0.0},
        {"max_retries": -1},
        {"parameterisations": ()},
        {"parameterisations": ("path", "time")},
    ):
        with pytest.raises(ValueError):
            TimeScalingConfig(**bad)


# --------------------------------------------------------------------------- limits


@pytest.mark.parametrize("factor", SPEED_FACTORS)
def test_long_and_short_segments_within_limits(panda_model, factor):
    cfg = TimeScalingConfig(speed_factor=factor)
    long_paths = chain(panda_model, 3, m=200)
    short_paths = chain(panda_model, 3, m=5, scale=1e-3)
    for name, paths in (("long", long_paths), ("short", short_paths)):
        traj = time_scale(paths, PANDA_LIMITS, cfg)
        report = check_trajectory(traj, PANDA_LIMITS.scaled(factor, factor, factor))
        assert_within(report, f"{name} segments, speed factor {factor}")
        assert np.all(report.segment_ratios <= 1.0)
        assert traj.duration > 0.0


def test_lower_speed_factor_takes_longer(panda_model):
    paths = chain(panda_model, 4)
    durations = [time_scale(paths, config=TimeScalingConfig(speed_factor=f)).duration for f in (1.0, 0.6, 0.3)]
    assert durations[0] < durations[1] < durations[2]


def test_durations_are_whole_control_periods(panda_model):
    traj = time_scale(chain(panda_model, 3))
    for seg in traj.segments:
        for t in (seg.start_time, seg.duration):
            assert abs(t / DT - round(t / DT)) < 1e-6
    times = traj.uniform_times()
    assert times[-1] == traj.duration
    assert np.all(np.diff(times) > 0.0)  # no duplicated command at the joins


def test_single_joint_motion_is_near_time_optimal(panda_model):
    """Joint 7 alone on a line: the best possible is ruckig's 1-DoF optimum for joint 7."""
    path = joint7_path(panda_model, Q_READY, JOINT7_TURN, np.linspace(0.0, 1.0, WAYPOINTS))
    traj = time_scale([path], config=FULL_SPEED)
    L = PANDA_LIMITS
    optimum = float(rest_to_rest_duration(*(lim[6] / JOINT7_TURN for lim in (L.dq_max, L.ddq_max, L.dddq_max))))
    low, high = OPTIMALITY_BAND
    assert low * optimum <= traj.duration <= high * optimum


# --------------------------------------------------------------------------- the path


def test_starts_and_ends_at_the_path_ends_at_rest(panda_model):
    paths = chain(panda_model, 3)
    traj = time_scale(paths)
    q0, dq0, ddq0 = traj.sample(0.0)
    q1, dq1, ddq1 = traj.sample(traj.duration)
    assert np.allclose(q0, paths[0].q[0], atol=1e-12)
    assert np.allclose(q1, paths[-1].q[-1], atol=1e-12)
    for rest in (dq0, ddq0, dq1, ddq1):
        assert np.allclose(rest, 0.0, atol=1e-9)
    for seg, path in zip(traj.segments, paths):  # every segment starts and ends at rest too
        for t, q_ref in ((seg.start_time, path.q[0]), (seg.end_time, path.q[-1])):
            q, dq, ddq = traj.sample(t)
            assert np.allclose(q, q_ref, atol=1e-9)
            assert np.allclose(dq, 0.0, atol=1e-9) and np.allclose(ddq, 0.0, atol=1e-7)
    times, q, dq, ddq = traj.sample_uniform()
    assert q.shape == dq.shape == ddq.shape == (len(times), 7)


def test_joint7_screw_is_not_left(panda_model):
    """Uneven waypoint spacing in s, two segments back to back: the TCP stays on the screw."""
    s = np.sort(np.r_[0.0, 1.0, np.random.default_rng(3).uniform(0.0, 1.0, 30)])
    first = joint7_path(panda_model, Q_READY, JOINT7_TURN, s, "turn")
    second = joint7_path(panda_model, first.q[-1], -0.5 * JOINT7_TURN, np.linspace(0.0, 1.0, 20), "turn back")
    traj = time_scale([first, second])
    report = check_trajectory(traj, PANDA_LIMITS, panda_model)
    assert_within(report, "joint-7 screw")
    assert report.deviation_samples == report.n_samples
    assert report.max_path_deviation_m < SCREW_TOLERANCE
    assert report.max_path_deviation_rad < SCREW_TOLERANCE
    # s(t) is monotone within each segment and covers [0, 1].
    idx, s_t = traj.sample_s_many(traj.uniform_times())
    for i in range(len(traj.segments)):
        si = s_t[idx == i]
        assert np.all(np.diff(si) >= 0.0)
        assert si[0] == 0.0 and si[-1] == pytest.approx(1.0)
    assert traj.sample_s(traj.duration) == (1, 1.0)


def test_check_sees_a_joint_space_line_leave_the_screw(panda_model):
    """A joint-space line is no screw: the deviation check must say so (with a stride)."""
    q0, q1 = Q_READY + OFFSETS[0], Q_READY + OFFSETS[1]
    s = np.linspace(0.0, 1.0, WAYPOINTS)
    path = JointPath(s, q0 + s[:, None] * (q1 - q0), panda_model.fk(q0), panda_model.fk(q1))
    traj = time_scale([path])
    report = check_trajectory(traj, PANDA_LIMITS, panda_model, deviation_stride=10)
    assert report.max_path_deviation_m > 1e-3
    assert report.deviation_samples < report.n_samples
    # At the ends the TCP is where the screw says, by construction.
    dev_m, dev_rad = path_deviation(traj, panda_model, np.array([0.0, traj.duration]))
    assert np.all(dev_m < 1e-12) and np.all(dev_rad < 1e-7)


# --------------------------------------------------------------------------- the checker


def test_too_fast_trajectory_is_reported(panda_model):
    paths = chain(panda_model, 2)
    too_fast = time_scale(paths, fast_limits(3.0))
    report = check_trajectory(too_fast, PANDA_LIMITS)
    assert not report.ok
    assert max(report.max_velocity_ratio, report.max_acceleration_ratio, report.max_jerk_ratio) > 1.0
    assert "joint" in report.worst and "segment" in report.worst
    assert "VIOLATED" in report.summary()
    with pytest.raises(TrajectoryLimitError, match="limit"):
        report.raise_if_violated()
    check_trajectory(time_scale(paths), PANDA_LIMITS).raise_if_violated()  # the right one passes


def test_hand_made_streams():
    """A stream that jumps is caught; one at rest is fine; one out of range is caught."""
    q = np.repeat(Q_READY[None, :], 50, axis=0)
    assert check_command_stream(q, PANDA_LIMITS).ok
    jump = q.copy()
    jump[25:, 0] += 0.01  # 10 rad/s for one period
    report = check_command_stream(jump, PANDA_LIMITS)
    assert not report.ok and report.max_velocity_ratio > 1.0 and report.worst.startswith("joint 1 ")
    outside = q.copy()
    outside[:, 3] = PANDA_LIMITS.q_max[3] + 0.01
    report = check_command_stream(outside, PANDA_LIMITS)
    assert not report.position_limit_ok and not report.ok and "position" in report.worst


def test_joins_make_no_jerk_spikes(panda_model):
    """The whole stream's peaks are the segments' own: nothing extra at the joins."""
    for dwell in (2, 0):
        traj = time_scale(chain(panda_model, 3), config=TimeScalingConfig(join_dwell_periods=dwell))
        whole = check_trajectory(traj, PANDA_LIMITS)
        alone = [check_trajectory(Trajectory([replace(seg, start_time=0.0)]), PANDA_LIMITS) for seg in traj.segments]
        assert_within(whole, f"dwell {dwell}")
        if dwell:
            assert whole.max_jerk_ratio == pytest.approx(max(r.max_jerk_ratio for r in alone), rel=1e-9)


# --------------------------------------------------------------------------- edge cases


def test_zero_motion_paths(panda_model):
    T = panda_model.fk(Q_READY)
    still = JointPath(np.linspace(0.0, 1.0, 5), np.repeat(Q_READY[None, :], 5, axis=0), T, T, "hold")
    only = time_scale([still])
    assert only.duration == 0.0
    q, dq, _ = only.sample(0.0)
    assert np.allclose(q, Q_READY) and np.allclose(dq, 0.0)
    assert check_trajectory(only, PANDA_LIMITS, panda_model).ok
    moving = curved_path(panda_model, Q_READY, Q_READY + OFFSETS[1], np.zeros(7))
    mixed = time_scale([still, moving, replace(still, q=np.repeat(moving.q[-1:], 5, axis=0))])
    assert [seg.duration == 0.0 for seg in mixed.segments] == [True, False, True]
    assert_within(check_trajectory(mixed, PANDA_LIMITS), "still, moving, still")


def test_bad_input_is_refused(panda_model):
    a = curved_path(panda_model, Q_READY, Q_READY + OFFSETS[1], np.zeros(7))
    b = curved_path(panda_model, Q_READY + OFFSETS[2], Q_READY, np.zeros(7))
    with pytest.raises(PlanningError, match="does not start where"):
        time_scale([a, b])
    with pytest.raises(PlanningError):
        time_scale([])
    q_out = Q_READY.copy()
    q_out[3] = PANDA_LIMITS.q_max[3] + 0.05  # the path itself leaves the joint range
    with pytest.raises(TrajectoryLimitError, match="joint 4 position"):
        time_scale([curved_path(panda_model, Q_READY, q_out, np.zeros(7))])


def test_verification_slows_down_or_names_the_offender(panda_model, monkeypatch):
    """A verification stricter than the plan: retries slow the segments down until it
    passes; without retries the error names segment, joint and quantity."""
    import cvfd.planning.timescale as timescale

    strict = PANDA_LIMITS.scaled(0.8, 0.8, 0.8)
    real_check = timescale.check_trajectory
    monkeypatch.setattr(timescale, "check_trajectory", lambda traj, limits, **kw: real_check(traj, strict, **kw))
    paths = chain(panda_model, 2)
    traj = time_scale(paths, config=FULL_SPEED)
    assert_within(real_check(traj, strict), "after retries")
    with pytest.raises(TrajectoryLimitError, match=r"joint \d (velocity|acceleration|jerk) .* in segment \d"):
        time_scale(paths, config=replace(FULL_SPEED, max_retries=0))


def along(s: np.ndarray) -> np.ndarray:
    """A joint-space line walked 7x faster at its end than at its start, per unit of s."""
    return (s + 2.0 * s**3) / 3.0


def test_arc_length_parameter_speeds_up_a_path_whose_joints_rush_at_one_end(panda_model):
    """Waypoints crowded at the start in joint space: along s, |q'| at the end is 2.3x
    its mean, and one set of path rates must serve the worst; along the joints' arc
    length it is even. Both meet the limits; the faster is kept; s(t) maps back."""
    s = np.linspace(0.0, 1.0, WAYPOINTS)
    q0, q1 = Q_READY + OFFSETS[0], Q_READY + OFFSETS[1]
    path = JointPath(s, q0 + np.outer(along(s), q1 - q0), panda_model.fk(q0), panda_model.fk(q1))
    durations = {}
    rates_only = TimeScalingConfig(topp_law=False)  # the TOPP-RA law follows the curve, whatever its parameter
    for name in ("path", "arc_length"):
        traj = time_scale([path], PANDA_LIMITS, replace(rates_only, parameterisations=(name,)))
        assert_within(check_trajectory(traj, PANDA_LIMITS), name)
        durations[name] = traj.duration
    assert durations["arc_length"] < 0.8 * durations["path"]
    both = time_scale([path], PANDA_LIMITS, replace(rates_only, parameterisations=("path", "arc_length")))
    assert both.duration == pytest.approx(min(durations.values()), abs=DT)
    # The time law runs along the arc length; sample_s gives the path's own s back.
    seg = both.segments[0]
    assert not np.allclose(seg.spline.x, s)
    times = both.uniform_times()
    _, s_t = both.sample_s_many(times)
    q_from_s = q0 + np.outer(along(s_t), q1 - q0)
    np.testing.assert_allclose(both.positions(times), q_from_s, atol=1e-4)
