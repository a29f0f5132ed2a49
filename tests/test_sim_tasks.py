"""The simulated workstation end to end: teach through the HAL, replay, transfer,
execute, judge; and the upper bound with ground-truth poses (tests only)."""

import numpy as np
import pinocchio as pin
import pytest

from cvfd.hal.types import JointTrajectory
from cvfd.planning.execute import GripperSettings, execute_motion
from cvfd.planning.planner import plan_motion
from cvfd.planning.timescale import TimeScalingConfig
from cvfd.skill.demonstration import TaskInstance
from cvfd.skill.gripper_events import GripperAction, detect_gripper_events
from cvfd.skill.skill import learn_skill, transfer
from sim_backend.judge import Failure, judge_harvest, judge_transplant
from sim_backend.session import SimSession
from cvfd.bench.upper_bound import go_ready, transplant_panel

TAUGHT = (1, 2)
SPEED = TimeScalingConfig(speed_factor=0.5)


@pytest.fixture(scope="module")
def taught():
    session = SimSession.build(seed=0)
    n0 = len(session.robot.executions)
    demo = session.teach_transplant(0, TAUGHT)
    verdict = judge_transplant(session.physics, TAUGHT, session.pod_name(0), session.robot.executions[n0:])
    return session, demo, verdict, session.last_recording


def test_teach_mode_records_a_successful_transplant(taught):
    session, demo, verdict, rec = taught
    assert verdict.success, verdict.reason
    assert demo.q is not None and demo.gripper_width is not None
    assert abs(1.0 / np.median(np.diff(demo.t)) - 100.0) < 1.0  # stored at 100 Hz
    assert np.allclose(np.diff(rec.t), 1e-3)  # the robot recorded at 1 kHz
    assert [e.action for e in detect_gripper_events(demo.gripper_width)] == [GripperAction.GRASP, GripperAction.RELEASE]


def _replay(session: SimSession, rec) -> None:
    """Replay the recorded joint stream, with the hand's actions where they happened."""
    events = detect_gripper_events(rec.gripper_width_m)
    start = 0
    for e in [*events, None]:
        end = len(rec.t) - 1 if e is None else e.index
        if end > start:
            q = rec.q[start : end + 1]
            dq = np.gradient(q, 1e-3, axis=0)
            result = session.robot.execute(JointTrajectory(np.arange(len(q)) * 1e-3, q, dq))
            assert result.completed, result.fault
        if e is not None:
            if e.action is GripperAction.GRASP:
                assert session.gripper.grasp(e.width_m, 0.05, 20.0, 0.004, 0.004).held
            else:
                session.gripper.move(session.gripper.max_width_m)
        start = end


def test_replayed_demonstration_succeeds_on_its_own_instance(taught):
    _, _, _, rec = taught
    fresh = SimSession.build(seed=0)  # the same panel arrival and tray
    n0 = len(fresh.robot.executions)
    _replay(fresh, rec)
    verdict = judge_transplant(fresh.physics, TAUGHT, fresh.pod_name(0), fresh.robot.executions[n0:])
    assert verdict.success, verdict.reason


@pytest.mark.parametrize(
    "name, T_slot_wrong",
    [
        ("offset 10 mm", pin.SE3(np.eye(3), np.array([0.010, 0.0, 0.0]))),
        ("tilted 15 deg", pin.SE3(pin.utils.rotate("x", np.radians(15.0)), np.zeros(3))),
    ],
)
def test_judge_rejects_bad_executions_with_reasons(taught, name, T_slot_wrong):
    _, demo, _, _ = taught
    session = SimSession.build(seed=0)
    skill = learn_skill(demo)
    sid = (1, 1)
    wrong = session.workcell.slot_pose(sid) * T_slot_wrong  # a slot pose that is off, in the slot's frame
    motion = plan_motion(
        session.model,
        session.robot.state().q,
        transfer(skill, TaskInstance({"pod": session.pod_pose(1), "slot": wrong})),
        time_scaling=SPEED,
    )
    n0 = len(session.robot.executions)
    execute_motion(motion, session.robot, session.gripper)
    verdict = judge_transplant(session.physics, sid, session.pod_name(1), session.robot.executions[n0:])
    assert not verdict.success
    expected = {Failure.POD_NOT_INSERTED, Failure.POD_HIT_RIM, Failure.FINGER_HIT_SLOT, Failure.POD_STILL_HELD}
    assert set(verdict.failures) & expected, verdict.reason


