"""The arm's self-motion (the elbow swinging with the TCP held), and the camera moves
that end on the point of it their joint line reaches soonest."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pinocchio as pin
import pytest

from cvfd.cell.panel import DEFAULT_PANEL_PATH, load_panel_spec
from cvfd.config import load_config
from cvfd.perception.look import plan_view_move
from cvfd.perception.prior import ViewConfig, slot_prior, view_pose_camera
from cvfd.hal.command_stream import first_violation
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.planning.self_motion import SelfMotionConfig, fastest_first, line_time_s, self_motion
from sim_backend.session import SimSession

CFG = load_config()
SPEC = load_panel_spec(DEFAULT_PANEL_PATH)
FAST = replace(CFG.time_scaling, speed_factor=1.0)


@pytest.fixture(scope="module")
def model():
    return PandaModel()


@pytest.fixture(scope="module")
def T_hand_cam():
    return SimSession.build(seed=0).camera.T_hand_cam


def test_the_self_motion_holds_the_tcp_and_swings_the_elbow_both_ways(model):
    config = SelfMotionConfig(span_rad=1.0, step_rad=0.1)
    family = self_motion(model, Q_READY, config)
    T = model.fk(Q_READY)
    assert np.array_equal(family[0], Q_READY)
    assert 15 <= len(family) <= 21  # up to 10 steps each way, none lost at the ready pose
    for q in family:
        err = pin.log6(model.fk(q).inverse() * T).vector
        assert np.linalg.norm(err[:3]) <= config.tolerance_m and np.linalg.norm(err[3:]) <= config.tolerance_rad
        assert np.all(q >= model.limits.q_min + config.limit_margin_rad)
        assert np.all(q <= model.limits.q_max - config.limit_margin_rad)
    steps = [np.linalg.norm(b - a) for a, b in zip(family[1:], family[2:]) if np.linalg.norm(b - a) < 0.5]
    assert steps and max(steps) == pytest.approx(0.1, abs=0.02)  # apart by about a step along one way
    # Both ways: joint 1 (the shoulder's turn under the elbow) goes up one way, down the other.
    assert min(q[0] for q in family) < Q_READY[0] - 0.2 < Q_READY[0] + 0.2 < max(q[0] for q in family)
    alone = self_motion(model, Q_READY, SelfMotionConfig(span_rad=0.0))
    assert len(alone) == 1 and np.array_equal(alone[0], Q_READY)


def test_fastest_first_finds_the_point_nearest_the_start(model):
    family = self_motion(model, Q_READY, SelfMotionConfig(span_rad=1.2))
    q_from = family[8]  # the elbow swung some way
    ranked = fastest_first(model, q_from, Q_READY, SelfMotionConfig(span_rad=1.2))
    times = [line_time_s(q_from, q, model.limits) for q in ranked]
    assert times == sorted(times)
    assert times[0] == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(ranked[0], q_from, atol=1e-6)
    assert times[-1] > 0.3


def test_line_time_is_the_slowest_joints_bang_coast_bang(model):
    lim = model.limits
    q0 = Q_READY.copy()
    small = q0.copy()
    small[0] += 0.1  # joint 1 never reaches 2.175 rad/s over 0.1 rad: bang-bang
    assert line_time_s(q0, small, lim) == pytest.approx(2 * np.sqrt(0.1 / lim.ddq_max[0]))
    far = q0.copy()
    far[1] += 1.5  # joint 2: accelerate, coast at the limit, brake
    v, a = lim.dq_max[1], lim.ddq_max[1]
    assert line_time_s(q0, far, lim) == pytest.approx(1.5 / v + v / a)
    assert line_time_s(q0, q0, lim) == 0.0


def test_a_bad_self_motion_config_is_refused():
    with pytest.raises(ValueError, match="span_rad"):
        SelfMotionConfig(span_rad=-1.0)
    with pytest.raises(ValueError, match="step_rad"):
        SelfMotionConfig(step_rad=0.0)


@pytest.mark.parametrize("k", [5, 15, 25])
def test_a_camera_move_ends_where_its_joint_line_is_fastest_and_never_slower(model, T_hand_cam, k):
    """From the ready pose's elbow swung (the k-th point of its self-motion), the view of
    slot (2, 2): with the self-motion the move is no slower than to the screw's own end,
    and it is faster from at least one of the starts; the camera ends at the view, the
    move within every limit at 1 kHz and clear of the cell."""
    cell = CFG.cell.cell_model(model, SPEC)
    prior = slot_prior(SPEC, (2, 2))
    view = ViewConfig(distance_m=CFG.perception.view_distance_m)
    q0 = self_motion(model, Q_READY, SelfMotionConfig(span_rad=1.5))[k]
    moves = {
        span: plan_view_move(
            model, q0, prior, T_hand_cam, view, replace(CFG.planning, goal_self_motion_rad=span), FAST, cell, True
        ).stream
        for span in (0.0, 1.5)
    }
    plain, swung = moves[0.0], moves[1.5]
    assert swung.times[-1] <= plain.times[-1] + 1e-9
    T_base_cam = model.fk_frame(swung.q[-1], "panda_hand") * T_hand_cam
    err = pin.log6(T_base_cam.inverse() * view_pose_camera(prior, view)).vector
    assert np.linalg.norm(err[:3]) < 2e-4 and np.linalg.norm(err[3:]) < 2e-3
    assert cell.joint_line_contact(swung.q[0], swung.q[-1]) is None
    assert not model.self_collision(swung.q[-1])
    assert first_violation(swung.q, model.limits, 1.0 / (swung.times[1] - swung.times[0])) is None


def test_the_self_motion_shortens_some_camera_moves(model, T_hand_cam):
    cell = CFG.cell.cell_model(model, SPEC)
    view = ViewConfig(distance_m=CFG.perception.view_distance_m)
    family = self_motion(model, Q_READY, SelfMotionConfig(span_rad=1.5))
    gains = []
    for k in (0, 20, 25):
        prior = slot_prior(SPEC, (2, 2))
        d = [
            plan_view_move(
                model,
                family[k],
                prior,
                T_hand_cam,
                view,
                replace(CFG.planning, goal_self_motion_rad=s),
                FAST,
                cell,
                True,
            ).stream.times[-1]
            for s in (0.0, 1.5)
        ]
        gains.append(d[0] - d[1])
    assert max(gains) > 0.02  # measured 0.023, 0.045, 0.040 s


def test_the_look_after_a_harvest_leaves_the_collection_tray_sooner(model, T_hand_cam):
    """Slot (3, 0) harvested from the ready pose, then the camera from the collection
    tray to the look at the slot with the daemon's options for that look
    (``_look_planning``) and with the screw's own end: measured 0.669 s against 0.764 s."""
    from cvfd.daemon.slot_capture import CaptureSteps
    from cvfd.daemon.task_planning import plan_slot_task
    from cvfd.skill.demonstration import TaskKind
    from cvfd.skill.skill import learn_skill

    settings = replace(CFG, time_scaling=FAST)
    skill = learn_skill(SimSession.build(seed=0).teach_harvest((1, 2)), CFG.skill)
    cell = CFG.cell.cell_model(model, SPEC)
    sid = (3, 0)
    T = SPEC.nominal_slot_pose(sid)
    panel = CFG.cell.panel_model(model, SPEC, sid, T, CFG.cell.stems(TaskKind.HARVEST, []))
    harvest = plan_slot_task(
        model, Q_READY, skill, settings, T, cell, panel, None, [], collar_length_m=SPEC.tube_of(sid).collar_length_m
    )
    runner = SimpleNamespace(settings=settings)
    look_planning = CaptureSteps._look_planning(runner, TaskKind.HARVEST)
    assert look_planning.goal_self_motion_rad == CFG.daemon.look_self_motion_rad > 0.0
    assert CaptureSteps._look_planning(runner, TaskKind.TRANSPLANT).goal_self_motion_rad == 0.0
    view = ViewConfig(distance_m=CFG.perception.view_distance_m)
    prior = slot_prior(SPEC, sid)
    retreat = CFG.daemon.view_retreat_m
    looks = [
        plan_view_move(model, harvest.q_end, prior, T_hand_cam, view, p, FAST, cell, True, retreat).stream
        for p in (look_planning, CFG.planning)
    ]
    assert looks[0].times[-1] < looks[1].times[-1] - 0.05
    assert first_violation(looks[0].q, model.limits, 1000.0) is None


