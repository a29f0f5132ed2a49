"""Key poses passed without stopping (cvfd.planning.blend): the blended trajectory keeps
the TCP within the stated tolerance of the screws at 1 kHz, meets every limit, stops
where a gripper action is, and is shorter than rest to rest."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from cvfd.bench.optimal import stop_to_stop_runs
from cvfd.cell.panel import DEFAULT_PANEL_PATH, load_panel_spec
from cvfd.config import load_config
from cvfd.daemon.task_planning import plan_slot_task
from cvfd.planning.blend import BlendConfig, blend_joins, composite_spline, piece_spline
from cvfd.planning.check import check_trajectory
from cvfd.planning.path import JointPath
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.planning.time_law import TimeLaw
from cvfd.planning.timescale import TimeScalingConfig, joint_spline
from cvfd.skill.demo_io import read_demonstration
from cvfd.skill.skill import learn_skill

CFG = load_config()
FAST = dataclasses.replace(CFG.time_scaling, speed_factor=1.0)
SLOTS = [(1, 3), (0, 0), (3, 4)]


@pytest.fixture(scope="module")
def model():
    return PandaModel()


@pytest.fixture(scope="module")
def plans(taught, model):
    """(blended, rest to rest) plans of a transplant to a few slots of the default panel,
    at the Franka's full limits, planned as the daemon plans them."""
    skill = learn_skill(read_demonstration(taught["path"]), CFG.skill)
    spec = load_panel_spec(DEFAULT_PANEL_PATH)
    cell = CFG.cell.cell_model(model, spec)
    out = []
    for sid in SLOTS:
        T = spec.nominal_slot_pose(sid)
        panel = CFG.cell.panel_model(model, spec, sid, T)
        pair = []
        for blend in (True, False):
            cfg = dataclasses.replace(CFG, time_scaling=dataclasses.replace(FAST, blend_joins=blend))
            pair.append(
                plan_slot_task(model, Q_READY, skill, cfg, T, cell, panel, 0, list(range(1, 8)), collar_length_m=None)
            )
        out.append(tuple(pair))
    return out


def _joins(motion):
    """(time, step index before it) of every join between two segments that move."""
    segs = motion.trajectory.segments
    return [(segs[i].end_time, i) for i in range(len(segs) - 1) if segs[i].duration > 0 and segs[i + 1].duration > 0]


def test_some_key_poses_are_passed_at_speed_and_every_gripper_action_is_a_stop(plans):
    passed_in_all = 0
    for blended, _ in plans:
        passed = 0
        for t, i in _joins(blended):
            _, dq, _ = blended.trajectory.sample(t)
            if blended.steps[i].action is not None:
                assert np.linalg.norm(dq) < 1e-9, "the arm rests where the hand acts"
                # and it rests there: the next segment starts from rest a few periods later
                assert blended.trajectory.segments[i + 1].start_time > t
            elif np.linalg.norm(dq) > 1e-3:
                passed += 1
        assert passed >= 1, "a join without a gripper action is passed"
        passed_in_all += passed
        runs = stop_to_stop_runs(blended.trajectory)
        assert sum(len(r) - 1 for r in runs) == passed, "the bench's runs between stops are the joins passed"
        assert all(blended.steps[i].action is None for run in runs for i in run[:-1])
    assert passed_in_all >= len(plans) + 1


def test_blended_motion_meets_every_limit_and_keeps_to_the_screws_at_1khz(plans, model):
    tol = FAST.blending
    for blended, rest in plans:
        f = FAST.speed_factor
        report = check_trajectory(blended.trajectory, model.limits.scaled(f, f, f), model)
        assert report.ok, report.summary()
        reference = check_trajectory(rest.trajectory, model.limits.scaled(f, f, f), model)
        # What the rest-to-rest plan already leaves (the planner's own tolerance), plus the corner.
        assert report.max_path_deviation_m <= reference.max_path_deviation_m + tol.tolerance_m
        assert report.max_path_deviation_rad <= reference.max_path_deviation_rad + tol.tolerance_rad


def test_blended_motion_is_shorter_than_rest_to_rest(plans):
    for blended, rest in plans:
        assert blended.trajectory.duration < rest.trajectory.duration
        for run in stop_to_stop_runs(blended.trajectory):  # each run is faster than its stops were
            segs = [blended.trajectory.segments[i] for i in run]
            rest_segs = [rest.trajectory.segments[i] for i in run]
            assert segs[-1].end_time - segs[0].start_time <= rest_segs[-1].end_time - rest_segs[0].start_time + 1e-9
        assert len(blended.steps) == len(rest.steps)
        assert [s.action for s in blended.steps] == [s.action for s in rest.steps]