def test_a_hand_open_wide_approaches_a_grasp_with_the_modelled_opening(taught):
    """The collision model has the fingers at ``approach_width_m``: a hand opened wider
    (after a recovery, a harvest's release) is narrowed before the motion that grasps,
    not swept open past the neighbouring pods."""
    _, demo, _, _ = taught
    session = SimSession.build(seed=0)
    session.gripper.move(session.gripper.max_width_m)
    motion = plan_motion(
        session.model,
        session.robot.state().q,
        transfer(
            learn_skill(demo), TaskInstance({"pod": session.pod_pose(1), "slot": session.workcell.slot_pose((1, 1))})
        ),
        time_scaling=SPEED,
    )
    log: list[tuple[str, float]] = []
    move, execute = session.gripper.move, session.robot.execute
    session.gripper.move = lambda width_m, *a, **k: (log.append(("move", width_m)), move(width_m, *a, **k))[1]
    session.robot.execute = lambda trajectory: (log.append(("execute", session.gripper.width())), execute(trajectory))[
        1
    ]
    settings = GripperSettings()
    report = execute_motion(motion, session.robot, session.gripper, settings)
    assert report.completed
    assert log[0] == ("move", settings.approach_width_m)
    assert log[1] == ("execute", pytest.approx(settings.approach_width_m, abs=1e-3))


def test_harvest_taught_then_transferred_to_another_slot():
    # At growth 0.7 the foliage of the slot below does not yet reach this stem; fully
    # grown it sometimes does, and the judge then reports NEIGHBOUR_CAUGHT (the paper's
    # harvesting failure).
    session = SimSession.build(seed=1)
    session.workcell.plant_all(0.7)
    n0 = len(session.robot.executions)
    demo = session.teach_harvest(TAUGHT)
    first = judge_harvest(session.physics, TAUGHT, session.robot.executions[n0:])
    assert first.success, first.reason
    skill = learn_skill(demo)
    go_ready(session, SPEED)
    sid = (1, 1)
    # Bottom-up, as a harvest job goes: the plant below is gone, its foliage cannot
    # reach up between the fingers.
    session.workcell.remove_plant((1, 0))
    task = TaskInstance({"slot": session.workcell.slot_pose(sid), "tray": session.workcell.T_base_collection_tray})
    motion = plan_motion(session.model, session.robot.state().q, transfer(skill, task), time_scaling=SPEED)
    n0 = len(session.robot.executions)
    settings = GripperSettings()
    report = execute_motion(motion, session.robot, session.gripper, settings, leave_opening=True)
    verdict = judge_harvest(session.physics, sid, session.robot.executions[n0:])
    assert report.completed and verdict.success, verdict.reason
    # The release over the tray lets go at rest; nothing moves after it in this motion,
    # so the rest of its opening is left to the next motion (the daemon's look).
    (release,) = report.releases
    held = report.grasps[-1].width_m
    assert release.target_m == pytest.approx(held + settings.let_go_m)
    assert session.gripper.width() == pytest.approx(held + settings.let_go_m)
    assert report.opening_left_m == pytest.approx(held + settings.release_clearance_m)


@pytest.mark.slow
def test_upper_bound_with_true_slot_poses_over_the_default_panel():
    """Every slot of the default panel, planned as the daemon plans (cell model, panel
    check, turns and grasp tilts) from the true poses: the best perception could do. The
    60 deg tubes are the paper's 'different specification' trials; with the tilted grasps
    they succeed as well."""
    run = transplant_panel(seed=0, taught_slot=TAUGHT, speed=SPEED)
    assert len(run.verdicts) + len(run.unreachable) == 19
    assert not run.unreachable, run.unreachable
    assert run.successes == 19, {sid: v for sid, v in run.verdicts.items() if v != "success"}
    assert not run.operator_resets


def _rim_pixels(session, camera, sid, T_base_cam, offset_m):
    """Pixels of points on a circle ``offset_m`` outside (+) or inside (-) the mouth's rim,
    and their true z-depth in the camera."""
    tube = session.workcell.spec.tube_of(sid)
    r = tube.slot_diameter_m / 2 + offset_m
    phi = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    p_slot = np.column_stack([r * np.cos(phi), r * np.sin(phi), np.zeros_like(phi)])
    T_cam_slot = T_base_cam.inverse() * session.workcell.slot_pose(sid)
    p_cam = p_slot @ T_cam_slot.rotation.T + T_cam_slot.translation
    uv = camera.intrinsics.project(p_cam)
    return np.rint(uv).astype(int), p_cam[:, 2]


