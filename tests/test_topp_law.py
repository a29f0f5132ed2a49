"""The TOPP-RA time law smoothed to the jerk limit (cvfd.planning.topp_law) and its use
as a candidate of the time scaling."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import toppra.algorithm

import cvfd.planning.timescale as timescale
from cvfd.errors import PlanningError
from cvfd.bench.optimal import motion_optimal_duration
from cvfd.planning.check import check_trajectory, peak_ratios
from cvfd.planning.group_law import segment_commands
from cvfd.planning.limits import CONTROL_PERIOD_S, PANDA_LIMITS
from cvfd.planning.path import JointPath
from cvfd.planning.robot_model import Q_READY
from cvfd.planning.time_law import TimeLaw
from cvfd.planning.timescale import TimeScalingConfig, joint_spline, time_scale
from cvfd.planning.topp_law import even_grid, optimal_speeds, smoothed_law, smoothing_window, topp_law

SPEED_FACTOR = 0.5
LIMITS = PANDA_LIMITS.scaled(SPEED_FACTOR, SPEED_FACTOR, SPEED_FACTOR)
GRIDPOINTS = 100
JERK_SHARE = 0.8


def curved(m: int = 60) -> JointPath:
    """Several joints along curves whose speed per unit of s varies 5x along the path, as
    on a constrained screw bent low over the lowest slots."""
    s = np.linspace(0.0, 1.0, m)
    u = s + 1.5 * s**4
    u /= u[-1]
    q = np.array(Q_READY, dtype=float) + np.outer(u, [0.5, 0.3, -0.2, 0.6, 0.1, -0.4, 0.9])
    q[:, 1] += 0.2 * np.sin(np.pi * u)
    q[:, 3] -= 0.15 * np.sin(2.0 * np.pi * u)
    return JointPath(s=s, q=q, T_base_start=pin.SE3.Identity(), T_base_end=pin.SE3.Identity(), label="curved")


def _law(path: JointPath) -> tuple[TimeLaw, float]:
    spline = joint_spline(path, "arc_length", LIMITS.dq_max)
    s, sd = optimal_speeds(spline, LIMITS.dq_max, LIMITS.ddq_max, GRIDPOINTS)
    window = smoothing_window(spline, s, sd, LIMITS.dddq_max, JERK_SHARE)
    return smoothed_law(s, sd, window), window


def test_even_grid_is_denser_where_the_joints_move_fast() -> None:
    path = curved()
    spline = joint_spline(path, "path")  # along s the joints move 5x faster at the end
    grid = even_grid(spline, LIMITS.dq_max, 100)
    assert grid[0] == 0.0 and grid[-1] == 1.0 and np.all(np.diff(grid) > 0.0)
    steps = np.diff(grid)
    assert steps[-10:].mean() < 0.4 * steps[:10].mean()
    # even in the joints' arc length, within the dense sampling's resolution
    travel = np.linalg.norm(np.diff(spline(grid), axis=0) / LIMITS.dq_max, axis=1)
    assert travel.max() < 1.1 * travel.min()


def test_smoothed_law_is_continuous_from_rest_to_rest_and_never_backwards() -> None:
    law, window = _law(curved())
    # C2 at every phase boundary: the value each phase starts with is where the one
    # before it ends (the mid-phase jerk, not the rounded shifted breakpoints)
    h = np.diff(np.r_[law.phase_start, law.duration])[:-1]
    j, a, v, p = law.jerk[:-1], law.sdd0[:-1], law.sd0[:-1], law.s0[:-1]
    np.testing.assert_allclose(p + h * (v + h * (a / 2.0 + h * j / 6.0)), law.s0[1:], atol=1e-10)
    np.testing.assert_allclose(v + h * (a + h * j / 2.0), law.sd0[1:], atol=1e-8)
    np.testing.assert_allclose(a + h * j, law.sdd0[1:], atol=1e-6)
    s, sd, sdd, _ = law.evaluate(np.linspace(0.0, law.duration, 20_001))
    assert s[0] == 0.0 and sd[0] == 0.0 and sdd[0] == 0.0
    end = law.phase_start[-1], law.duration
    last = law.s0[-1], law.sd0[-1], law.sdd0[-1], law.jerk[-1]
    hh = end[1] - end[0]
    assert last[0] + hh * (last[1] + hh * (last[2] / 2.0 + hh * last[3] / 6.0)) == pytest.approx(1.0, abs=1e-9)
    assert last[1] + hh * (last[2] + hh * last[3] / 2.0) == pytest.approx(0.0, abs=1e-6)
    assert np.all(np.diff(s) >= -1e-12) and sd.min() >= -1e-9
    assert 0.0 < window < 0.05


def test_smoothing_keeps_the_jerk_of_the_acceleration_jumps_within_its_share() -> None:
    path = curved()
    spline = joint_spline(path, "arc_length", LIMITS.dq_max)
    law, _ = _law(path)
    mid = 0.5 * (law.phase_start + np.r_[law.phase_start[1:], law.duration])
    s_mid = law.positions(mid)
    # the s_ddd term of the chain rule, q' s_ddd, on every phase
    term = np.abs(spline(s_mid, 1) * law.jerk[:, None])
    assert np.max(term / LIMITS.dddq_max) <= JERK_SHARE * 1.05


def test_topp_law_candidate_is_near_the_optimum_and_within_the_limits() -> None:
    path = curved()
    config = TimeScalingConfig(speed_factor=SPEED_FACTOR)
    with_topp = time_scale([path], PANDA_LIMITS, config)
    without = time_scale(
        [path], PANDA_LIMITS, replace(config, topp_law=False, parameterisations=("path", "arc_length"))
    )
    assert isinstance(with_topp.segments[0].rates, TimeLaw)
    report = check_trajectory(
        with_topp, PANDA_LIMITS.scaled(SPEED_FACTOR, SPEED_FACTOR, SPEED_FACTOR), rate_hz=1.0 / CONTROL_PERIOD_S
    )
    assert report.ok, report.summary()
    optimum = motion_optimal_duration(with_topp, PANDA_LIMITS, SPEED_FACTOR)
    # the 0.98 margin alone costs 1 / sqrt(0.98) = 1.010 where acceleration bounds the law
    assert with_topp.duration < 1.08 * optimum
    assert with_topp.duration < 0.92 * without.duration
    # the same path: the joints pass its waypoints in order
    _, s_t = with_topp.sample_s_many(with_topp.uniform_times())
    assert s_t[0] == 0.0 and s_t[-1] == pytest.approx(1.0) and np.all(np.diff(s_t) >= -1e-12)


def test_a_law_broken_at_1khz_is_refused_and_the_single_law_kept(monkeypatch: pytest.MonkeyPatch) -> None:
    """A law with a jump in it measures far over the limits whatever it is slowed by; it
    must be dropped, not stretched without end."""
    path = curved()

    def broken(*args, **kwargs) -> TimeLaw:
        law = topp_law(*args, **kwargs)
        s0 = law.s0.copy()
        s0[len(s0) // 2 :] += 1e-3  # a step of the path parameter halfway
        return replace(law, s0=s0)

    monkeypatch.setattr(timescale, "topp_law", broken)
    traj = time_scale([path], PANDA_LIMITS, TimeScalingConfig(speed_factor=SPEED_FACTOR))
    assert not isinstance(traj.segments[0].rates, TimeLaw)
    assert check_trajectory(traj, PANDA_LIMITS.scaled(SPEED_FACTOR, SPEED_FACTOR, SPEED_FACTOR)).ok


def test_toppra_failure_is_a_planning_error(monkeypatch: pytest.MonkeyPatch) -> None:
    path = curved()
    spline = joint_spline(path, "arc_length", LIMITS.dq_max)
    monkeypatch.setattr(toppra.algorithm.TOPPRA, "compute_parameterization", lambda self, *args, **kwargs: None)
    with pytest.raises(PlanningError, match="toppra found no parameterisation"):
        optimal_speeds(spline, LIMITS.dq_max, LIMITS.ddq_max, GRIDPOINTS)
    # and the time scaling goes on without it
    traj = time_scale([path], PANDA_LIMITS, TimeScalingConfig(speed_factor=SPEED_FACTOR))
    assert not isinstance(traj.segments[0].rates, TimeLaw)


@pytest.mark.parametrize(
    "options",
    [
        {"topp_gridpoints": 5},
        {"topp_gridpoints": 20.5},
        {"topp_jerk_share": 0.0},
        {"topp_jerk_share": 1.5},
        {"topp_law": "yes"},
    ],
)
def test_config_rejects_topp_options_that_cannot_work(options: dict) -> None:
    with pytest.raises(ValueError, match="topp"):
        TimeScalingConfig(**options)


def test_a_straight_joint_line_keeps_the_single_law_without_asking_toppra(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []

    def counted(*args, **kwargs) -> TimeLaw:
        calls.append(1)
        return topp_law(*args, **kwargs)

    monkeypatch.setattr(timescale, "topp_law", counted)
    s = np.linspace(0.0, 1.0, 30)
    q = np.array(Q_READY) + np.outer(s, [0.6, -0.3, 0.2, 0.5, -0.1, 0.4, 0.8])
    line = JointPath(s=s, q=q, T_base_start=pin.SE3.Identity(), T_base_end=pin.SE3.Identity(), label="line")
    traj = time_scale([line], PANDA_LIMITS, TimeScalingConfig(speed_factor=SPEED_FACTOR))
    assert not calls and not isinstance(traj.segments[0].rates, TimeLaw)
    time_scale([curved()], PANDA_LIMITS, TimeScalingConfig(speed_factor=SPEED_FACTOR))
    assert calls  # a curve is worth it


def _harvest_segment(name: str) -> JointPath:
    """A segment of a harvest planned on the default panel (slot (2, 4)'s way to the tray,
    slot (3, 3)'s last screw into the slot and first out of it), at the Franka's limits."""
    data = np.load(Path(__file__).parent / "data" / "harvest_segments_default.npz")
    T_unknown = pin.SE3.Identity()  # the TCP poses play no part in time scaling
    return JointPath(s=data[f"{name}_s"], q=data[f"{name}_q"], T_base_start=T_unknown, T_base_end=T_unknown, label=name)


@pytest.mark.parametrize("name", ["to_tray", "into_slot", "out_of_slot"])
def test_a_law_over_the_limits_between_gridpoints_is_capped_there_not_slowed_all_along(
    name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On these segments TOPP-RA's law exceeds the acceleration or jerk limit at 1 kHz
    between its gridpoints; planned again under path-speed caps there, it beats the
    uniform compression of the whole law by more than 3 %."""
    path = _harvest_segment(name)
    config = TimeScalingConfig(speed_factor=1.0)
    capped = time_scale([path], PANDA_LIMITS, config)
    monkeypatch.setattr(timescale, "CAP_PASSES", 1)  # the first law only, compressed
    compressed = time_scale([path], PANDA_LIMITS, config)
    assert capped.duration < 0.97 * compressed.duration
    assert check_trajectory(capped, PANDA_LIMITS, rate_hz=1.0 / CONTROL_PERIOD_S).ok
    # the same curve: the path parameter runs from 0 to 1 and never back
    _, s_t = capped.sample_s_many(capped.uniform_times())
    assert s_t[-1] == pytest.approx(1.0) and np.all(np.diff(s_t) >= -1e-12)
    optimum = motion_optimal_duration(capped, PANDA_LIMITS, 1.0)
    assert capped.duration < 1.06 * optimum  # the 0.98 margin alone: 1.010-1.020


def test_topp_laws_are_the_first_law_then_the_capped_ones() -> None:
    path = _harvest_segment("to_tray")
    config = TimeScalingConfig(speed_factor=1.0)
    target = PANDA_LIMITS.scaled(config.safety_margin, config.safety_margin, config.safety_margin)
    spline = joint_spline(path, "arc_length", target.dq_max)
    laws = timescale.topp_laws(spline, target, config, config.topp_gridpoints, knots=False)
    assert 2 <= len(laws) <= timescale.CAP_PASSES
    first = topp_law(
        spline, target.dq_max, target.ddq_max, target.dddq_max, config.topp_gridpoints, config.topp_jerk_share
    )
    assert laws[0].duration == pytest.approx(first.duration)
    assert all(law.duration > laws[0].duration for law in laws[1:])  # capped: slower before compression


def test_tightening_steps_past_the_rounding_to_whole_control_periods() -> None:
    """A law a hair over its limits needs a compression smaller than one control period;
    rounded to whole periods that step would give the same law again and again."""
    path = _harvest_segment("to_tray")
    config = TimeScalingConfig(speed_factor=1.0)
    target = PANDA_LIMITS.scaled(config.safety_margin, config.safety_margin, config.safety_margin)
    spline = joint_spline(path, "arc_length", target.dq_max)
    planner = timescale._TimeLawPlanner(config.control_period_s)
    for law in timescale.topp_laws(spline, target, config, config.topp_gridpoints, knots=False):
        tightened = timescale._tightened(spline, law, target, planner, config)  # raises if never within
        commands = segment_commands(spline, planner.plan(tightened), config.control_period_s)
        assert np.all(peak_ratios(commands, target, 1.0 / config.control_period_s) <= 1.0)
