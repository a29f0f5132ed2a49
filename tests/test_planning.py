import numpy as np
import pinocchio as pin
import pytest

from cvfd.errors import JointLimitError, PlanningError, UnreachablePoseError
from cvfd.planning.check import check_trajectory
from cvfd.planning.planner import plan_motion
from cvfd.planning.robot_model import Q_READY
from cvfd.planning.sclerp_rmrc import RmrcConfig, ScrewFollower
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
        err = pin.log6(panda.fk(q).inverse() * path.T_base_planned(s)).vector
        assert np.linalg.norm(err[:3]) < 1e-4 and np.linalg.norm(err[3:]) < 1e-3
    assert np.linalg.norm(pin.log6(panda.fk(path.q[-1]).inverse() * T1).vector[:3]) < 1e-4


#: The arm bent low over the panel's lowest slots (rad): not singular, but the Jacobian's
#: smallest singular value is 0.009 (0.22 at the ready pose).
Q_BENT_LOW = np.array([0.661, -0.009, -0.355, -2.663, 1.023, 3.35, 0.016])


def _hardest_direction(panda, q):
    """TCP pose at q, and the unit body translation the arm is worst at (smallest singular value)."""
    T, J = panda.fk_jacobian(q)
    U, sigma, _ = np.linalg.svd(J)
    assert sigma[-1] < 0.01
    return T, U[:3, -1] / np.linalg.norm(U[:3, -1])


def test_follow_near_a_singularity_halves_its_steps_and_keeps_the_tcp_on_the_screw(panda):
    """Near a singularity the joints turn fast for a small TCP step: linear joint
    interpolation between waypoints would leave the screw, so the follower makes the
    waypoints denser there, and every waypoint is still on the screw."""
    cfg = RmrcConfig()
    T0, v = _hardest_direction(panda, Q_BENT_LOW)
    T1 = T0 * pin.SE3(np.eye(3), 0.02 * v)
    path = ScrewFollower(panda, cfg).follow(Q_BENT_LOW, T0, T1)
    nominal = cfg.max_step_m / 0.02
    assert np.diff(path.s).min() < 0.75 * nominal  # halved somewhere
    for k in range(len(path.s)):
        err = pin.log6(panda.fk(path.q[k]).inverse() * path.T_base_planned(path.s[k])).vector
        assert np.linalg.norm(err[:3]) <= cfg.tolerance_m and np.linalg.norm(err[3:]) <= cfg.tolerance_rad
    for k in range(len(path.s) - 1):
        q_mid = 0.5 * (path.q[k] + path.q[k + 1])
        err = pin.log6(panda.fk(q_mid).inverse() * path.T_base_planned(0.5 * (path.s[k] + path.s[k + 1]))).vector
        assert np.linalg.norm(err[:3]) <= cfg.between_tolerance_m
        assert np.linalg.norm(err[3:]) <= cfg.between_tolerance_rad


def test_follow_bent_low_converges_in_a_few_corrections_damped_only_near_a_singularity(panda):
    """Bent low is not singular: undamped steps converge at once. Damping that starts
    earlier (a larger ``singular_value``) slows every correction there and the arm
    cannot follow the screw."""
    T0, v = _hardest_direction(panda, Q_BENT_LOW)
    T1 = T0 * pin.SE3(np.eye(3), 0.01 * v)
    path = ScrewFollower(panda, RmrcConfig(max_corrections=3)).follow(Q_BENT_LOW, T0, T1)
    assert np.linalg.norm(pin.log6(panda.fk(path.q[-1]).inverse() * T1).vector[:3]) < 1e-4
    with pytest.raises(UnreachablePoseError, match="cannot follow the screw"):
        ScrewFollower(panda, RmrcConfig(max_corrections=10, singular_value=0.03)).follow(Q_BENT_LOW, T0, T1)


def test_follow_near_a_singularity_without_halving_is_refused_not_a_path_off_the_screw(panda):
    T0, v = _hardest_direction(panda, Q_BENT_LOW)
    T1 = T0 * pin.SE3(np.eye(3), 0.02 * v)
    with pytest.raises(UnreachablePoseError, match="near a singularity.*between waypoints"):
        ScrewFollower(panda, RmrcConfig(max_halvings=0)).follow(Q_BENT_LOW, T0, T1)


def test_rmrc_config_rejects_what_cannot_work():
    for bad in (
        {"between_tolerance_m": 0.0},
        {"singular_value": -1.0},
        {"max_halvings": -1},
        {"max_halvings": 11},
        {"max_corrections": 0},
    ):
        with pytest.raises(ValueError, match="RmrcConfig"):
            RmrcConfig(**bad)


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
        assert np.linalg.norm(panda.fk(step.path.q[-1]).translation - wp.T_base_tcp.translation) < 2e-4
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
    poses_only = Demonstration(t=full.t, T_base_tcp=full.T_base_tcp, task=full.task, kind=full.kind)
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