@pytest.mark.parametrize("noise", [False, True])
def test_slot_rim_in_the_depth_image_lies_where_the_truth_says(noise):
    from sim_backend.camera import SimCamera, SimCameraConfig

    session = SimSession.build(seed=3)
    sid = (1, 2)
    T_base_cam = session.workcell.slot_pose(sid) * pin.SE3(np.eye(3), np.array([0.0, 0.0, -0.25]))
    camera = SimCamera(
        session.workcell.world,
        lambda: T_base_cam,
        pin.SE3.Identity(),
        SimCameraConfig(noise=noise),
        rng=np.random.default_rng(0),
    )
    depth = camera.capture().depth_m
    (u_out, z_out), (u_in, z_in) = (_rim_pixels(session, camera, sid, T_base_cam, d) for d in (0.002, -0.002))
    outside = depth[u_out[:, 1], u_out[:, 0]]
    inside = depth[u_in[:, 1], u_in[:, 0]]
    # Just outside the rim: the collar's face at the mouth; just inside: deeper (the bore).
    valid = outside > 0
    sigma = camera.config.depth_noise_std_m(0.25)
    tol = 1e-5 if not noise else 4 * sigma + camera.config.depth_unit_m
    assert valid.mean() > (0.99 if not noise else 0.6)
    assert np.abs(outside[valid] - z_out[valid]).max() < tol
    assert np.all((inside == 0) | (inside > z_in + 0.005))


def test_collision_reflex_when_the_fingers_are_driven_into_a_tube():
    from cvfd.hal.types import FaultKind
    from cvfd.planning.sclerp_rmrc import ScrewFollower
    from cvfd.planning.timescale import time_scale
    from sim_backend.farmer import Layout

    session = SimSession.build(seed=0)
    session.gripper.move(0.015)  # fingers as around a pod (open, they would straddle the collar)
    T_slot = session.workcell.slot_pose((1, 2))
    follower = ScrewFollower(session.model)
    T0 = session.robot.T_base_tcp()
    T_pre = T_slot * Layout().T_slot_tcp(-0.08)
    T_deep = T_slot * Layout().T_slot_tcp(+0.03)  # the fingers cannot enter a 30 mm bore
    approach = follower.follow(session.robot.state().q, T0, T_pre)
    into = follower.follow(approach.q[-1], T_pre, T_deep)
    traj = time_scale([approach, into], session.model.limits, SPEED)
    result = session.robot.execute(JointTrajectory.from_trajectory(traj))
    assert not result.completed and result.fault.kind == FaultKind.COLLISION.value
    assert "finger" in str(result.fault) and "tube1" in str(result.fault)
    # it stopped at the obstacle: the TCP is short of the deep target, past the pre-pose
    along = (T_slot.inverse() * session.robot.T_base_tcp()).translation[2]
    assert -0.08 < along < 0.03


def test_full_job_through_zenoh_transplant_grow_harvest_store_agrees_with_judge(tmp_path, capsys):
    """The main job, smaller: the daemon on the simulated workstation, the conveyor over
    Zenoh; the farmer teaches both tasks, three slots are transplanted, the plants grow,
    the panel comes back and every planted slot is harvested. The store agrees with the
    judge on every task."""
    import json

    from cvfd.daemon.settings import CellConfig
    from cvfd.daemon.store import Store
    from cvfd.cli.sim import run_sim

    code = run_sim(tmp_path, seed=0, max_slots=3)
    out = capsys.readouterr().out
    assert code == 0, out
    summary = json.loads((tmp_path / "summary.json").read_text())
    transplants = summary["jobs"]["transplant"]["tasks"]
    harvests = summary["jobs"]["harvest"]["tasks"]
    assert [t["slot"] for t in transplants] == [[0, 0], [0, 1], [0, 2]]
    assert all(t["judge"] == "success" and t["daemon_succeeded"] for t in transplants + harvests)
    assert sorted(t["slot"] for t in harvests) == [[0, 0], [0, 1], [0, 2]]  # (1, 2) was harvested by the farmer
    # a harvest is planned while the one before runs (its pose is the store's), the first
    # while the arm goes to the ready pose at the job's start
    ahead = [t["metrics"]["task_planned_ahead"] for t in harvests]
    assert ahead[0] is True and any(ahead[1:]), ahead
    # a tube's later transplants go for the pod while their place is planned
    during = [t["metrics"]["place_during_pick"] for t in transplants]
    assert during == [False, True, True], during
    assert all(t["slot_error_m"] < 0.002 for t in transplants)
    assert summary["jobs"]["transplant"]["panel_done"]["ended_by"] == "job_done"
    with Store(tmp_path / "cvfd.sqlite") as store:
        states = {r.slot_id: r.state for r in store.slots("P1")}
        tasks = store.tasks("P1")
        assert {k for k, v in states.items() if v == "harvested"} == {(0, 0), (0, 1), (0, 2), (1, 2)}
        assert all(v == "empty" for k, v in states.items() if k not in {(0, 0), (0, 1), (0, 2), (1, 2)})
        # every job task's store outcome is the judge's verdict
        by_slot = {(tuple(t["slot"]), "transplant"): t for t in transplants}
        by_slot.update({(tuple(t["slot"]), "harvest"): t for t in harvests})
        job_tasks = [t for t in tasks if t.outcome_reason != "taught by the farmer"]
        assert len(job_tasks) == 6
        for t in job_tasks:
            assert (t.status == "succeeded") == (by_slot[(t.slot_id, t.kind)]["judge"] == "success")
            assert t.metrics["cycle_s"] > 0 and "planning_s" in t.metrics
            # the grasp each plan was made at, one the configuration offers
            assert min(abs(t.metrics["grasp_tilt_deg"] - a) for a in CellConfig().grasp_tilts_deg) < 1e-9
            assert min(abs(t.metrics["turn_about_slot_axis_deg"] - a) for a in CellConfig().slot_turns_deg) < 1e-9
        assert len(store.demonstrations()) == 2