def test_the_executor_streams_a_blended_plan_with_continuous_commands(plans):
    from cvfd.planning.execute import _groups, command_stream

    blended = plans[0][0]
    for first, last in _groups(blended):
        stream = command_stream(blended, first, last)
        assert np.allclose(stream.q[0], blended.steps[first].path.q[0], atol=1e-9)
        assert np.allclose(stream.q[-1], blended.steps[last].path.q[-1], atol=1e-9)
        assert np.abs(stream.dq[[0, -1]]).max() < 1e-9, "each stream starts and ends at rest"
        steps = np.linalg.norm(np.diff(stream.q, axis=0), axis=1)
        assert steps.max() < 2.2 * 1e-3 * 2.61, "no jump between two commands"


def _corner(angle_rad: float, n: int = 8) -> list[JointPath]:
    """Two straight joint-space paths (joint 1 then joints 1 and 2 at ``angle_rad``)."""
    import pinocchio as pin

    q0 = Q_READY.copy()
    d1 = np.zeros(7)
    d1[0] = 0.2
    d2 = np.zeros(7)
    d2[0], d2[1] = 0.2 * np.cos(angle_rad), 0.2 * np.sin(angle_rad)
    s = np.linspace(0.0, 1.0, n)
    a = JointPath(s, q0 + np.outer(s, d1), pin.SE3.Identity(), pin.SE3.Identity(), "a", on_screw=False)
    b = JointPath(s, a.q[-1] + np.outer(s, d2), pin.SE3.Identity(), pin.SE3.Identity(), "b", on_screw=False)
    return [a, b]


def test_a_join_that_turns_back_or_waits_for_the_hand_stays_a_stop(model):
    dq = model.limits.dq_max
    for angle, may, expected in ((np.radians(170.0), True, False), (np.radians(1.0), False, False)):
        paths = _corner(angle)
        splines = [joint_spline(p, "arc_length", dq) for p in paths]
        _, passed = blend_joins(model, paths, [may], [False], splines, dq)
        assert passed == [expected]
    paths = _corner(np.radians(1.0))
    splines = [joint_spline(p, "arc_length", dq) for p in paths]
    out, passed = blend_joins(model, paths, [True], [False], splines, dq)
    assert passed == [True]
    assert np.allclose(out[0].q[-1], paths[0].q[-1]) and np.allclose(out[1].q[0], paths[1].q[0])
    _, passed = blend_joins(model, paths, [True], [False], splines, dq, BlendConfig(enabled=False))
    assert passed == [False]


def test_a_sharp_corner_gets_waypoints_added_close_to_it(model):
    dq = model.limits.dq_max
    paths = _corner(np.radians(40.0))
    splines = [joint_spline(p, "arc_length", dq) for p in paths]
    out, passed = blend_joins(model, paths, [True], [False], splines, dq)
    if passed[0]:
        assert len(out[0].s) > len(paths[0].s) and len(out[1].s) > len(paths[1].s)
        # the added waypoints lie on the paths' own (straight) curves
        for new, old in zip(out, paths):
            direction = old.q[-1] - old.q[0]
            off = (new.q - old.q[0]) - np.outer((new.q - old.q[0]) @ direction / (direction @ direction), direction)
            assert np.abs(off).max() < 1e-9


def test_a_piece_of_the_composite_curve_is_the_same_curve():
    rng = np.random.default_rng(3)
    x = np.sort(rng.uniform(size=8))
    x[0], x[-1] = 0.0, 1.0
    composite = CubicSpline(x, rng.normal(size=(8, 7)), axis=0)
    x_from, x_to = x[2] + 1e-10, x[5]
    piece = piece_spline(composite, 2, 5, x_from, x_to)
    u = np.linspace(0.0, 1.0, 50)
    assert np.allclose(piece(u), composite(x_from + u * (x_to - x_from)), atol=1e-12)
    assert np.allclose(piece(u, 2), composite(x_from + u * (x_to - x_from), 2) * (x_to - x_from) ** 2, atol=1e-9)
    assert len(piece.x) == 4 and piece.x[0] == 0.0 and piece.x[-1] == 1.0


