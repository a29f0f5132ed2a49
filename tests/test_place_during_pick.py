"""A transplant's place planned while its pick runs: the same task as planned whole, the
grasp waiting for the place, the way back with the hand open where it does not plan."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cvfd.cell.panel import DEFAULT_PANEL_PATH, load_panel_spec
from cvfd.config import load_config
from cvfd.daemon.task_planning import plan_slot_task
from cvfd.errors import PlanningError, TransferError
from cvfd.planning.execute import execute_pick_then_place
from cvfd.planning.moves import move_to_ready
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.planning.task_parts import joined, pick_of
from cvfd.skill.demo_io import read_demonstration
from cvfd.skill.gripper_events import GripperAction
from cvfd.skill.skill import TaskPart, learn_skill, task_part, transfer
from cvfd.skill.demonstration import TaskInstance
from sim_backend.session import SimSession

CFG = load_config()
FAST = dataclasses.replace(CFG, time_scaling=dataclasses.replace(CFG.time_scaling, speed_factor=1.0))
SLOT = (1, 3)


@pytest.fixture(scope="module")
def model():
    return PandaModel()


@pytest.fixture(scope="module")
def task(taught, model):
    """How the daemon plans the transplant to ``SLOT`` of the default panel from the ready
    pose: a function of (joint angles, part, first, tilts) -> MotionPlan."""
    skill = learn_skill(read_demonstration(taught["path"]), CFG.skill)
    spec = load_panel_spec(DEFAULT_PANEL_PATH)
    cell = CFG.cell.cell_model(model, spec)
    T = spec.nominal_slot_pose(SLOT)
    panel = CFG.cell.panel_model(model, spec, SLOT, T)

    def plan(q, part=TaskPart.WHOLE, first=None, tilts=None):
        return plan_slot_task(
            model, q, skill, FAST, T, cell, panel, 0, list(range(1, 8)), first=first, part=part, tilts_rad=tilts
        )

    plan.skill = skill
    plan.T_base_slot = T
    return plan


@pytest.fixture(scope="module")
def parts(task, model):
    """(whole, pick, joined) of the transplant from the ready pose."""
    whole = task(Q_READY)
    pick = task(Q_READY, TaskPart.PICK, first=(whole.turn_rad, whole.tilt_rad))
    first = (whole.turn_rad, pick.tilt_rad)
    place = task(pick.q_end, TaskPart.PLACE, first=first, tilts=(pick.tilt_rad,))
    return whole, pick, joined(model, pick, place, FAST.time_scaling)


def test_pick_and_place_planned_apart_are_the_task_planned_whole(parts):
    whole, pick, both = parts
    assert pick.steps[-1].action is GripperAction.GRASP
    assert [s.action for s in both.steps] == [s.action for s in whole.steps]
    assert both.trajectory.duration == pytest.approx(whole.trajectory.duration, abs=1e-9)
    t = whole.trajectory.uniform_times()
    assert np.abs(both.trajectory.positions(t) - whole.trajectory.positions(t)).max() < 1e-6
    assert both.report.ok and (both.turn_rad, both.tilt_rad) == (whole.turn_rad, whole.tilt_rad)


def test_the_pick_cut_from_the_whole_task_is_the_pick_planned_alone(parts, model):
    whole, pick, _ = parts
    cut = pick_of(model, whole)
    assert len(cut.steps) == len(pick.steps) and cut.steps[-1].action is GripperAction.GRASP
    assert cut.trajectory.duration == pytest.approx(pick.trajectory.duration, abs=1e-9)
    t = pick.trajectory.uniform_times()
    assert np.abs(cut.trajectory.positions(t) - pick.trajectory.positions(t)).max() < 1e-6
    with pytest.raises(PlanningError, match="no grasp"):
        pick_of(model, dataclasses.replace(whole, steps=whole.steps[-1:]))


def test_the_pick_does_not_depend_on_the_turn_about_the_slot_axis(task):
    a = task(Q_READY, TaskPart.PICK, first=(0.0, 0.0))
    b = task(Q_READY, TaskPart.PICK, first=(np.pi / 2, 0.0))
    assert np.abs(a.q_end - b.q_end).max() < 1e-9
    assert a.trajectory.duration == b.trajectory.duration


def test_a_part_needs_a_grasp_with_motion_after_it(task):
    plan = transfer(task.skill, TaskInstance({"pod": CFG.cell.T_base_pod(0), "slot": task.T_base_slot}))
    pick = task_part(plan, TaskPart.PICK)
    with pytest.raises(TransferError, match="no pick part"):
        task_part(pick, TaskPart.PICK)  # its grasp is its last waypoint
    assert task_part(plan, TaskPart.WHOLE) is plan
    assert len(task_part(plan, TaskPart.PICK).waypoints) + len(task_part(plan, TaskPart.PLACE).waypoints) == len(
        plan.waypoints
    )


def test_a_place_that_starts_elsewhere_is_not_joined(parts, task, model):
    _, pick, _ = parts
    place = task(Q_READY, TaskPart.PLACE, first=(0.0, pick.tilt_rad), tilts=(pick.tilt_rad,))
    with pytest.raises(PlanningError, match="starts"):
        joined(model, pick, place, FAST.time_scaling)


@pytest.fixture
def at_ready():
    session = SimSession.build(seed=0)
    move_to_ready(session.robot, session.model, FAST.time_scaling)
    assert np.abs(session.robot.state().q - Q_READY).max() < 1e-6
    return session


def test_the_fingers_close_only_once_the_place_is_planned(parts, at_ready):
    whole, pick, both = parts
    calls = []

    def planned():
        # The arm stands at the grasp, the fingers closed ahead but holding nothing yet.
        calls.append((at_ready.gripper.width(), at_ready.gripper.held_object()))
        return both

    done = execute_pick_then_place(pick, planned, at_ready.robot, at_ready.gripper, CFG.gripper)
    assert done.place_error is None and done.motion is both
    assert done.report.completed and done.report.steps_done == len(both.steps)
    assert [g.held for g in done.report.grasps] == [True] and len(done.report.releases) == 1
    ahead = pick.steps[-1].gripper_width_m + CFG.gripper.close_ahead_m
    assert calls == [(pytest.approx(ahead), None)] and ahead < CFG.gripper.approach_width_m
    assert np.abs(at_ready.robot.state().q - both.q_end).max() < 1e-3
    assert done.report.executed_s == pytest.approx(whole.trajectory.duration, abs=0.01)


def test_a_place_that_does_not_plan_sends_the_arm_back_with_the_hand_open(parts, at_ready):
    _, pick, _ = parts

    def refused():
        raise PlanningError("no turn plans")

    done = execute_pick_then_place(pick, refused, at_ready.robot, at_ready.gripper, CFG.gripper)
    assert isinstance(done.place_error, PlanningError) and not done.report.completed
    assert done.report.grasps == () and done.report.steps_done == 0
    assert at_ready.gripper.held_object() is None
    assert at_ready.gripper.width() == pytest.approx(CFG.gripper.approach_width_m)
    assert np.abs(at_ready.robot.state().q - Q_READY).max() < 1e-3  # back where the pick began
    assert done.report.executed_s == pytest.approx(2 * pick.trajectory.duration, abs=0.01)


def test_a_pick_with_another_gripper_action_is_refused(parts, at_ready):
    whole, _, _ = parts
    with pytest.raises(PlanningError, match="only gripper action"):
        execute_pick_then_place(whole, lambda: whole, at_ready.robot, at_ready.gripper, CFG.gripper)
    assert np.abs(at_ready.robot.state().q - Q_READY).max() < 1e-9  # nothing moved


# -- in the daemon ------------------------------------------------------------------------
def test_a_tubes_later_slots_are_placed_as_planned_during_the_pick(make_cell):
    c = make_cell()
    c.run_panel([(1, 1), (1, 3)])
    results = c.of("task_result")
    assert [r["verdict"] for r in results] == ["seated", "seated"]
    # The tube's first slot finds its grasp tilt; the next one's pick starts at it.
    assert [r["metrics"]["place_during_pick"] for r in results] == [False, True]
    assert all(len(r["observation"]["hand"]["grasps"]) == 1 for r in results)


def test_a_tubes_first_slot_starts_at_the_grasp_planned_from_its_prior_during_the_task_before(make_cell):
    c = make_cell()
    c.pace_task_motions(1.0)  # as on a real cell: the plan-ahead thread has the motion's time
    c.run_panel([(1, 1), (0, 2)])
    results = c.of("task_result")
    assert [r["verdict"] for r in results] == ["seated", "seated"]
    assert [r["metrics"]["place_during_pick"] for r in results] == [False, True]
    # its view move and its pick were planned during the task before, from its prior
    assert [r["metrics"]["view_planned_ahead"] for r in results] == [False, True]
    assert [r["metrics"]["pick_planned_ahead"] for r in results] == [False, True]


def test_a_place_that_does_not_plan_during_the_pick_is_planned_afresh(make_cell, monkeypatch):
    import cvfd.daemon.place_during_pick as module

    def refuse(*args, **kwargs):
        raise PlanningError("refused for the test")

    monkeypatch.setattr(module, "joined", refuse)
    c = make_cell()
    c.run_panel([(1, 1), (1, 3)])
    results = c.of("task_result")
    assert [r["verdict"] for r in results] == ["seated", "seated"]
    assert [r["metrics"]["place_during_pick"] for r in results] == [False, False]
    second = results[1]["observation"]
    assert any("planned afresh" in n for n in second["notes"]), second["notes"]
    assert len(second["hand"]["grasps"]) == 1  # the pod was grasped once: the way back was open-handed


def test_off_the_whole_task_is_planned_first(make_cell):
    c = make_cell(place_during_pick=False)
    c.run_panel([(1, 1), (1, 3)])
    results = c.of("task_result")
    assert [r["verdict"] for r in results] == ["seated", "seated"]
    assert [r["metrics"]["place_during_pick"] for r in results] == [False, False]


def test_a_slot_whose_task_plans_neither_way_is_refused_with_its_pod_left_in_the_tray(make_cell, monkeypatch):
    import cvfd.daemon.place_during_pick as module

    real = module.plan_slot_task

    def parts_only(*args, part=TaskPart.WHOLE, **kwargs):
        if part is TaskPart.WHOLE:
            raise PlanningError("the whole task refused for the test")
        return real(*args, part=part, **kwargs)

    def refuse(*args, **kwargs):
        raise PlanningError("the place refused for the test")

    monkeypatch.setattr(module, "joined", refuse)
    monkeypatch.setattr(module, "plan_slot_task", parts_only)
    c = make_cell()
    _, done = c.run_panel([(1, 1), (1, 3), (0, 2)])
    first, refused, third = c.of("task_result")
    assert first["succeeded"] and third["succeeded"] and not refused["succeeded"]
    assert "cannot be done" in refused["reason"] and "the whole task refused" in refused["reason"]
    assert refused["observation"] is None and "1,3" in done["skipped"]
    # the refused task's pod was never grasped: the next task takes it
    assert third["metrics"]["pod_cell"] == refused["metrics"]["pod_cell"]
    assert c.ws.machine.state == "idle"


# -- the hand opening while the arm moves on ------------------------------------------------
def _stream(session, seconds: float):
    """A still command stream of ``seconds`` at the arm's joint angles."""
    from cvfd.hal.types import JointTrajectory

    n = int(round(seconds / 1e-3)) + 1
    q = np.repeat(session.robot.state().q[None], n, axis=0)
    return JointTrajectory(np.arange(n) * 1e-3, q, np.zeros_like(q))


