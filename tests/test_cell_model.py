"""cvfd's own collision model of the cell, and the joint-space free moves it allows."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from cvfd.daemon.settings import CellConfig
from cvfd.errors import ConfigError, PlanningError
from cvfd.cell.panel import DEFAULT_PANEL_PATH, load_panel_spec
from cvfd.planning.cell_model import CellModel, CollisionConfig, box, panel_obstacles, path_contact
from cvfd.planning.planner import plan_motion
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.planning.sclerp_rmrc import ScrewFollower
from cvfd.planning.timescale import TimeScalingConfig
from cvfd.skill.demonstration import TaskInstance
from cvfd.skill.skill import learn_skill, transfer

SPEC = load_panel_spec(DEFAULT_PANEL_PATH)
FAST = TimeScalingConfig(speed_factor=1.0)


@pytest.fixture(scope="module")
def model():
    return PandaModel()


@pytest.fixture(scope="module")
def cell(model):
    return CellModel(model, panel_obstacles(SPEC) + CellConfig().obstacles())


def _q_at(model, T_goal):
    return ScrewFollower(model).follow(Q_READY, model.fk(Q_READY), T_goal).q[-1]


def test_ready_pose_is_clear_and_a_tcp_inside_a_collar_is_not(model, cell):
    assert cell.first_contact(Q_READY) is None
    T_slot = SPEC.nominal_slot_pose((1, 2))
    # the TCP 1 cm inside the slot's mouth: the fingers are in the collar's bore
    q_in = _q_at(model, T_slot * pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.01])))
    contact = cell.first_contact(q_in)
    assert contact is not None and ("collar" in contact or "tube" in contact), contact
    # 0.3 m back along the axis: clear
    q_out = _q_at(model, T_slot * pin.SE3(np.eye(3), np.array([0.0, 0.0, -0.3])))
    assert cell.first_contact(q_out) is None
    assert cell.joint_line_contact(q_out, q_in) is not None
    assert cell.joint_line_contact(Q_READY, q_out) is None


def test_margin_counts(model):
    T = model.fk(Q_READY)
    fingertip_z = T.translation[2]
    # a box whose top is 2 cm below the TCP: clear with a 1 cm margin, not with 5 cm
    top = fingertip_z - 0.02
    obstacle = [box("block", [T.translation[0], T.translation[1], top - 0.05], [0.1, 0.1, 0.1])]
    assert CellModel(model, obstacle, CollisionConfig(margin_m=0.01)).first_contact(Q_READY) is None
    assert CellModel(model, obstacle, CollisionConfig(margin_m=0.05)).first_contact(Q_READY) is not None
    with pytest.raises(ConfigError):
        CollisionConfig(margin_m=-0.01)


def test_cell_obstacles_are_where_the_cell_config_says():
    cell = CellConfig()
    tray, collect, table = cell.obstacles()
    assert tray.T_base_obj.translation[2] + tray.geometry.halfSide[2] == pytest.approx(cell.sapling_tray_position_m[2])
    assert collect.T_base_obj.translation[2] + collect.geometry.halfSide[2] == pytest.approx(
        cell.collection_tray_position_m[2]
    )
    assert table.T_base_obj.translation[2] + table.geometry.halfSide[2] == pytest.approx(cell.table_top_z_m)


@pytest.fixture(scope="module")
def transplant_skill(model):
    from sim_backend.farmer import Farmer

    farmer = Farmer(model, seed=0)
    L = farmer.layout
    return learn_skill(farmer.transplant(L.pod_pose(), SPEC.nominal_slot_pose((1, 2)))), L


def test_free_moves_with_an_empty_hand_become_joint_lines_where_clear(model, cell, transplant_skill):
    skill, L = transplant_skill
    task = TaskInstance({"pod": CellConfig().T_base_pod(4), "slot": SPEC.nominal_slot_pose((0, 2))})
    screws = plan_motion(model, Q_READY, transfer(skill, task), time_scaling=FAST)
    lines = plan_motion(model, Q_READY, transfer(skill, task), time_scaling=FAST, cell=cell, check_path_deviation=True)
    on_screw = [s.path.on_screw for s in lines.steps]
    assert on_screw[0] is False and all(on_screw[1:]), on_screw  # only the empty-hand free move
    assert np.allclose(lines.steps[0].path.q[-1], screws.steps[0].path.q[-1])  # the same end
    # the joint line is the shorter way to the same joints (16 % on this slot)
    assert lines.trajectory.segments[0].duration < 0.9 * screws.trajectory.segments[0].duration
    assert lines.trajectory.duration < screws.trajectory.duration
    assert lines.report.max_path_deviation_m < 1e-3  # the screws that remain are still followed


def test_a_blocked_free_move_keeps_its_screw_or_is_refused(model, transplant_skill):
    skill, L = transplant_skill
    task = TaskInstance({"pod": CellConfig().T_base_pod(4), "slot": SPEC.nominal_slot_pose((0, 2))})
    # a block where the joint-space sweep passes the hand, 7 cm from the screw's way
    # (and in the carry's: the plan is the way to the pod alone)
    block = CellModel(model, [box("block", [0.388, -0.181, 0.446], [0.04] * 3)], CollisionConfig(margin_m=0.0))
    full = transfer(skill, task)
    to_pod = replace(full, waypoints=full.waypoints[: next(n for n, w in enumerate(full.waypoints) if w.action)])
    plan = plan_motion(model, Q_READY, to_pod, time_scaling=FAST, cell=block)
    first = plan.steps[0]
    assert block.joint_line_contact(first.path.q[0], first.path.q[-1]) is not None  # it is in the line's way
    assert first.path.on_screw and path_contact(block, first.path.q) is None  # so the move stays the screw
    # a wall between the ready pose and the tray, in the way of both: refused before moving
    wall = CellModel(model, [box("wall", [0.40, -0.20, 0.20], [0.6, 0.02, 0.4])], CollisionConfig(margin_m=0.0))
    with pytest.raises(PlanningError, match="wall"):
        plan_motion(model, Q_READY, transfer(skill, task), time_scaling=FAST, cell=wall)


def test_view_move_takes_the_clear_joint_line_or_refuses_before_moving():
    from cvfd.errors import PlanningError
    from cvfd.perception.look import capture_view
    from cvfd.perception.prior import ViewConfig, slot_prior
    from sim_backend.session import SimSession

    s = SimSession.build(seed=0)
    prior = slot_prior(s.workcell.spec, (0, 2))
    clear = CellModel(s.model, panel_obstacles(s.workcell.spec) + CellConfig().obstacles())
    n0 = len(s.robot.executions)
    cap = capture_view(s.robot, s.camera, s.model, prior, ViewConfig(), cell=clear, require_clear=True)
    assert cap.frame.depth_m.shape == (480, 640) and len(s.robot.executions) == n0 + 1
    assert 0.0 < cap.frame_wait_s < 5.0, "the wall time the camera took to deliver the frame"
    from cvfd.bench.upper_bound import go_ready

    go_ready(s, FAST)
    # a wall across the way: refused, and nothing moved
    T_cam = cap.T_base_cam
    wall = CellModel(
        s.model,
        [box("wall", (s.model.fk(s.robot.state().q).translation + T_cam.translation) / 2, [0.02, 0.6, 0.6])],
        CollisionConfig(margin_m=0.0),
    )
    n1 = len(s.robot.executions)
    with pytest.raises(PlanningError, match="not clear"):
        capture_view(s.robot, s.camera, s.model, prior, ViewConfig(), cell=wall, require_clear=True)
    assert len(s.robot.executions) == n1


def test_a_view_move_in_the_clear_is_one_straight_joint_move_to_the_view():
    from cvfd.perception.look import HAND_FRAME, capture_view, plan_view_move
    from cvfd.perception.prior import ViewConfig, slot_prior, view_pose_camera
    from sim_backend.session import SimSession

    s = SimSession.build(seed=0)
    spec = s.workcell.spec
    clear = CellModel(s.model, panel_obstacles(spec) + CellConfig().obstacles())
    capture_view(s.robot, s.camera, s.model, slot_prior(spec, (1, 2)), ViewConfig(), cell=clear, require_clear=True)
    q0 = s.robot.state().q
    prior = slot_prior(spec, (1, 3))
    move = plan_view_move(s.model, q0, prior, s.camera.T_hand_cam, ViewConfig(), cell=clear, require_clear=True)
    q = move.stream.q
    line = q[-1] - q0
    off_line = (q - q0) - np.outer((q - q0) @ line / (line @ line), line)
    assert np.abs(off_line).max() < 1e-9, "no stand-off: the straight joint line"
    T_cam = s.model.fk_frame(q[-1], HAND_FRAME) * s.camera.T_hand_cam
    goal = view_pose_camera(prior, ViewConfig())
    assert np.linalg.norm(T_cam.translation - goal.translation) < 1e-3
    # Without a cell model nothing says the line is clear: by way of the stand-off.
    screwed = plan_view_move(s.model, q0, prior, s.camera.T_hand_cam, ViewConfig())
    assert screwed.stream.times[-1] > move.stream.times[-1]


def test_panel_pose_from_a_slot_estimate_recovers_the_stopping_error():
    from cvfd.planning.cell_model import panel_pose_from_slot

    sid = (2, 3)
    assert np.allclose(
        panel_pose_from_slot(SPEC, sid, SPEC.nominal_slot_pose(sid)).homogeneous, SPEC.T_base_panel.homogeneous
    )
    # the conveyor stopped 8 mm off in x, 5 mm in y and turned the panel by 1.5 deg
    error = pin.SE3(pin.utils.rotate("z", np.radians(1.5)), np.array([0.008, -0.005, 0.0]))
    moved = error * SPEC.T_base_panel
    T_slot_seen = moved * SPEC.T_panel_tube(sid[0]) * SPEC.tube_of(sid).T_tube_slot(sid[1])
    assert np.allclose(panel_pose_from_slot(SPEC, sid, T_slot_seen).homogeneous, moved.homogeneous, atol=1e-9)
    # a slot tilted by its own scatter does not tilt the panel
    tilted = T_slot_seen * pin.SE3(pin.utils.rotate("y", np.radians(1.0)), np.zeros(3))
    R = panel_pose_from_slot(SPEC, sid, tilted).rotation
    assert abs(np.degrees(np.arccos(np.clip(R[2, 2], -1, 1)))) < 1e-6  # still upright


def test_a_task_whose_hand_would_touch_the_panel_is_refused_before_moving(model, transplant_skill):
    from cvfd.errors import PlanningError

    skill, L = transplant_skill
    sid = (0, 2)
    task = TaskInstance({"pod": CellConfig().T_base_pod(4), "slot": SPEC.nominal_slot_pose(sid)})
    clear = CellModel(model, panel_obstacles(SPEC, skip=(sid,)))
    clear = CellModel(model, clear.obstacles, CollisionConfig(margin_m=0.0))
    plan = plan_motion(model, Q_READY, transfer(skill, task), time_scaling=FAST, panel=clear)  # nothing in the way
    # a small block where the hand is when it lets the pod go: the insertion runs into it
    at_release = next(s.path.q[-1] for s in plan.steps if s.action is not None and s.object_name == "slot")
    p_hand = model.fk_frame(at_release, "panda_hand").translation
    blocked = CellModel(
        model, clear.obstacles + [box("block", p_hand, [0.02, 0.02, 0.02])], CollisionConfig(margin_m=0.0)
    )
    with pytest.raises(PlanningError, match="would bring .* block"):
        plan_motion(model, Q_READY, transfer(skill, task), time_scaling=FAST, panel=blocked)


def _post_beside_the_finger(model, T_slot: pin.SE3) -> CellModel:
    """A 6 mm post 3 cm from the slot axis, at the fingertips' depth, on the side the
    demonstrated roll puts a finger (the fingers close along the slot's x)."""
    import coal

    from cvfd.planning.cell_model import Obstacle

    T_post = T_slot * pin.SE3(np.eye(3), np.array([0.03, 0.0, -0.013]))
    return CellModel(
        model, [Obstacle("post", coal.Box(0.006, 0.006, 0.006), T_post, 0.006)], CollisionConfig(margin_m=0.0)
    )


def test_a_task_blocked_at_its_demonstrated_roll_is_planned_turned_about_the_slot_axis(model, transplant_skill):
    from cvfd.errors import PlanningError
    from cvfd.planning.planner import plan_task

    skill, _ = transplant_skill
    T_slot = SPEC.nominal_slot_pose((0, 2))
    objects = {"pod": CellConfig().T_base_pod(4), "slot": T_slot}
    post = _post_beside_the_finger(model, T_slot)
    with pytest.raises(PlanningError, match="finger.*post"):
        plan_task(model, Q_READY, skill, objects, time_scaling=FAST, panel=post)
    turns = (0.0, np.pi / 2)
    plan = plan_task(model, Q_READY, skill, objects, time_scaling=FAST, panel=post, turns_rad=turns)
    assert plan.turn_rad == pytest.approx(np.pi / 2)
    # Turned about the slot axis: the pod still goes in along it, to the same depth.
    T_end_demo = (
        T_slot.inverse() * plan_task(model, Q_READY, skill, objects, time_scaling=FAST).steps[-2].path.T_base_end
    )
    T_end = T_slot.inverse() * plan.steps[-2].path.T_base_end
    p, p_demo = T_end.translation, T_end_demo.translation
    assert p[2] == pytest.approx(p_demo[2], abs=1e-9)  # the depth along the axis
    assert np.linalg.norm(p[:2]) == pytest.approx(np.linalg.norm(p_demo[:2]), abs=1e-9)  # off the axis as shown
    assert np.allclose(T_end.rotation[:, 2], T_end_demo.rotation[:, 2], atol=0.05)  # the hand's approach axis
    assert abs(float(T_end.rotation[:, 0] @ T_end_demo.rotation[:, 0])) < 0.05  # but turned a quarter
    # Every turn blocked: one error naming each.
    blocked = CellModel(
        model,
        post.obstacles
        + _post_beside_the_finger(model, T_slot * pin.SE3(pin.utils.rotate("z", np.pi / 2), np.zeros(3))).obstacles,
        post.config,
    )
    with pytest.raises(
        PlanningError, match=r"2 tried\). Turned \+0 deg, tilted \+0 deg: .*post.*The others: 1 would touch"
    ):
        plan_task(model, Q_READY, skill, objects, time_scaling=FAST, panel=blocked, turns_rad=turns)
    with pytest.raises(PlanningError, match="no 'tray'"):
        plan_task(model, Q_READY, skill, objects, turn_object="tray")
    # What planned for the slot before goes first, even where the demonstrated roll plans.
    remembered = plan_task(model, Q_READY, skill, objects, time_scaling=FAST, turns_rad=turns, first=(np.pi / 2, 0.0))
    assert remembered.turn_rad == pytest.approx(np.pi / 2)


def test_slot_turns_and_grasp_tilts_config():
    assert CellConfig().slot_turns_rad[0] == 0.0
    assert CellConfig(slot_turns_deg=[0, 45]).slot_turns_rad == pytest.approx((0.0, np.pi / 4))
    for bad in ([], [0, 200], ["x"], [True]):
        with pytest.raises(ConfigError, match="slot_turns_deg"):
            CellConfig(slot_turns_deg=bad)
    assert CellConfig().grasp_tilts_rad[0] == 0.0
    assert CellConfig(grasp_tilts_deg=[0, -15]).grasp_tilts_rad == pytest.approx((0.0, -np.pi / 12))
    for bad in ([], [0, 60], "15", [None]):  # beyond +-45 deg the pads would hardly hold a pod
        with pytest.raises(ConfigError, match="grasp_tilts_deg"):
            CellConfig(grasp_tilts_deg=bad)


def test_cell_config_builds_the_cell_and_the_panel_check_models(model):
    cfg = CellConfig()
    names = {o.name for o in cfg.cell_model(model, SPEC).obstacles}
    assert {"sapling_tray", "collection_tray", "table", "tube1/slot0/collar"} <= names
    sid = (1, 0)
    panel = cfg.panel_model(model, SPEC, sid, SPEC.nominal_slot_pose(sid))
    assert panel.config.margin_m == cfg.task_check_margin_m
    panel_names = {o.name for o in panel.obstacles}
    assert "tube1/slot0/collar" not in panel_names and "tube1/slot1/collar" in panel_names
    assert "table" not in panel_names  # the panel only: the rest is the free moves' business
    assert cfg.panel_model(model, SPEC, sid, None) is None  # slot not seen: nothing to check against
    assert CellConfig(check_task_against_panel=False).panel_model(model, SPEC, sid, SPEC.nominal_slot_pose(sid)) is None


def test_the_pods_left_in_the_tray_and_the_held_pod_are_checked(model, transplant_skill):
    from cvfd.planning.planner import plan_task

    skill, L = transplant_skill
    cell_cfg = CellConfig()
    objects = {"pod": cell_cfg.T_base_pod(4), "slot": SPEC.nominal_slot_pose((0, 2))}
    tray = cell_cfg.tray_model(model, 4)
    assert len(tray.obstacles) == 1 + cell_cfg.n_pod_cells - 5  # the block, and the cells after the one picked
    plan = plan_task(model, Q_READY, skill, objects, time_scaling=FAST, tray=tray, pod_size_m=cell_cfg.pod_size_m)
    pod_steps = [st for st in plan.steps if st.object_name == "pod"]
    assert pod_steps and all(path_contact(tray, st.path.q) is None for st in pod_steps)
    # a pod left where the fingers close (a pocket not emptied): refused before anything moves
    in_the_way = CellModel(
        model,
        [box("stray pod", cell_cfg.T_base_pod(4).translation + [0.0, 0.016, -0.02], [0.015, 0.015, 0.04])],
        CollisionConfig(margin_m=0.0),
    )
    with pytest.raises(PlanningError, match="sapling tray"):
        plan_task(model, Q_READY, skill, objects, time_scaling=FAST, tray=in_the_way)
    # the held pod hangs below the fingers: a block the empty hand would pass over stops the pod
    lift = next(st for st in plan.steps if st.object_name == "slot" and not st.constrained)  # the carry
    T_mid = model.fk(lift.path.q[len(lift.path.q) // 2])
    below = CellModel(
        model, [box("block", T_mid.translation + [0.0, 0.0, -0.06], [0.05, 0.05, 0.03])], CollisionConfig(margin_m=0.0)
    )
    assert path_contact(below, lift.path.q) is None  # the arm alone clears it
    with pytest.raises(PlanningError, match="pod in the hand"):
        plan_task(model, Q_READY, skill, objects, time_scaling=FAST, cell=below, pod_size_m=cell_cfg.pod_size_m)


@pytest.fixture(scope="module")
def harvest_skill(model):
    from sim_backend.farmer import Farmer

    farmer = Farmer(model, seed=0)
    return learn_skill(farmer.harvest(SPEC.nominal_slot_pose((1, 2)), farmer.layout.tray_pose()))


def test_a_harvest_whose_fingers_would_touch_the_collection_tray_is_refused(model):
    from cvfd.errors import ContactForeseenError
    from cvfd.planning.planner import plan_task
    from sim_backend.farmer import Farmer, Layout

    # a farmer who lets go of the plant 3 cm inside the tray's opening
    farmer = Farmer(model, layout=Layout(approach_height_m=-0.03))
    skill = learn_skill(farmer.harvest(SPEC.nominal_slot_pose((1, 2)), farmer.layout.tray_pose()))
    for extents, fits in (((0.20, 0.24, 0.10), True), ((0.20, 0.07, 0.10), False)):
        cell = CellConfig(collection_tray_extents_m=extents)
        objects = {"slot": SPEC.nominal_slot_pose((1, 2)), "tray": cell.T_base_collection_tray}
        if fits:  # the shipped tray: the open fingers go in
            plan = plan_task(
                model, Q_READY, skill, objects, time_scaling=FAST, collection=cell.collection_tray_model(model)
            )
            assert plan.steps[-1].object_name == "tray"
            continue
        with pytest.raises(ContactForeseenError, match="finger.*collection_tray/wall") as refused:
            plan_task(model, Q_READY, skill, objects, time_scaling=FAST, collection=cell.collection_tray_model(model))
        assert refused.value.what == "collection tray"


def test_a_harvest_carrying_its_plant_into_something_is_refused(model, harvest_skill):
    from cvfd.planning.planner import plan_task

    objects = {"slot": SPEC.nominal_slot_pose((1, 2)), "tray": CellConfig().T_base_collection_tray}
    plan = plan_task(model, Q_READY, harvest_skill, objects, time_scaling=FAST)
    carry = next(st for st in plan.steps if st.object_name == "tray" and not st.constrained)
    T_mid = model.fk(carry.path.q[len(carry.path.q) // 2])
    block = CellModel(model, [box("block", T_mid.translation, [0.04, 0.04, 0.04])], CollisionConfig(margin_m=0.0))
    with pytest.raises(PlanningError, match="what it grasped in the hand"):
        plan_task(model, Q_READY, harvest_skill, objects, time_scaling=FAST, cell=block)


def test_the_stems_of_the_slots_that_may_hold_a_plant_are_in_the_task_check(model):
    cfg = CellConfig()
    sid = (1, 0)
    stems = cfg.stems("harvest", [(1, 1), (1, 0), (0, 0)])
    assert stems.out_m == cfg.grown_stem_out_m and cfg.stems("transplant", []).out_m == cfg.sapling_stem_out_m
    panel = cfg.panel_model(model, SPEC, sid, SPEC.nominal_slot_pose(sid), stems)
    by_name = {o.name: o for o in panel.obstacles}
    # The slot being worked keeps neither its collar nor its stem; the others' stems stand out.
    assert {"tube1/slot1/stem", "tube0/slot0/stem"} <= set(by_name) and "tube1/slot0/stem" not in by_name
    assert not any(
        n.endswith("/stem")
        for n in {o.name for o in cfg.panel_model(model, SPEC, sid, SPEC.nominal_slot_pose(sid)).obstacles}
    )
    stem = by_name["tube1/slot1/stem"]
    in_slot = SPEC.nominal_slot_pose((1, 1)).actInv(stem.T_base_obj)
    assert np.allclose(in_slot.translation, [0.0, 0.0, -cfg.grown_stem_out_m / 2], atol=1e-9)  # out of the mouth
    assert np.allclose(in_slot.rotation[:, 2], [0.0, 0.0, 1.0], atol=1e-9)  # along the slot axis
    assert stem.geometry.radius == pytest.approx(cfg.stem_diameter_m / 2)
    assert 2 * stem.geometry.halfLength == pytest.approx(cfg.grown_stem_out_m)
    with pytest.raises(ConfigError, match="cell.grown_stem_out_m"):
        CellConfig(grown_stem_out_m=0.0)


def test_the_daemon_checks_a_task_against_the_stems_its_store_records(model, tmp_path):
    """The job runner's panel model: stems where the store's slots may hold a plant
    (planted, unknown, needing attention), none where they are empty or harvested."""
    from contextlib import contextmanager
    from types import SimpleNamespace

    from cvfd.daemon.job_runner import JobRunner
    from cvfd.daemon.store import SLOT_EMPTY, SLOT_HARVESTED, SLOT_NEEDS_ATTENTION, SLOT_PLANTED, Store
    from cvfd.daemon.settings import CvfdConfig

    store = Store(tmp_path / "cvfd.db")
    store.panel_arrived("P1", SPEC.name)
    states = {
        (1, 1): SLOT_PLANTED,
        (1, 2): SLOT_HARVESTED,
        (2, 0): SLOT_NEEDS_ATTENTION,
        (0, 0): SLOT_EMPTY,
        (1, 0): SLOT_PLANTED,
    }
    for s, state in states.items():
        store.set_slot("P1", s, state)

    @contextmanager
    def locked_store():
        yield store

    host = SimpleNamespace(
        settings=CvfdConfig(),
        devices=None,
        model=model,
        robot=None,
        machine=None,
        segmenter=None,
        data_dir=tmp_path,
        locked_store=locked_store,
    )
    runner = JobRunner(host)
    runner.new_job("P1", SPEC, "harvest", [])
    panel = runner._panel_model(SPEC, (1, 0), SPEC.nominal_slot_pose((1, 0)), "harvest")
    assert {o.name for o in panel.obstacles if o.name.endswith("/stem")} == {"tube1/slot1/stem", "tube2/slot0/stem"}
    store.close()