@pytest.mark.parametrize("clearance_m", [0.0, 0.03])
def test_release_opens_as_demonstrated_or_just_wider_than_the_pod(taught, clearance_m):
    from cvfd.planning.execute import GripperSettings
    from cvfd.planning.robot_model import Q_READY
    from cvfd.skill.skill import learn_skill, transfer

    _, demo, _, _ = taught
    session = SimSession.build(seed=0)
    skill = learn_skill(demo)
    sid = (1, 3)
    task = TaskInstance({"pod": session.pod_pose(1), "slot": session.workcell.slot_pose(sid)})
    motion = plan_motion(session.model, Q_READY, transfer(skill, task), time_scaling=SPEED)
    release = next(s for s in motion.steps if s.action is GripperAction.RELEASE)
    n0 = len(session.robot.executions)
    report = execute_motion(motion, session.robot, session.gripper, GripperSettings(release_clearance_m=clearance_m))
    assert report.completed, report.fault
    held = report.grasps[-1].width_m
    expected = release.gripper_width_m if clearance_m == 0.0 else min(release.gripper_width_m, held + clearance_m)
    assert session.gripper.width() == pytest.approx(expected, abs=1e-6)
    assert clearance_m == 0.0 or session.gripper.width() < release.gripper_width_m - 0.01  # really narrower
    verdict = judge_transplant(session.physics, sid, session.pod_name(1), session.robot.executions[n0:])
    assert verdict.success, verdict.reason


def test_a_steep_slot_blocked_at_the_demonstrated_grasp_is_done_with_the_hand_tilted(taught):
    """On the 60 deg tubes the hand, held as the farmer held it on a 45 deg tube, would
    touch the collar above; tilted about its closing axis it clears it, and the pod still
    goes in along the slot axis (the judge's verdict, in the simulated cell)."""
    from cvfd.errors import PlanningError
    from cvfd.planning.cell_model import CellModel, CollisionConfig, panel_obstacles
    from cvfd.planning.planner import plan_task

    _, demo, _, _ = taught
    skill = learn_skill(demo)
    sid = (2, 1)
    session = SimSession.build(seed=3)
    spec, T_slot = session.workcell.spec, session.workcell.slot_pose(sid)
    objects = {"pod": session.pod_pose(0), "slot": T_slot}
    panel = CellModel(
        session.model,
        panel_obstacles(spec, session.workcell.panel.T_base_panel, skip=(sid,)),
        CollisionConfig(margin_m=0.005),
    )
    q0 = session.robot.state().q
    with pytest.raises(PlanningError, match="collar"):
        plan_task(session.model, q0, skill, objects, time_scaling=SPEED, panel=panel)
    tilts = np.radians([0.0, 15.0, -15.0, 30.0])
    motion = plan_task(session.model, q0, skill, objects, time_scaling=SPEED, panel=panel, tilts_rad=tilts)
    assert motion.tilt_rad != 0.0
    n0 = len(session.robot.executions)
    report = execute_motion(motion, session.robot, session.gripper)
    verdict = judge_transplant(session.physics, sid, session.pod_name(0), session.robot.executions[n0:])
    assert report.completed and verdict.success, verdict.reason
