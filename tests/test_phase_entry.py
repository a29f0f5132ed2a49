"""Joining the demonstration where the arm already stands inside an object's region of
interest: the joined pose lies on the phase's first screw, the motion from there is the
demonstration's, and it is shorter than going out to the demonstration's entry first."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from cvfd.cell.panel import DEFAULT_PANEL_PATH, load_panel_spec
from cvfd.config import load_config
from cvfd.daemon.task_planning import plan_slot_task
from cvfd.errors import FreeMoveBlockedError
from cvfd.perception.look import plan_view_move
from cvfd.perception.prior import ViewConfig, slot_prior
from cvfd.planning import planner
from cvfd.planning.check import check_trajectory
from cvfd.planning.phase_entry import joined_entry, screw_point
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.skill.gripper_events import GripperAction
from cvfd.skill.skill import PlanWaypoint, learn_skill
from sim_backend.session import DEFAULT_T_HAND_CAM, SimSession

CFG = load_config()
FAST = dataclasses.replace(CFG, time_scaling=dataclasses.replace(CFG.time_scaling, speed_factor=1.0))
OFF = dataclasses.replace(FAST, cell=dataclasses.replace(FAST.cell, join_inside_roi=False))
#: The harvest after the look at the slot below it (a bottom-up harvest's usual neighbour).
SLOT, BELOW = (2, 2), (2, 1)


def _waypoint(T: pin.SE3, enters: bool, centre=None, radius=0.0, action=None) -> PlanWaypoint:
    return PlanWaypoint(T, "slot", 0, enters, action, None, centre, radius)


ENTRY_T = pin.SE3(np.eye(3), np.array([0.3, 0.0, 0.3]))
NEXT_T = pin.SE3(pin.utils.rotate("z", 0.4), np.array([0.5, 0.0, 0.3]))
CENTRE = np.array([0.55, 0.0, 0.3])


def test_a_tcp_inside_the_roi_joins_the_first_screw_at_its_nearest_point():
    entry, following = _waypoint(ENTRY_T, True, CENTRE, 0.3), _waypoint(NEXT_T, False)
    tcp = pin.SE3(np.eye(3), np.array([0.42, 0.08, 0.3]))
    joined = joined_entry(tcp, entry, following)
    assert joined is not entry and joined.enters_phase and joined.roi_radius_m == entry.roi_radius_m
    # On the screw: the remainder from the joined pose is the same screw (its twist a
    # multiple of the whole one's).
    whole = pin.log6(ENTRY_T.inverse() * NEXT_T).vector
    part = pin.log6(ENTRY_T.inverse() * joined.T_base_tcp).vector
    share = float(part @ whole / (whole @ whole))
    assert 0.3 < share < 0.8 and np.allclose(part, share * whole, atol=1e-9)
    # The nearest of the screw's points (a finer search finds none nearer by more than its step).
    fine = [screw_point(ENTRY_T, NEXT_T, a) for a in np.linspace(0.0, 1.0, 1001)]
    best = min(np.linalg.norm(T.translation - tcp.translation) for T in fine)
    assert np.linalg.norm(joined.T_base_tcp.translation - tcp.translation) <= best + 0.003


@pytest.mark.parametrize(
    "entry, following, tcp",
    [
        # outside the ROI
        (_waypoint(ENTRY_T, True, CENTRE, 0.1), _waypoint(NEXT_T, False), np.array([0.42, 0.08, 0.3])),
        # the ROI not known
        (_waypoint(ENTRY_T, True), _waypoint(NEXT_T, False), np.array([0.42, 0.08, 0.3])),
        # a gripper action at the entry: reached as taught
        (
            _waypoint(ENTRY_T, True, CENTRE, 0.3, GripperAction.RELEASE),
            _waypoint(NEXT_T, False),
            np.array([0.42, 0.08, 0.3]),
        ),
        # the phase's only key pose: no screw to join
        (_waypoint(ENTRY_T, True, CENTRE, 0.3), _waypoint(NEXT_T, True), np.array([0.42, 0.08, 0.3])),
        # not a phase's entry
        (_waypoint(ENTRY_T, False, CENTRE, 0.3), _waypoint(NEXT_T, False), np.array([0.42, 0.08, 0.3])),
        # nearest to the entry itself
        (_waypoint(ENTRY_T, True, CENTRE, 0.3), _waypoint(NEXT_T, False), np.array([0.28, 0.0, 0.3])),
    ],
)
def test_where_nothing_is_joined_the_entry_stays_as_demonstrated(entry, following, tcp):
    assert joined_entry(pin.SE3(np.eye(3), tcp), entry, following) is entry


@pytest.fixture(scope="module")
def harvest():
    """How the daemon plans the harvest of ``SLOT`` from joint angles q with a config:
    a function (q, config) -> MotionPlan; and q after the look at ``BELOW``."""
    model = PandaModel()
    session = SimSession.build(seed=0)
    skill = learn_skill(session.teach_harvest((1, 2)), CFG.skill)
    spec = load_panel_spec(DEFAULT_PANEL_PATH)
    cell = CFG.cell.cell_model(model, spec)
    T = spec.nominal_slot_pose(SLOT)
    panel = CFG.cell.panel_model(model, spec, SLOT, T, CFG.cell.stems("harvest", []))

    def plan(q, config):
        return plan_slot_task(model, q, skill, config, T, cell, panel, None, collar_length_m=0.04)

    view = ViewConfig(distance_m=CFG.perception.view_distance_m)
    look = plan_view_move(model, Q_READY, slot_prior(spec, BELOW), DEFAULT_T_HAND_CAM, view, cell=cell)
    return plan, look.stream.q[-1], model, T


def test_a_harvest_after_the_look_below_joins_its_approach_and_is_shorter(harvest):
    plan, q_look, model, T_base_slot = harvest
    joined, demonstrated = plan(q_look, FAST), plan(q_look, OFF)
    assert joined.joined_inside_roi and not demonstrated.joined_inside_roi
    assert "joining its first screw" in joined.steps[0].path.label
    assert "joining" not in demonstrated.steps[0].path.label
    assert joined.trajectory.duration < demonstrated.trajectory.duration - 0.15
    # From the join on, the same demonstrated key poses: the approach's end, the grasp, ...
    ends = [model.fk(s.path.q[-1]) for s in joined.steps[1:]]
    taught = [model.fk(s.path.q[-1]) for s in demonstrated.steps[1:]]
    for a, b in zip(ends, taught):
        assert np.linalg.norm(pin.log6(a.inverse() * b).vector) < 1e-3
    # ... and the joined pose on the approach screw of the demonstration.
    entry, pregrasp = model.fk(demonstrated.steps[0].path.q[-1]), ends[0]
    part = pin.log6(entry.inverse() * model.fk(joined.steps[0].path.q[-1])).vector
    whole = pin.log6(entry.inverse() * pregrasp).vector
    share = float(part @ whole / (whole @ whole))
    assert 0.2 < share <= 1.0 and np.linalg.norm(part - share * whole) < 2e-3
    # Every limit at 1 kHz, the TCP on the screws, a stop at the grasp and the release.
    report = check_trajectory(joined.trajectory, model.limits, model)
    assert report.ok and report.max_path_deviation_m < 1.5e-3
    for k, step in enumerate(joined.steps[:-1]):
        if step.action is not None:
            _, dq, _ = joined.trajectory.sample(joined.trajectory.segments[k].end_time)
            assert np.linalg.norm(dq) < 1e-9, "the arm rests where the hand acts"


def test_where_the_way_to_the_join_is_not_clear_the_demonstrations_entry_is_taken(harvest, monkeypatch):
    plan, q_look, _, _ = harvest
    checked = planner._FreeMove.checked

    def blocked_when_joining(self, q, T_from, T_to, label):
        if "joining" in label:
            raise FreeMoveBlockedError(f"{label}: blocked (test)")
        return checked(self, q, T_from, T_to, label)

    monkeypatch.setattr(planner._FreeMove, "checked", blocked_when_joining)
    motion = plan(q_look, FAST)
    assert "joining" not in motion.steps[0].path.label
    assert motion.trajectory.duration == pytest.approx(plan(q_look, OFF).trajectory.duration, abs=1e-6)


def test_from_outside_the_roi_the_plan_is_the_demonstrations(harvest):
    plan, _, _, _ = harvest
    assert "joining" not in plan(Q_READY, FAST).steps[0].path.label


def test_a_join_that_makes_the_task_slower_gives_way_to_the_demonstrations_entry(harvest, monkeypatch):
    import types

    plan, q_look, _, _ = harvest
    slow = types.SimpleNamespace(duration=60.0)  # what the comparison reads of a trajectory
    original = planner.plan_motion

    def slower_when_joined(*args, **kw):
        motion = original(*args, **kw)
        return dataclasses.replace(motion, trajectory=slow) if motion.joined_inside_roi else motion

    monkeypatch.setattr(planner, "plan_motion", slower_when_joined)
    kept = plan(q_look, FAST)
    assert not kept.joined_inside_roi and "joining" not in kept.steps[0].path.label
    assert kept.trajectory.duration == pytest.approx(plan(q_look, OFF).trajectory.duration, abs=1e-6)
    assert kept.trajectory.duration < slow.duration