def test_the_simulated_hand_opens_in_the_time_of_the_arms_stream():
    s = SimSession.build(seed=0)
    s.gripper.move(0.02)
    t0 = s.robot.clock.now_s
    wait = s.gripper.open_while_moving(0.04, 0.1)  # 0.2 s of the fingers' own
    assert s.gripper.width() == pytest.approx(0.04)  # the wider end, for the collision checks
    assert s.robot.execute(_stream(s, 0.5)).completed
    wait()
    assert s.robot.clock.now_s - t0 == pytest.approx(0.5, abs=1e-6)  # nothing added to the stream
    wait = s.gripper.open_while_moving(0.08, 0.1)  # 0.4 s, a stream of 0.1 s
    assert s.robot.execute(_stream(s, 0.1)).completed
    wait()
    assert s.robot.clock.now_s - t0 == pytest.approx(0.5 + 0.4, abs=1e-6)  # the rest passed at rest
    from cvfd.errors import GripperError

    with pytest.raises(GripperError, match="opens"):
        s.gripper.open_while_moving(0.01)


def _from_ready(motion, settings, hand=None):
    """``motion`` executed from the ready pose on a fresh simulated cell with these
    gripper settings (``hand``: a wrapper of the simulated hand); (report, robot's time
    it took (s), the simulated hand)."""
    from cvfd.planning.execute import execute_motion

    s = SimSession.build(seed=0)
    move_to_ready(s.robot, s.model, FAST.time_scaling)
    t0 = s.robot.clock.now_s
    report = execute_motion(motion, s.robot, hand(s.gripper) if hand else s.gripper, settings)
    return report, s.robot.clock.now_s - t0, s.gripper