def test_composite_curve_passes_every_waypoint_and_marks_the_joins():
    paths = _corner(np.radians(30.0), n=5)
    spline, bounds = composite_spline(paths, np.ones(7))
    assert len(bounds) == 3 and bounds[0] == 0.0 and bounds[-1] == 1.0
    assert np.allclose(spline(bounds[1]), paths[0].q[-1])
    assert np.allclose(spline(spline.x), np.r_[paths[0].q, paths[1].q[1:]])


def test_a_window_of_a_law_continues_it():
    # Bang-bang from rest at 0 to rest at 1 in one second.
    law = TimeLaw(
        1.0, np.array([0.0, 0.5]), np.array([0.0, 0.5]), np.array([0.0, 2.0]), np.array([4.0, -4.0]), np.zeros(2)
    )
    window = law.window(0.3, 0.8, float(law.positions(np.array([0.3]))[0]), float(law.positions(np.array([0.8]))[0]))
    assert not window.at_rest
    tau = np.linspace(0.0, 0.5, 11)
    s, sd, sdd, _ = law.evaluate(0.3 + tau)
    ws, wsd, wsdd, _ = window.evaluate(tau)
    span = s[-1] - s[0]
    assert np.allclose(ws, (s - s[0]) / span) and np.allclose(wsd, sd / span) and np.allclose(wsdd, sdd / span)
    assert wsd[0] > 0.0 and wsd[-1] > 0.0, "a window starts and ends in motion"


def test_blend_tolerances_are_checked():
    with pytest.raises(ValueError, match="tolerance_m"):
        TimeScalingConfig(blend_tolerance_m=0.0)
    with pytest.raises(ValueError, match="blend_joins"):
        TimeScalingConfig(blend_joins="yes")


def test_a_blended_trajectory_slower_than_stopping_at_every_join_gives_way_to_it(model, monkeypatch):
    from cvfd.planning import planner

    paths = _corner(np.radians(1.0))  # nearly straight on: the join is passed
    ts = TimeScalingConfig(speed_factor=1.0)
    _, blended = planner.blended_time_scale(model, paths, ts)
    rest = planner.time_scale(paths, model.limits, ts)
    assert blended.duration < rest.duration - 0.05  # passed at speed
    real = planner.time_scale

    def slower_when_passing(paths_, limits, config, passed=None):
        trajectory = real(paths_, limits, config, passed)
        if passed is not None and any(passed):
            trajectory.duration += 1.0  # as if the passed group were a second slower
        return trajectory

    monkeypatch.setattr(planner, "time_scale", slower_when_passing)
    _, kept = planner.blended_time_scale(model, paths, ts)
    assert kept.duration == pytest.approx(rest.duration)  # not the passed one, a second slower now
    _, dq, _ = kept.sample(kept.segments[0].end_time)
    assert np.linalg.norm(dq) < 1e-9  # it stops at the join


def test_a_passed_join_whose_curve_leaves_the_joint_range_stops_there_instead(model, monkeypatch):
    """At seed 3 the place of slot (2, 0) failed at its grasp tilt: the curve through a
    passed join put joint 7 0.3 mrad past its limit, though stopping there would have
    planned. Such a plan is planned stopping at every join instead of refused."""
    from cvfd.errors import TrajectoryLimitError
    from cvfd.planning import planner

    paths = _corner(np.radians(1.0))  # nearly straight on: the join is passed
    ts = TimeScalingConfig(speed_factor=1.0)
    rest = planner.time_scale(paths, model.limits, ts)
    real = planner.time_scale

    def out_of_range_when_passing(paths_, limits, config, passed=None):
        if passed is not None and any(passed):
            raise TrajectoryLimitError("time scaling: the path leaves the joint range: joint 7 position 2.8976 rad")
        return real(paths_, limits, config, passed)

    monkeypatch.setattr(planner, "time_scale", out_of_range_when_passing)
    kept_paths, kept = planner.blended_time_scale(model, paths, ts)
    assert kept.duration == pytest.approx(rest.duration)
    assert [p.q.shape for p in kept_paths] == [p.q.shape for p in paths]  # no waypoints added for the join
    _, dq, _ = kept.sample(kept.segments[0].end_time)
    assert np.linalg.norm(dq) < 1e-9  # it stops at the join

    def out_of_range_always(paths_, limits, config, passed=None):
        raise TrajectoryLimitError("time scaling: the path leaves the joint range")

    monkeypatch.setattr(planner, "time_scale", out_of_range_always)
    with pytest.raises(TrajectoryLimitError):  # a plan that fails stopping too still fails
        planner.blended_time_scale(model, paths, ts)
