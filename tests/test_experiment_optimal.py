"""The time-optimal reference (TOPP-RA via toppra) that cvfd's time scaling is compared with."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
import toppra
import toppra.algorithm

from cvfd.errors import PlanningError
from cvfd.bench.optimal import (
    SPLINE_BC,
    OptimalConfig,
    motion_optimal_duration,
    optimality_ratio,
    segment_optimal_durations,
    stop_to_stop_runs,
    time_optimal_duration,
    whole_path_optimal_duration,
)
from cvfd.planning.limits import PANDA_LIMITS, JointLimits
from cvfd.planning.path import JointPath
from cvfd.planning.planner import plan_motion
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.planning.timescale import TimeScalingConfig, joint_spline, time_scale
from cvfd.skill.demonstration import TaskInstance
from cvfd.skill.skill import learn_skill, transfer

#: Analytic single-joint optimum vs toppra (relative).
ANALYTIC_TOLERANCE = 0.02
#: How much the discretised optimum may exceed a jerk-limited motion's duration.
DISCRETISATION_SLACK = 0.01


def line(joint: int, d: float, m: int = 50, label: str = "line") -> JointPath:
    """Joint ``joint`` (0-based) from 0 to ``d`` rad, linear in ``s``; the others at 0."""
    s = np.linspace(0.0, 1.0, m)
    q = np.zeros((m, 7))
    q[:, joint] = d * s
    return JointPath(s=s, q=q, T_base_start=pin.SE3.Identity(), T_base_end=pin.SE3.Identity(), label=label)


def curved(label: str = "curve") -> JointPath:
    """Several joints along curves, on a non-uniform grid of ``s``."""
    s = np.linspace(0.0, 1.0, 40) ** 1.3
    q = np.array(Q_READY, dtype=float) + np.outer(s, [0.4, 0.3, -0.2, 0.5, 0.1, -0.3, 0.8])
    q[:, 1] += 0.15 * np.sin(np.pi * s)
    q[:, 3] -= 0.1 * np.sin(2.0 * np.pi * s)
    return JointPath(s=s, q=q, T_base_start=pin.SE3.Identity(), T_base_end=pin.SE3.Identity(), label=label)


def still_at_ready() -> JointPath:
    return JointPath(np.linspace(0.0, 1.0, 5), np.tile(Q_READY, (5, 1)), pin.SE3.Identity(), pin.SE3.Identity())


def bang_coast_bang(d: float, v: float, a: float) -> float:
    return d / v + v / a if d > v * v / a else 2.0 * math.sqrt(d / a)


# --------------------------------------------------------------------------- one path


@pytest.mark.parametrize("joint", [0, 1])
@pytest.mark.parametrize("d", [1.0, 0.1, -0.6, 1e-6])
def test_single_joint_line_matches_bang_coast_bang(joint: int, d: float) -> None:
    v, a = PANDA_LIMITS.dq_max[joint], PANDA_LIMITS.ddq_max[joint]
    expected = bang_coast_bang(abs(d), v, a)
    # Both regimes are covered: with v^2/a = 0.32 (joint 1) and 0.63 rad (joint 2).
    assert time_optimal_duration(line(joint, d), PANDA_LIMITS) == pytest.approx(expected, rel=ANALYTIC_TOLERANCE)


def test_zero_motion_takes_no_time() -> None:
    assert time_optimal_duration(line(0, 0.0), PANDA_LIMITS) == 0.0
    assert time_optimal_duration(still_at_ready(), PANDA_LIMITS) == 0.0


def test_duration_is_monotone_in_the_limits() -> None:
    path = curved()
    fast = time_optimal_duration(path, PANDA_LIMITS)
    slow = time_optimal_duration(path, PANDA_LIMITS.scaled(0.5, 0.5, 1.0))
    assert fast < slow
    # Limits (v/2, a/4) are exactly the original motion at half speed: 2x the time; the
    # acceleration a/2 allows at least that.
    assert slow <= 2.0 * fast * (1.0 + 1e-9)
    assert time_optimal_duration(path, PANDA_LIMITS.scaled(0.5, 0.25, 1.0)) == pytest.approx(2.0 * fast, rel=1e-6)


def test_grid_refinement_converges_from_above() -> None:
    path = curved()
    coarse, fine = (time_optimal_duration(path, PANDA_LIMITS, n) for n in (50, 2000))
    default = time_optimal_duration(path, PANDA_LIMITS)
    assert fine <= default <= coarse
    assert default == pytest.approx(fine, rel=2e-3)


def test_same_curve_as_the_time_scaler() -> None:
    path = curved()
    s = np.linspace(0.0, 1.0, 333)
    ours = toppra.SplineInterpolator(path.s, path.q, bc_type=SPLINE_BC)
    np.testing.assert_allclose(ours(s), joint_spline(path)(s), atol=1e-12)
    np.testing.assert_allclose(ours(s, 2), joint_spline(path)(s, 2), atol=1e-9)


def test_failures_are_planning_errors_naming_the_path(monkeypatch: pytest.MonkeyPatch) -> None:
    path = curved(label="the bent one")
    L = PANDA_LIMITS
    six = JointLimits(L.q_min[:6], L.q_max[:6], L.dq_max[:6], L.ddq_max[:6], L.dddq_max[:6])
    with pytest.raises(PlanningError, match="the bent one"):
        time_optimal_duration(path, six)
    monkeypatch.setattr(toppra.algorithm.TOPPRA, "compute_trajectory", lambda self, *args, **kwargs: None)
    with pytest.raises(PlanningError, match="the bent one"):
        time_optimal_duration(path, PANDA_LIMITS)


def test_bad_grid_is_refused() -> None:
    with pytest.raises(ValueError):
        time_optimal_duration(curved(), PANDA_LIMITS, gridpoints=1)
    with pytest.raises(ValueError):
        OptimalConfig(gridpoints=0)


# --------------------------------------------------------------------------- a real cvfd plan


@pytest.fixture(scope="module")
def task_plan():
    from sim_backend.farmer import Farmer

    farmer = Farmer(PandaModel(), seed=0)
    L = farmer.layout
    demo = farmer.transplant(L.pod_pose(), L.slot_pose(0.0, 0.32))
    skill = learn_skill(demo)
    return transfer(skill, TaskInstance({"pod": L.pod_pose(0.04, 0.0), "slot": L.slot_pose(0.075, 0.39)}))


@pytest.mark.parametrize("speed_factor", [1.0, 0.5])
def test_cvfd_plan_is_no_faster_than_the_optimum(task_plan, speed_factor: float) -> None:
    motion = plan_motion(PandaModel(), Q_READY, task_plan, time_scaling=TimeScalingConfig(speed_factor=speed_factor))
    traj = motion.trajectory
    per_segment = segment_optimal_durations(traj, PANDA_LIMITS, speed_factor)
    total = motion_optimal_duration(traj, PANDA_LIMITS, speed_factor)
    assert total == pytest.approx(sum(per_segment), rel=1e-12)
    ratio = optimality_ratio(traj, PANDA_LIMITS, speed_factor)
    print(f"\nspeed factor {speed_factor}: cvfd {traj.duration:.3f} s, optimum {total:.3f} s, ratio {ratio:.3f}")
    for seg, opt in zip(traj.segments, per_segment):
        print(f"  {seg.label:45s} cvfd {seg.duration:.3f} s  optimum {opt:.3f} s  ratio {seg.duration / opt:.3f}")
    assert math.isfinite(ratio)
    # Key poses passed without stopping: the rest-to-rest sum is no bound of the whole, the
    # whole path's optimum (stops only where the task stops) is, and it is below the sum.
    whole = whole_path_optimal_duration(traj, PANDA_LIMITS, speed_factor)
    print(f"  whole path, stops only where the task stops: optimum {whole:.3f} s, ratio {traj.duration / whole:.3f}")
    if len(stop_to_stop_runs(traj)) < len(traj.segments):  # some key poses are passed
        assert whole < total
    else:
        assert whole == pytest.approx(total)
    assert traj.duration >= (1.0 - DISCRETISATION_SLACK) * whole
    for seg, opt in zip(traj.segments, per_segment):  # each segment from rest to rest, too
        if seg.time_law.at_rest:
            assert seg.duration >= (1.0 - DISCRETISATION_SLACK) * opt, seg.label


def test_rest_to_rest_plans_are_no_faster_than_each_segments_optimum(task_plan) -> None:
    rest = TimeScalingConfig(speed_factor=1.0, blend_joins=False)
    traj = plan_motion(PandaModel(), Q_READY, task_plan, time_scaling=rest).trajectory
    assert len(stop_to_stop_runs(traj)) == len(traj.segments)
    assert whole_path_optimal_duration(traj, PANDA_LIMITS) == pytest.approx(motion_optimal_duration(traj, PANDA_LIMITS))
    for seg, opt in zip(traj.segments, segment_optimal_durations(traj, PANDA_LIMITS)):
        assert seg.duration >= (1.0 - DISCRETISATION_SLACK) * opt, seg.label


def test_a_motion_that_does_not_move_has_no_ratio() -> None:
    traj = time_scale([still_at_ready()], PANDA_LIMITS)
    assert motion_optimal_duration(traj, PANDA_LIMITS) == 0.0
    with pytest.raises(PlanningError):
        optimality_ratio(traj, PANDA_LIMITS)
