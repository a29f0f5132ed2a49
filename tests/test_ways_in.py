"""Other ways into a phase: where the demonstrated free-space move would touch the
cell's nominal copy of the panel or tray, the way in checked against the phase's own
model, or by way of a standoff on the phase's first screw; the screws stay as taught."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from cvfd.config import load_config
from cvfd.daemon.task_planning import plan_slot_task
from cvfd.errors import ConfigError, FreeMoveBlockedError, PlanningError
from cvfd.cell.panel import DEFAULT_PANEL_PATH, load_panel_spec
from cvfd.planning.planner import _approach_direction, _FreeMove
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.planning.sclerp_rmrc import ScrewFollower
from cvfd.skill.demo_io import read_demonstration
from cvfd.skill.demonstration import TaskInstance
from cvfd.skill.skill import learn_skill, transfer

CFG = load_config()
SPEC = load_panel_spec(DEFAULT_PANEL_PATH)
SLOT = (1, 1)
#: A free-move margin so wide that the demonstrated way to the pod touches the tray's
#: nominal copy (the sapling tray at 10 cm), though the tray model at the task's margin
#: (5 mm) is clear.
WIDE_MARGIN_M = 0.10


@pytest.fixture(scope="module")
def skill(taught):
    return learn_skill(read_demonstration(taught["path"]), CFG.skill)


@pytest.fixture(scope="module")
def model():
    return PandaModel()


def _plan(model, skill, other_ways_in: bool, margin_m: float):
    cell = dataclasses.replace(CFG.cell, collision_margin_m=margin_m, other_ways_in=other_ways_in)
    settings = dataclasses.replace(CFG, cell=cell)
    T = SPEC.nominal_slot_pose(SLOT)
    return plan_slot_task(
        model,
        Q_READY,
        skill,
        settings,
        T,
        cell.cell_model(model, SPEC),
        cell.panel_model(model, SPEC, SLOT, T),
        0,
        list(range(1, cell.n_pod_cells)),
        turns_rad=(0.0,),
    )


@pytest.mark.slow
def test_a_blocked_way_in_plans_another_way_and_keeps_the_screws(model, skill):
    with pytest.raises(PlanningError, match="free-space move"):
        _plan(model, skill, other_ways_in=False, margin_m=WIDE_MARGIN_M)
    other = _plan(model, skill, other_ways_in=True, margin_m=WIDE_MARGIN_M)
    usual = _plan(model, skill, other_ways_in=False, margin_m=CFG.cell.collision_margin_m)
    # The demonstrated screws end where they did: the same key poses, the same gripper actions.
    screws = [(s.object_name, s.action, model.fk(s.path.q[-1])) for s in other.steps if s.constrained]
    expected = [(s.object_name, s.action, model.fk(s.path.q[-1])) for s in usual.steps if s.constrained]
    assert [(o, a) for o, a, _ in screws] == [(o, a) for o, a, _ in expected]
    for (_, _, T), (_, _, T_usual) in zip(screws, expected):
        assert np.linalg.norm(pin.log6(T.inverse() * T_usual).vector) < 1e-3
    # The way in keeps the task's margin from the tray and its pods (the phase's model).
    tray = CFG.cell.tray_model(model, 0, left=range(1, CFG.cell.n_pod_cells))
    way_to_pod = next(s for s in other.steps if not s.constrained and s.object_name == "pod")
    from cvfd.planning.cell_model import path_contact

    assert path_contact(tray, way_to_pod.path.q) is None


@pytest.mark.slow
def test_a_standoff_goes_in_along_the_phases_first_screw(model, skill):
    plan = transfer(skill, TaskInstance({"pod": CFG.cell.T_base_pod(0), "slot": SPEC.nominal_slot_pose(SLOT)}))
    n = next(k for k, wp in enumerate(plan.waypoints) if wp.enters_phase and wp.object_name == "slot")
    direction = _approach_direction(plan, n)
    assert direction is not None and abs(np.linalg.norm(direction) - 1.0) < 1e-9
    # The slot phase's first screw goes towards the slot's mouth: so does the line in.
    slot = SPEC.nominal_slot_pose(SLOT)
    towards_mouth = slot.translation - plan.waypoints[n].T_base_tcp.translation
    assert float(direction @ towards_mouth) > 0.0

    class Blocking(_FreeMove):
        """Touches whenever the move comes to the phase entry from further than 70 mm."""

        def checked(self, q, T_from, T_to, label):
            path = super().checked(q, T_from, T_to, label)
            at_entry = np.allclose(T_to.translation, entry.translation, atol=1e-9)
            if at_entry and np.linalg.norm(T_from.translation - T_to.translation) > 0.07:
                raise FreeMoveBlockedError(f"{label}: blocked (test)")
            return path

    follower = ScrewFollower(model, CFG.planning)
    q_pod = Q_READY
    T_from = model.fk(q_pod)
    entry = plan.waypoints[n].T_base_tcp
    T_near = pin.SE3(entry.rotation, entry.translation - 0.06 * direction)  # a start 60 mm back along the line
    q_near = follower.follow(Q_READY, T_from, T_near, label="to start").q[-1]
    move = Blocking(follower, None, None, None, True, "slot")
    paths = move.other_way_in(q_near, T_near, entry, "3: free to slot", None, direction, (0.03, 0.06))
    assert len(paths) == 1  # 60 mm: not blocked, the direct way
    far = pin.SE3(entry.rotation, entry.translation + np.array([-0.15, 0.1, 0.1]))
    q_far = follower.follow(Q_READY, T_from, far, label="to far").q[-1]
    paths = move.other_way_in(q_far, far, entry, "3: free to slot", None, direction, (0.03, 0.06))
    assert len(paths) == 2 and "standoff" in paths[0].label
    via = model.fk(paths[0].q[-1])
    back = entry.translation - via.translation
    assert np.linalg.norm(back) == pytest.approx(0.03, abs=1e-3)  # the first standoff that clears
    assert np.allclose(back / np.linalg.norm(back), direction, atol=1e-2)
    with pytest.raises(FreeMoveBlockedError):
        move.other_way_in(q_far, far, entry, "3: free to slot", None, None, (0.03,))  # no line: no standoff


def test_the_ways_in_are_configured_and_checked():
    assert CFG.cell.ways_in == CFG.cell.approach_standoffs_m and CFG.cell.other_ways_in
    assert dataclasses.replace(CFG.cell, other_ways_in=False).ways_in is None
    for bad in ((0.0,), (0.5,), (0.01,) * 5, ("a",)):
        with pytest.raises(ConfigError, match="approach_standoffs_m"):
            dataclasses.replace(CFG.cell, approach_standoffs_m=bad)
