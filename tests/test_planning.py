import numpy as np
import pinocchio as pin
import pytest

from cvfd.errors import JointLimitError, PlanningError, UnreachablePoseError
from cvfd.planning.check import check_trajectory
from cvfd.planning.planner import plan_motion
from cvfd.planning.robot_model import Q_READY
from cvfd.planning.sclerp_rmrc import ScrewFollower
from cvfd.planning.timescale import TimeScalingConfig
from cvfd.skill.demonstration import Demonstration, TaskInstance, TaskKind
from cvfd.skill.skill import TaskPlan, learn_skill, transfer
from sim_backend.farmer import Farmer


@pytest.fixture(scope="module")
def transplant(panda):
    farmer = Farmer(panda, seed=3)
    L = farmer.layout
    demo = farmer.transplant(L.pod_pose(), L.slot_pose(0.0, 0.32))
    return farmer, learn_skill(demo)


def test_follow_keeps_the_screw_and_reaches_the_goal(panda):
    follower = ScrewFollower(panda)
    T0 = panda.fk(Q_READY)
    T1 = pin.SE3(pin.rpy.rpyToMatrix(0.3, 0.2, 0.5) @ T0.rotation, T0.translation + np.array([0.15, 0.2, -0.2]))
    path = follower.follow(Q_READY, T0, T1)
    for s, q in zip(path.s, path.q):
        err = pin.log6(panda.fk(q).inverse() * path.T_w_planned(s)).vector
        assert np.linalg.norm(err[:3]) < 1e-4 and np.linalg.norm(err[3:]) < 1e-3
    assert np.linalg.norm(pin.log6(panda.fk(path.q[-1]).inverse() * T1).vector[:3]) < 1e-4


@pytest.mark.parametrize("slot", [(0.1, 0.4), (-0.15, 0.25), (0.15, 0.46)])
def test_transferred_transplant_stays_on_screws_and_within_limits_at_1khz(panda, transplant, slot):
    farmer, skill = transplant
    L = farmer.layout
    task = TaskInstance({"pod": L.pod_pose(0.04, 0.0), "slot": L.slot_pose(*slot)})
    plan = transfer(skill, task)
    motion = plan_motion(panda, Q_READY, plan, time_scaling=TimeScalingConfig(speed_factor=1.0))
    report = check_trajectory(motion.trajectory, panda.limits, panda)
    assert report.ok
    assert report.max_velocity_ratio <= 1.0 and report.max_acceleration_ratio <= 1.0 and report.max_jerk_ratio <= 1.0
    assert report.max_path_deviation_m < 1e-3
    assert report.max_path_deviation_rad < np.radians(1.0)
    # Every key pose is reached to a tenth of a millimetre (insertion of 15 mm into 30 mm).
    for step, wp in zip(motion.steps, plan.waypoints):
        assert np.linalg.norm(panda.fk(step.path.q[-1]).translation - wp.T_w_tcp.translation) < 2e-4
    # Gripper actions ride on the right segments: grasp at the pod, release in the slot.
    acts = [(s.object_name, s.action.value) for s in motion.steps if s.action is not None]
    assert acts == [("pod", "grasp"), ("slot", "release")]


def test_lower_speed_factor_gives_a_longer_trajectory(panda, transplant):
    farmer, skill = transplant
    L = farmer.layout
    plan = transfer(skill, TaskInstance({"pod": L.pod_pose(), "slot": L.slot_pose(0.05, 0.35)}))
    fast = plan_motion(panda, Q_READY, plan, time_scaling=TimeScalingConfig(speed_factor=1.0))
    slow = plan_motion(panda, Q_READY, plan, time_scaling=TimeScalingConfig(speed_factor=0.3))
    assert slow.trajectory.duration > 1.5 * fast.trajectory.duration


def test_unreachable_slot_is_a_typed_error_not_a_partial_plan(panda, transplant):
    farmer, skill = transplant
    L = farmer.layout
    far = pin.SE3(L.slot_pose(0.0, 0.3).rotation, np.array([1.4, 0.0, 0.3]))
    with pytest.raises(UnreachablePoseError, match="cannot follow the screw"):
        plan_motion(panda, Q_READY, transfer(skill, TaskInstance({"pod": L.pod_pose(), "slot": far})))


def test_joint_limit_dead_end_is_a_typed_error(panda):
    q = Q_READY.copy()
    q[6] = 2.8  # wrist nearly at its limit, then asked to turn further
    T0 = panda.fk(q)
    T1 = T0 * pin.SE3(pin.utils.rotate("z", np.radians(150)), np.zeros(3))
    with pytest.raises(JointLimitError, match="at their limit"):
        ScrewFollower(panda).follow(q, T0, T1)


def test_bad_start_and_empty_plan(panda):
    follower = ScrewFollower(panda)
    T0 = panda.fk(Q_READY)
    q_bad = Q_READY.copy()
    q_bad[3] = 0.5  # joint 4 must stay below -0.0698 rad
    with pytest.raises(JointLimitError, match="outside the joint limits"):
        follower.follow(q_bad, T0, T0)
    with pytest.raises(PlanningError, match="finite"):
        follower.follow(np.full(7, np.nan), T0, T0)
    with pytest.raises(PlanningError, match="no waypoints"):
        plan_motion(panda, Q_READY, TaskPlan(kind=TaskKind.TRANSPLANT, waypoints=()))


def test_pose_only_demonstration_still_plans(panda):
    """A tracker recording has no joints and no gripper: the skill still transfers and plans."""
    farmer = Farmer(panda, seed=5)
    L = farmer.layout
    full = farmer.transplant(L.pod_pose(), L.slot_pose(0.0, 0.32))
    poses_only = Demonstration(t=full.t, T_w_tcp=full.T_w_tcp, task=full.task, kind=full.kind)
    skill = learn_skill(poses_only)
    assert skill.events == () and {p.object_name for p in skill.phases} == {"pod", "slot"}
    plan = transfer(skill, TaskInstance({"pod": L.pod_pose(), "slot": L.slot_pose(-0.1, 0.4)}))
    motion = plan_motion(panda, Q_READY, plan)
    assert motion.report.ok and all(s.action is None for s in motion.steps)


def test_harvest_transfers_and_plans(panda):
    farmer = Farmer(panda, seed=6)
    L = farmer.layout
    skill = learn_skill(farmer.harvest(L.slot_pose(0.0, 0.32), L.tray_pose()))
    plan = transfer(skill, TaskInstance({"slot": L.slot_pose(0.1, 0.42), "tray": L.tray_pose()}))
    motion = plan_motion(panda, Q_READY, plan)
    acts = [(s.object_name, s.action.value) for s in motion.steps if s.action is not None]
    assert acts == [("slot", "grasp"), ("tray", "release")]


def test_collision_model_sees_self_collision(panda):
    assert not panda.self_collision(Q_READY)
    folded = Q_READY.copy()
    folded[1], folded[3] = 1.7, -3.0  # shoulder forward, elbow fully bent: hand into the arm
    assert panda.self_collision(folded)