def test_a_release_lets_go_at_rest_and_opens_the_rest_while_the_arm_moves_on(parts):
    whole, _, _ = parts
    at_rest = dataclasses.replace(CFG.gripper, let_go_m=0.0)
    times, reports = [], []
    for settings in (at_rest, CFG.gripper):
        report, seconds, gripper = _from_ready(whole, settings)
        reports.append(report)
        times.append(seconds)
        held = report.grasps[0].width_m
        assert report.completed
        assert gripper.width() == pytest.approx(held + CFG.gripper.release_clearance_m)  # open as before at the end
    (release,) = reports[1].releases
    held = reports[1].grasps[0].width_m
    assert release.target_m == pytest.approx(held + CFG.gripper.let_go_m)  # at rest, only enough to let go
    saved = (CFG.gripper.release_clearance_m - CFG.gripper.let_go_m) / CFG.gripper.open_speed_m_s
    assert times[0] - times[1] == pytest.approx(saved, abs=2e-3)


# -- the fingers closing while the arm arrives at a grasp ------------------------------------
def test_the_simulated_hand_closes_in_the_time_of_the_arms_stream():
    from cvfd.errors import GripperError

    s = SimSession.build(seed=0)
    s.gripper.move(0.04)
    t0 = s.robot.clock.now_s
    wait = s.gripper.close_while_moving(0.02, 0.1, after_s=0.2)  # 0.2 s in, then 0.2 s of the fingers'
    assert s.gripper.width() == pytest.approx(0.04)  # the wider end, for the collision checks
    assert s.robot.execute(_stream(s, 0.5)).completed
    wait()
    assert s.gripper.width() == pytest.approx(0.02)
    assert s.robot.clock.now_s - t0 == pytest.approx(0.5, abs=1e-6)  # nothing added to the stream
    wait = s.gripper.close_while_moving(0.01, 0.1, after_s=0.05)  # done 0.15 s from now, a stream of 0.05 s
    assert s.robot.execute(_stream(s, 0.05)).completed
    wait()
    assert s.robot.clock.now_s - t0 == pytest.approx(0.5 + 0.15, abs=1e-6)  # the rest passed at rest
    with pytest.raises(GripperError, match="closes"):
        s.gripper.close_while_moving(0.03)


