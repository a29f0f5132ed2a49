"""Panel registration in the daemon's jobs: a panel stopped far off is registered and
its slots planted; a panel further off than accepted is refused once, as a whole."""

from __future__ import annotations

import numpy as np

from cvfd.hal.sim_conditions import SimConditions
from workstation_fixtures import GOOD_SLOTS, PANEL

S1 = GOOD_SLOTS[0]
S2 = (3, 2)  # the far end of the row: the turn moves it most
#: Seed 0 with these conditions stops the panel about (14, -23) mm and -9.2 deg off:
#: its far tubes' slots lie about 45 mm from their nominal place.
FAR_OFF = SimConditions(conveyor_position_error_m=0.05, conveyor_yaw_error_deg=10.0)


def test_a_panel_stopped_far_off_is_registered_and_its_slots_planted(make_cell):
    c = make_cell(conditions=FAR_OFF)
    truth = c.session.workcell.panel
    nominal = c.session.workcell.spec.nominal_slot_pose(S2).translation
    assert np.linalg.norm(truth.T_base_slot(S2).translation - nominal) > 0.025  # beyond the slot prior's reach
    _, done = c.run_panel([S1, S2], timeout_s=120)
    (reg,) = c.of("panel_registered")
    assert reg["registered"] and abs(reg["yaw_deg"]) > 5.0, reg
    centre = c.session.workcell.spec.centre_in_panel_m
    true_shift = (truth.T_base_panel.act(centre) - c.session.workcell.spec.T_base_panel.act(centre))[:2]
    assert np.allclose(np.array(reg["shift_mm"]) * 1e-3, true_shift, atol=0.002), (reg, true_shift)
    assert done["ended_by"] == "job_done" and sorted(done["done"]) == sorted(f"{s[0]},{s[1]}" for s in (S1, S2))
    results = c.of("task_result")
    assert len(results) == 2 and all(r["succeeded"] for r in results)
    assert set(c.session.physics.seated.values()) == {S1, S2}  # the simulator's truth agrees
    stored = c.ws.store.panel(PANEL).pose
    assert stored is not None and np.linalg.norm(stored.translation - truth.T_base_panel.translation) < 0.003
    assert c.ws.status()["panel_registration"]["registered"]


def test_a_panel_further_off_than_accepted_is_refused_once_before_any_slot(make_cell):
    c = make_cell(registration={"max_shift_m": 0.002})  # seed 0 stops about 5 mm off
    n_exec = len(c.session.robot.executions)
    _, done = c.run_panel([S1, S2])
    (reg,) = c.of("panel_registered")
    assert not reg["registered"] and reg["check"] == "too_far" and "re-dock" in reg["message"]
    assert done["ended_by"] == "abort" and done["not_started"] == [f"{s[0]},{s[1]}" for s in (S1, S2)]
    assert "re-dock" in done["reason"] and not c.of("task_result")
    assert [e for e in c.of("alert") if e.get("kind") == "panel_registration"]
    assert c.ws.store.panel(PANEL).pose is None
    # only the looks (the board, the panel) and the way back moved the arm
    assert len(c.session.robot.executions) - n_exec <= 6


def test_a_hand_open_wide_narrows_during_the_job_start_not_before_the_first_task(make_cell):
    c = make_cell()
    c.session.gripper.move(c.session.gripper.max_width_m)  # as after homing or teaching
    t0 = c.session.robot.clock.now_s
    _, done = c.run_panel([S1], timeout_s=120)
    (result,) = c.of("task_result")
    assert done["ended_by"] == "job_done" and result["succeeded"]
    # At rest before the first grasp, 40 mm of narrowing at 0.1 m/s would be 0.4 s more;
    # the task's hand time is its grasp (from 10 mm wider than the pod) and release.
    settings = c.ws.settings.gripper
    at_rest = (c.session.gripper.max_width_m - settings.approach_width_m) / settings.open_speed_m_s
    grasp = settings.close_ahead_m / settings.grasp_speed_m_s
    assert result["metrics"]["gripper_s"] < grasp + at_rest / 2, result["metrics"]
    assert result["metrics"]["robot_t0_s"] > t0  # the job's start ran first