def test_an_end_that_puts_the_arm_into_itself_is_taken_only_where_no_other_is_clear(model, T_hand_cam, monkeypatch):
    """From the ready pose to slot (3, 4)'s view the screw's own end is the fastest; reported
    in self-collision, another point of its self-motion is taken; every point reported
    so: the screw's end, the way it always went."""
    from cvfd.perception import look

    cell = CFG.cell.cell_model(model, SPEC)
    prior = slot_prior(SPEC, (3, 4))
    view = ViewConfig(distance_m=CFG.perception.view_distance_m)
    q0 = Q_READY
    plain = plan_view_move(model, q0, prior, T_hand_cam, view, CFG.planning, FAST, cell, True).stream
    q_end = plain.q[-1]
    swing = replace(CFG.planning, goal_self_motion_rad=1.5)
    model_here = PandaModel()

    def end_of(self_colliding) -> np.ndarray:
        monkeypatch.setattr(model_here, "self_collision", self_colliding)
        moved = look._fastest_direct_move(model_here, q0, model.fk(q_end), "t", cell, [], q_end, swing, FAST)
        assert moved is not None
        return moved.sample(moved.duration)[0]

    assert np.allclose(end_of(model.self_collision), q_end, atol=1e-6)
    assert not np.allclose(end_of(lambda q: bool(np.array_equal(q, q_end))), q_end, atol=1e-6)
    assert np.allclose(end_of(lambda q: True), q_end, atol=1e-6)