class _Recording:
    """The simulated hand, recording what is asked of it while the arm moves."""

    def __init__(self, gripper):
        self._gripper, self.closing = gripper, []

    def __getattr__(self, name):
        return getattr(self._gripper, name)

    def close_while_moving(self, width_m, speed_m_s=0.05, after_s=0.0):
        self.closing.append((width_m, speed_m_s, after_s))
        return self._gripper.close_while_moving(width_m, speed_m_s, after_s)


def test_a_grasp_closes_ahead_as_the_arm_arrives_and_holds_the_same(parts):
    from cvfd.planning.execute import command_stream

    whole, _, _ = parts
    at_rest = dataclasses.replace(CFG.gripper, close_ahead_m=0.0)
    times, reports, hands = [], [], []

    def recording(gripper):
        hands.append(_Recording(gripper))
        return hands[-1]

    for settings in (at_rest, CFG.gripper):
        report, seconds, _ = _from_ready(whole, settings, recording)
        reports.append(report)
        times.append(seconds)
        assert report.completed and [g.held for g in report.grasps] == [True]
    assert hands[0].closing == [] and len(hands[1].closing) == 1  # the one grasp, only with close_ahead_m
    hand = hands[1]
    (width, speed, after), grasp = hand.closing[0], reports[1].grasps[0]
    k = next(i for i, st in enumerate(whole.steps) if st.action is GripperAction.GRASP)
    assert width == pytest.approx(whole.steps[k].gripper_width_m + CFG.gripper.close_ahead_m)
    assert speed == CFG.gripper.grasp_speed_m_s
    stream_s = command_stream(whole, 0, k).times[-1]
    closing_s = (CFG.gripper.approach_width_m - width) / speed
    assert after == pytest.approx(stream_s - closing_s)  # as late as it can: there as the arm arrives
    assert grasp.width_m == pytest.approx(reports[0].grasps[0].width_m, abs=1e-6)  # held the same
    assert times[0] - times[1] == pytest.approx(closing_s, abs=2e-3)  # that much less at rest


def test_close_ahead_must_leave_the_widest_object_a_grasp_holds_clear():
    from cvfd.errors import ConfigError
    from cvfd.planning.execute import GripperSettings

    with pytest.raises(ConfigError, match="close_ahead_m"):
        GripperSettings(close_ahead_m=0.004, epsilon_outer_m=0.004)
    assert GripperSettings(close_ahead_m=0.0).close_ahead_m == 0.0
