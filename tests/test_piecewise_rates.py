"""Time laws whose path-rate limits vary along the path (cvfd.planning.piecewise_rates)."""

from __future__ import annotations

import numpy as np
import pytest

from cvfd.planning.check import check_trajectory
from cvfd.planning.limits import CONTROL_PERIOD_S, PANDA_LIMITS
from cvfd.planning.path import JointPath
from cvfd.planning.path_rates import derivative_bounds, path_rate_limits
from cvfd.planning.piecewise_rates import (
    PiecewiseRates,
    boundary_speeds,
    piecewise_rates,
    plan_phases,
)
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.planning.timescale import TimeLaw, TimeScalingConfig, joint_spline, time_scale

#: Waypoints of the test path.
WAYPOINTS = 60
#: Joint travel of the test path (rad) and the bump that makes one part of it curved.
TRAVEL_RAD = np.array([0.5, 0.3, -0.4, 0.4, 0.2, -0.3, 0.6])
BUMP_RAD = np.array([0.0, 0.08, 0.0, -0.08, 0.0, 0.0, 0.1])
BUMP_AT, BUMP_WIDTH = 0.2, 0.04


@pytest.fixture(scope="module")
def bumpy_path() -> JointPath:
    """A joint-space line with a sharp bump at s = 0.2: curved there, straight elsewhere."""
    model = PandaModel()
    s = np.linspace(0.0, 1.0, WAYPOINTS)
    bump = np.exp(-(((s - BUMP_AT) / BUMP_WIDTH) ** 2)) - np.exp(-((BUMP_AT / BUMP_WIDTH) ** 2)) * (1.0 - s)
    q = Q_READY + np.outer(s, TRAVEL_RAD) + np.outer(bump - bump[-1] * s, BUMP_RAD)
    return JointPath(s, q, model.fk(q[0]), model.fk(q[-1]), "bumpy")


def _rates(path: JointPath):
    L = PANDA_LIMITS.scaled(0.95, 0.95, 0.95)
    spline = joint_spline(path)
    single = path_rate_limits(derivative_bounds(spline), L.dq_max, L.ddq_max, L.dddq_max, 12).capped()
    return spline, single, piecewise_rates(spline, single, L.dq_max, L.ddq_max, L.dddq_max, 12)


def test_the_curved_part_alone_is_slow(bumpy_path):
    _, single, rates = _rates(bumpy_path)
    assert isinstance(rates, PiecewiseRates) and len(rates.velocity) >= 2
    assert rates.boundaries[0] == 0.0 and rates.boundaries[-1] == 1.0 and np.all(np.diff(rates.boundaries) > 0)
    around_bump = (rates.boundaries[:-1] < BUMP_AT + BUMP_WIDTH) & (rates.boundaries[1:] > BUMP_AT - BUMP_WIDTH)
    # the straight parts allow more than the whole segment's worst case; the bump does not
    assert rates.acceleration[~around_bump].min() > 1.5 * single.acceleration
    assert rates.acceleration[around_bump].min() < 1.5 * single.acceleration


def test_the_piecewise_law_keeps_each_piece_within_its_own_rates(bumpy_path):
    _, _, rates = _rates(bumpy_path)
    w = boundary_speeds(rates)
    assert w[0] == 0.0 and w[-1] == 0.0
    assert np.all(w[1:-1] <= np.minimum(rates.velocity[:-1], rates.velocity[1:]) + 1e-12)
    starts, s0, sd0, sdd0, jerk, duration = plan_phases(rates)
    law = TimeLaw(duration, starts, s0, sd0, sdd0, jerk)
    tau = np.linspace(0.0, duration, 20_001)
    s, sd, sdd, sddd = law.evaluate(tau)
    assert s[0] == 0.0 and s[-1] == pytest.approx(1.0, abs=1e-9)
    assert np.all(np.diff(s) >= -1e-12) and sd.min() >= -1e-9  # never backwards
    piece = np.clip(np.searchsorted(rates.boundaries, s, side="right") - 1, 0, len(rates.velocity) - 1)
    slack = 1.0 + 1e-6
    assert np.all(sd <= rates.velocity[piece] * slack)
    assert np.all(np.abs(sdd) <= rates.acceleration[piece] * slack)
    # jerk is piecewise constant: each phase's value within the limit of the piece it runs in
    phase_piece = np.clip(np.searchsorted(rates.boundaries, s0, side="right") - 1, 0, len(rates.velocity) - 1)
    assert np.all(np.abs(jerk) <= rates.jerk[phase_piece] * slack)
    # a compressed law is the same law, faster
    fast = plan_phases(rates.compressed(1.5))
    assert fast[-1] == pytest.approx(duration / 1.5, rel=1e-6)


def test_time_scaling_keeps_the_piecewise_law_where_faster_and_within_the_limits(bumpy_path):
    single = time_scale([bumpy_path], PANDA_LIMITS, TimeScalingConfig(piecewise_velocity=False, topp_law=False))
    both = time_scale([bumpy_path], PANDA_LIMITS, TimeScalingConfig(piecewise_velocity=True, topp_law=False))
    assert isinstance(both.segments[0].rates, PiecewiseRates)
    assert both.duration < 0.9 * single.duration
    report = check_trajectory(both, PANDA_LIMITS, rate_hz=1.0 / CONTROL_PERIOD_S)
    assert report.ok and max(report.max_velocity_ratio, report.max_acceleration_ratio,
                             report.max_jerk_ratio) <= 1.0, report.summary()
    # along the path, never back: the joints pass through the waypoints in order
    _, s_t = both.sample_s_many(both.uniform_times())
    assert s_t[0] == 0.0 and s_t[-1] == pytest.approx(1.0) and np.all(np.diff(s_t) >= -1e-12)


def test_a_straight_path_keeps_one_set_of_rates():
    model = PandaModel()
    s = np.linspace(0.0, 1.0, WAYPOINTS)
    q = Q_READY + np.outer(s, TRAVEL_RAD)
    line = JointPath(s, q, model.fk(q[0]), model.fk(q[-1]), "line")
    assert _rates(line)[2] is None
    with pytest.raises(ValueError, match="piecewise_velocity"):
        TimeScalingConfig(piecewise_velocity="yes")
