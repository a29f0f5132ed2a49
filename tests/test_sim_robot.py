"""The simulated Panda, Franka Hand and fault injection (sim_backend)."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pinocchio as pin
import pytest
import trimesh

from cvfd.errors import CommunicationError, ConfigError, DataError, GripperError, ReflexError, UserStopError
from cvfd.hal.command_stream import first_violation
from cvfd.hal.protocols import Gripper, Robot
from cvfd.hal.types import CONTROL_PERIOD_S, FaultKind, JointTrajectory, RobotMode
from cvfd.planning.limits import PANDA_LIMITS, JointLimits
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.planning.sclerp_rmrc import ScrewFollower
from cvfd.planning.timescale import TimeScalingConfig, time_scale
from sim_backend.clock import SimClock
from sim_backend.faults import FaultInjection
from sim_backend.gripper import SimGripper
from sim_backend.robot import SimRobot, SimRobotConfig
from sim_backend.world import World, WorldObject

DT = CONTROL_PERIOD_S
#: A pod-like box (m): 15 mm square, 40 mm long, as in the paper.
POD_SIZE_M = (0.015, 0.015, 0.04)


@pytest.fixture(scope="module")
def model() -> PandaModel:
    return PandaModel()


def T_ready_tcp(model: PandaModel) -> pin.SE3:
    return model.fk(Q_READY)


def planned(model: PandaModel, q0: np.ndarray, offset_base_m, speed_factor: float = 0.5) -> JointTrajectory:
    """A straight TCP move by ``offset_base_m`` (base frame) from ``q0``, planned with
    ScLERP-RMRC and time-scaled within the limits."""
    T0 = model.fk(q0)
    T1 = pin.SE3(T0.rotation, T0.translation + np.asarray(offset_base_m, dtype=float))
    path = ScrewFollower(model).follow(q0, T0, T1)
    traj = time_scale([path], model.limits, TimeScalingConfig(speed_factor=speed_factor))
    return JointTrajectory.from_trajectory(traj)


def stream(q: np.ndarray) -> JointTrajectory:
    """A raw 1 kHz command stream (K, 7) with finite-difference velocities."""
    dq = np.vstack([np.zeros((1, 7)), np.diff(q, axis=0) / DT])
    return JointTrajectory(times=np.arange(len(q)) * DT, q=q, dq=dq)


def box_object(name: str, size_m, T_base_obj: pin.SE3, kind: str = "box") -> WorldObject:
    return WorldObject(name=name, kind=kind, mesh=trimesh.creation.box(extents=size_m), T_base_obj=T_base_obj)


def at_tcp(model: PandaModel, offset_tcp_m=(0.0, 0.0, 0.0)) -> pin.SE3:
    """A pose at the ready TCP shifted by ``offset_tcp_m`` in the TCP frame (z: approach)."""
    T = T_ready_tcp(model)
    return pin.SE3(T.rotation, T.translation + T.rotation @ np.asarray(offset_tcp_m, dtype=float))


# ------------------------------------------------------------------------ basics


def test_protocols_and_clock():
    robot = SimRobot()
    gripper = SimGripper(robot)
    assert isinstance(robot, Robot) and isinstance(gripper, Gripper)
    clock = SimClock()
    for _ in range(1000):
        clock.advance(DT)
    assert clock.now_s == 1.0  # integer nanoseconds: no drift
    with pytest.raises(ValueError):
        clock.advance(-1.0)


def test_planned_trajectory_executes_to_its_end(model):
    robot = SimRobot()
    traj = planned(model, Q_READY, (0.15, 0.1, -0.15))
    t0 = robot.state().t_s
    result = robot.execute(traj)
    assert result.completed and result.fault is None
    np.testing.assert_allclose(result.q_end, traj.q[-1], atol=1e-12)
    np.testing.assert_allclose(robot.state().q, traj.q[-1], atol=1e-12)
    assert result.executed_s == pytest.approx(traj.duration_s)
    assert robot.state().t_s == pytest.approx(t0 + traj.duration_s)
    assert robot.mode is RobotMode.IDLE
    np.testing.assert_allclose(robot.T_base_tcp().translation, model.fk(traj.q[-1]).translation, atol=1e-9)


# ---------------------------------------------------------------- limit reflexes


def test_velocity_ramp_three_times_the_limit_is_stopped_at_once():
    robot = SimRobot()
    K = 100
    q = np.repeat(Q_READY[None], K, axis=0)
    q[:, 0] += np.arange(K) * DT * 3.0 * PANDA_LIMITS.dq_max[0]
    result = robot.execute(stream(q))
    assert not result.completed
    assert isinstance(result.fault, ReflexError) and result.fault.kind == FaultKind.JOINT_VELOCITY_LIMIT.value
    np.testing.assert_allclose(result.q_end, Q_READY)  # the first moving command was refused
    assert robot.mode is RobotMode.REFLEX


def test_smooth_overspeed_stops_before_the_offending_command():
    # Accelerate joint 1 within its acceleration and jerk limits until it passes 3x
    # its velocity limit: only the velocity reflex can fire, mid-stream.
    a = np.minimum(np.arange(2000) * 5.0, 10.0)  # jerk 5000 < 7500, acceleration 10 < 15 rad/s^2
    v = np.cumsum(a) * DT
    v = v[v <= 3.0 * PANDA_LIMITS.dq_max[0]]
    q = np.repeat(Q_READY[None], len(v) + 1, axis=0)
    q[1:, 0] += np.cumsum(v) * DT
    k_bad = int(np.argmax(np.diff(q[:, 0]) / DT > PANDA_LIMITS.dq_max[0] * (1 + 1e-6))) + 1  # robot slack
    robot = SimRobot()
    result = robot.execute(stream(q))
    assert result.fault.kind == FaultKind.JOINT_VELOCITY_LIMIT.value
    np.testing.assert_allclose(result.q_end, q[k_bad - 1])
    assert result.executed_s == pytest.approx((k_bad - 1) * DT)
    assert robot.executions[-1].q.shape == (k_bad, 7)


def _from_accelerations(a: np.ndarray, joint: int) -> np.ndarray:
    """Commands whose discrete second difference on ``joint`` is ``a`` (rad/s^2)."""
    v = np.cumsum(a) * DT
    q = np.repeat(Q_READY[None], len(a) + 1, axis=0)
    q[1:, joint] += np.cumsum(v) * DT
    return q


def test_jerk_and_acceleration_discontinuities_have_their_kinds():
    # An acceleration step of 12 rad/s^2 on joint 1: within 15 rad/s^2, but a jerk of 12000 > 7500 rad/s^3.
    jerky = _from_accelerations(np.r_[0.0, np.full(50, 12.0), np.full(50, -12.0)], joint=0)
    result = SimRobot().execute(stream(jerky))
    assert result.fault.kind == FaultKind.JOINT_JERK_DISCONTINUITY.value
    # Ramping joint 1's acceleration at 5000 rad/s^3 up to 20 > 15 rad/s^2.
    steep = _from_accelerations(np.r_[np.arange(0.0, 20.1, 5.0), np.full(5, 20.0)], joint=0)
    result = SimRobot().execute(stream(steep))
    assert result.fault.kind == FaultKind.JOINT_ACCELERATION_DISCONTINUITY.value


def test_position_limit_and_tolerance():
    q0 = Q_READY.copy()
    q0[0] = 2.88
    s = np.linspace(0.0, 1.0, 1001)
    law = s**3 * (10 - 15 * s + 6 * s**2)  # smooth: only the position can break
    q = np.repeat(q0[None], len(s), axis=0)
    q[:, 0] = 2.88 + 0.04 * law
    robot = SimRobot(q_start=q0)
    result = robot.execute(stream(q))
    assert result.fault.kind == FaultKind.JOINT_POSITION_LIMIT.value
    assert result.q_end[0] <= PANDA_LIMITS.q_max[0]
    # Exactly at a limit is accepted, above it is not (no safety margin).
    only_velocity = JointLimits(
        PANDA_LIMITS.q_min, PANDA_LIMITS.q_max, PANDA_LIMITS.dq_max, np.full(7, np.inf), np.full(7, np.inf)
    )
    for factor, expected in ((1.0, None), (1.0 + 1e-4, FaultKind.JOINT_VELOCITY_LIMIT)):
        ramp = np.repeat(Q_READY[None], 10, axis=0)
        ramp[:, 4] += np.arange(10) * DT * PANDA_LIMITS.dq_max[4] * factor
        found = first_violation(ramp, only_velocity, 1.0 / DT)
        assert (found and found.kind) == expected


def test_a_stream_that_does_not_come_to_rest_faults_at_its_end():
    # Joint 1 speeds up within its limits and the stream ends at 0.5 rad/s: stopping
    # from there in one period is an acceleration discontinuity, after the last command.
    q = _from_accelerations(np.r_[np.arange(0.0, 10.1, 5.0), np.full(48, 10.0)], joint=0)
    result = SimRobot().execute(stream(q))
    assert not result.completed and result.fault.kind == FaultKind.JOINT_ACCELERATION_DISCONTINUITY.value
    np.testing.assert_allclose(result.q_end, q[-1])
    assert "does not come to rest" in str(result.fault)


def test_start_mismatch_and_not_ready_until_recover(model):
    robot = SimRobot()
    traj = planned(model, Q_READY, (0.0, 0.0, -0.05))
    off = JointTrajectory(times=traj.times, q=traj.q + np.r_[0.01, np.zeros(6)], dq=traj.dq)
    result = robot.execute(off)
    assert result.fault.kind == FaultKind.START_MISMATCH.value and result.executed_s == 0.0
    assert robot.mode is RobotMode.IDLE
    np.testing.assert_allclose(robot.state().q, Q_READY)
    # A reflex leaves the robot in REFLEX: commands are refused until recover().
    K = 20
    bad = np.repeat(Q_READY[None], K, axis=0)
    bad[5:, 1] += 0.05
    assert robot.execute(stream(bad)).fault.kind == FaultKind.JOINT_VELOCITY_LIMIT.value
    assert robot.mode is RobotMode.REFLEX
    refused = robot.execute(traj)
    assert refused.fault.kind == FaultKind.NOT_READY.value and not refused.completed
    robot.recover()
    assert robot.mode is RobotMode.IDLE
    assert robot.execute(traj).completed
    with pytest.raises(DataError):
        robot.execute(JointTrajectory(times=traj.times * 2, q=traj.q, dq=traj.dq, period_s=2 * DT))


def test_user_stop():
    robot = SimRobot()
    robot.set_user_stop(True)
    assert robot.mode is RobotMode.USER_STOP
    K = 10
    q = np.repeat(Q_READY[None], K, axis=0)
    assert isinstance(robot.execute(stream(q)).fault, UserStopError)
    with pytest.raises(UserStopError):
        robot.recover()
    robot.set_user_stop(False)
    robot.recover()
    assert robot.mode is RobotMode.IDLE and robot.execute(stream(q)).completed


# ------------------------------------------------------------------- collisions


def test_fingers_driven_into_a_box_raise_the_collision_reflex(model):
    world = World()
    # A box wider than the open fingers, its top 3 cm beyond the TCP along the approach axis.
    world.add(box_object("box", (0.12, 0.12, 0.04), at_tcp(model, (0.0, 0.0, 0.05))))
    robot = SimRobot(world)
    traj = planned(model, Q_READY, (0.0, 0.0, -0.10))
    result = robot.execute(traj)
    assert not result.completed and result.fault.kind == FaultKind.COLLISION.value
    assert "box" in str(result.fault) and "finger" in str(result.fault)
    assert robot.mode is RobotMode.REFLEX
    record = robot.executions[-1]
    assert record.contacts and record.contacts[0].world_object == "box"
    assert record.contacts[0].robot_part in ("panda_leftfinger", "panda_rightfinger")
    # The arm stays where it stopped: within the check's motion bound of the box top.
    np.testing.assert_allclose(robot.state().q, result.q_end)
    drop_m = T_ready_tcp(model).translation[2] - robot.T_base_tcp().translation[2]
    # The fingertips reach 9.5 mm beyond the TCP: they touch the top after 2.05 cm.
    assert 0.0205 - 0.0011 <= drop_m <= 0.0205
    # After recover() the arm can back off the way it came.
    robot.recover()
    back = planned(model, result.q_end, (0.0, 0.0, 0.05))
    assert robot.execute(back).completed


def test_a_thin_collar_is_not_skipped_at_full_speed(model):
    # A 1 mm plate in the left fingertip's way (pad: 17.5 mm along the hand's x, centre
    # 47.6 mm out along y with the fingers open), which a quick 6 cm sweep along x
    # carries the fingertip right through.
    world_plate = ("collar", (0.001, 0.02, 0.007), at_tcp(model, (0.015, 0.0476, 0.0055)))
    sweep = planned(model, Q_READY, T_ready_tcp(model).rotation @ np.array([0.06, 0.0, 0.0]), speed_factor=1.0)
    outcomes = {}
    for name, config in (
        ("default", SimRobotConfig()),
        ("coarse", SimRobotConfig(collision_check_period_s=0.2, max_motion_per_check_m=1.0)),
    ):
        world = World()
        world.add(box_object(*world_plate))
        robot = SimRobot(world, config=config)
        outcomes[name] = robot.execute(sweep)
    assert outcomes["default"].fault is not None and outcomes["default"].fault.kind == FaultKind.COLLISION.value
    assert "panda_leftfinger" in str(outcomes["default"].fault) and "collar" in str(outcomes["default"].fault)
    # Checking only every 200 ms without the motion bound would have missed it.
    assert outcomes["coarse"].completed


# ------------------------------------------------------------------------ gripper


def pod_world(model: PandaModel, offset_tcp_m=(0.0, 0.0, 0.0)) -> tuple[World, SimRobot, SimGripper]:
    world = World()
    world.add(box_object("pod0", POD_SIZE_M, at_tcp(model, offset_tcp_m), kind="pod"))
    robot = SimRobot(world)
    return world, robot, SimGripper(robot)


def test_grasp_holds_a_pod_between_the_fingers_and_it_moves_with_the_hand(model):
    world, robot, gripper = pod_world(model, (0.0, 0.002, 0.0))  # 2 mm off-centre
    t0 = robot.clock.now_s
    result = gripper.grasp(0.015, speed_m_s=0.05, epsilon_inner_m=0.002, epsilon_outer_m=0.002)
    assert result.held and result.width_m == pytest.approx(0.015, abs=1e-6)
    assert robot.clock.now_s - t0 == pytest.approx((0.08 - 0.015) / 0.05, abs=1e-3)
    assert gripper.held_object() == "pod0" and world.objects["pod0"].attached_to == "hand"
    # The fingers centred it on the closing axis.
    T_hand_pod = robot.attached_objects()["pod0"]
    assert abs((robot.T_base_hand().inverse() * world.objects["pod0"].T_base_obj).translation[1]) < 1e-9
    assert abs(T_hand_pod.translation[1]) < 1e-9
    # Lifting it: no collision with its own fingers, and it comes along.
    traj = planned(model, Q_READY, (0.0, 0.0, 0.1))
    result = robot.execute(traj)
    assert result.completed, result.fault
    np.testing.assert_allclose(
        world.objects["pod0"].T_base_obj.translation, (robot.T_base_hand() * T_hand_pod).translation, atol=1e-12
    )
    assert world.objects["pod0"].T_base_obj.translation[2] == pytest.approx(
        T_ready_tcp(model).translation[2] + 0.1, abs=1e-3
    )
    # Release: detached, left where it is.
    before = world.objects["pod0"].T_base_obj.copy()
    gripper.move(0.08)
    assert gripper.held_object() is None and world.objects["pod0"].attached_to is None
    assert np.allclose(world.objects["pod0"].T_base_obj.homogeneous, before.homogeneous)
    retreat = planned(model, robot.state().q, (0.0, 0.0, 0.05))  # up along the pod, fingers open
    assert robot.execute(retreat).completed
    assert np.allclose(world.objects["pod0"].T_base_obj.homogeneous, before.homogeneous)


@pytest.mark.parametrize(
    "offset",
    [(0.0, 0.06, 0.0), (0.03, 0.0, 0.0), (0.0, 0.0, -0.05)],
    ids=["beside-the-fingers", "in-front-of-the-pads", "below-the-fingertips"],
)
def test_grasp_does_not_hold_a_pod_that_is_not_between_the_fingers(model, offset):
    world, robot, gripper = pod_world(model, offset)
    result = gripper.grasp(0.015, epsilon_inner_m=0.002, epsilon_outer_m=0.002)
    assert not result.held and result.width_m == 0.0
    assert gripper.held_object() is None and world.objects["pod0"].attached_to is None


def test_gripper_rejects_bad_commands_and_closing_move_stops_on_an_object(model):
    _, robot, gripper = pod_world(model)
    with pytest.raises(GripperError):
        gripper.move(0.09)
    with pytest.raises(GripperError):
        gripper.grasp(0.01, speed_m_s=0.0)
    with pytest.raises(GripperError):
        gripper.move(0.005)
    assert gripper.width() == pytest.approx(0.015) and gripper.held_object() is None
    assert robot.finger_width_m == pytest.approx(0.015)


def test_held_pod_touching_the_world_is_logged_not_a_reflex(model):
    world, robot, gripper = pod_world(model)
    assert gripper.grasp(0.015).held
    # A plate 5 mm below the pod's bottom (the pod sticks out 20 mm past the TCP; the
    # fingertips stop 9 mm past it): lowering by 1 cm touches the pod, not the fingers.
    world.add(box_object("collar", (0.1, 0.1, 0.002), at_tcp(model, (0.0, 0.0, 0.026))))
    result = robot.execute(planned(model, Q_READY, (0.0, 0.0, -0.01)))
    assert result.completed, result.fault
    held = robot.executions[-1].held_contacts
    assert held and {(c.held_object, c.world_object) for c in held} == {("pod0", "collar")}
    assert not robot.executions[-1].contacts


# ------------------------------------------------------------------------ guiding


def test_guiding_records_a_1khz_stream_with_the_gripper_width():
    robot = SimRobot()
    gripper = SimGripper(robot)
    q_target = Q_READY + np.array([0.2, -0.1, 0.1, 0.2, 0.0, 0.1, -0.3])
    robot.start_guiding()
    assert robot.mode is RobotMode.GUIDING
    assert robot.guide(q_target, 0.5).completed
    gripper.move(0.04, speed_m_s=0.1)  # 0.4 s
    robot.hold(0.1)
    rec = robot.stop_guiding()
    assert robot.mode is RobotMode.IDLE
    assert len(rec.t) == 1 + 500 + 400 + 100
    np.testing.assert_allclose(np.diff(rec.t), DT)
    np.testing.assert_allclose(rec.q[0], Q_READY)
    np.testing.assert_allclose(rec.q[-1], q_target)
    assert rec.gripper_width_m[0] == 0.08 and rec.gripper_width_m[-1] == pytest.approx(0.04)
    assert np.all(np.diff(rec.gripper_width_m) <= 0.0)
    # Smooth: the stroke starts and ends at rest.
    assert np.abs(rec.q[1] - rec.q[0]).max() < 1e-5
    with pytest.raises(ReflexError):
        SimRobot().guide(q_target, 0.1)  # not guiding


def test_guiding_into_an_obstacle_stops_the_arm(model):
    world = World()
    world.add(box_object("box", (0.04, 0.04, 0.04), at_tcp(model, (0.0, 0.0, 0.05))))
    robot = SimRobot(world)
    T0 = model.fk(Q_READY)
    q_down = ScrewFollower(model).follow(Q_READY, T0, pin.SE3(T0.rotation, T0.translation - [0, 0, 0.1])).q[-1]
    robot.start_guiding()
    result = robot.guide(q_down, 1.0)
    assert not result.completed and result.fault.kind == FaultKind.COLLISION.value
    rec = robot.stop_guiding()
    assert 1 < len(rec.t) < 1001 and np.allclose(rec.q[-1], robot.state().q)


# ------------------------------------------------------------------ fault injection


def test_fault_injection_config():
    assert not FaultInjection().active and FaultInjection(reflex_probability=0.1).active
    with pytest.raises(ConfigError):
        FaultInjection(reflex_probability=1.5)
    with pytest.raises(ConfigError):
        FaultInjection(reflex_kind=FaultKind.START_MISMATCH)
    a = FaultInjection(seed=4).generator("camera").random(3)
    assert np.array_equal(a, FaultInjection(seed=4).generator("camera").random(3))
    assert not np.array_equal(a, FaultInjection(seed=4).generator("robot").random(3))


def test_injected_reflex_at_a_time_and_by_probability(model):
    traj = planned(model, Q_READY, (0.1, 0.0, -0.1))
    robot = SimRobot(faults=FaultInjection(reflex_at_s=0.25, reflex_kind=FaultKind.JOINT_JERK_DISCONTINUITY))
    result = robot.execute(traj)
    assert result.fault.kind == FaultKind.JOINT_JERK_DISCONTINUITY.value and "injected" in str(result.fault)
    assert result.executed_s == pytest.approx(0.25, abs=DT)
    np.testing.assert_allclose(result.q_end, traj.q[250])
    robot.recover()
    back = planned(model, result.q_end, (0.0, 0.0, 0.02))
    assert robot.execute(back).completed  # one-shot: spent

    # A one-shot time already past when an execution starts fires at once.
    late = SimRobot(faults=FaultInjection(reflex_at_s=0.0))
    late.clock.advance(5.0)
    assert late.execute(traj).executed_s == 0.0 and late.mode is RobotMode.REFLEX

    times = []
    for _ in range(2):
        r = SimRobot(faults=FaultInjection(seed=7, reflex_probability=1.0))
        times.append(r.execute(traj).executed_s)
        assert r.executions[-1].fault.kind == FaultKind.COLLISION.value
    assert times[0] == times[1] and 0.0 <= times[0] < traj.duration_s


def test_injected_communication_loss(model):
    traj = planned(model, Q_READY, (0.1, 0.0, -0.1))
    robot = SimRobot(faults=FaultInjection(comm_loss_at_s=0.1, reconnect_s=2.0))
    result = robot.execute(traj)
    assert isinstance(result.fault, CommunicationError) and result.fault.kind == FaultKind.COMMUNICATION.value
    assert robot.mode is RobotMode.OFFLINE
    with pytest.raises(CommunicationError):
        robot.state()
    assert isinstance(robot.execute(traj).fault, CommunicationError)
    t = robot.clock.now_s
    robot.recover()
    assert robot.state().mode is RobotMode.IDLE and robot.clock.now_s == pytest.approx(t + 2.0)


def test_injected_failed_grasp(model):
    world = World()
    world.add(box_object("pod0", POD_SIZE_M, at_tcp(model), kind="pod"))
    robot = SimRobot(world, faults=FaultInjection(failed_grasp_calls=(0,)))
    gripper = SimGripper(robot)
    first = gripper.grasp(0.015)
    assert not first.held and first.width_m == 0.0 and gripper.held_object() is None
    gripper.move(0.08)
    assert gripper.grasp(0.015).held


# -------------------------------------------------------------------------- speed


def test_simulation_runs_faster_than_real_time(model):
    world = World()
    # Clutter near the path: a wall of 60 small boxes beside the arm's way.
    for i in range(60):
        world.add(
            box_object(
                f"b{i}",
                (0.02, 0.02, 0.02),
                pin.SE3(np.eye(3), np.array([0.55, -0.3 + 0.01 * i, 0.2 + 0.005 * (i % 7)])),
            )
        )
    robot = SimRobot(world)
    traj = planned(model, Q_READY, (0.1, 0.1, -0.2), speed_factor=0.1)
    start = time.perf_counter()
    result = robot.execute(traj)
    wall_s = time.perf_counter() - start
    assert result.completed
    assert traj.duration_s / wall_s > 3.0, f"{traj.duration_s:.1f} s simulated in {wall_s:.2f} s"


# ------------------------------------------------------------ pacing and stop


def min_jerk(q0: np.ndarray, offset_rad, duration_s: float) -> JointTrajectory:
    """A smooth 1 kHz stream from ``q0`` by ``offset_rad`` (7,) over ``duration_s``,
    at rest at both ends (minimum-jerk timing law)."""
    n = int(round(duration_s / DT))
    tau = np.arange(n + 1) / n
    s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
    return stream(np.asarray(q0, dtype=float) + s[:, None] * np.asarray(offset_rad, dtype=float))


#: A sweep of every joint, well inside the limits (peak speed 1.875 rad / duration).
SWEEP_RAD = np.array([0.3, -0.2, 0.2, 0.3, 0.2, 0.2, 0.3])


class _Execution(threading.Thread):
    """``robot.execute(traj)`` in a thread; ``result`` (or ``error``) once joined."""

    def __init__(self, robot: SimRobot, traj: JointTrajectory):
        super().__init__(daemon=True)
        self.robot, self.traj = robot, traj
        self.result = self.error = None
        self.t_end = math.nan

    def run(self) -> None:
        try:
            self.result = self.robot.execute(self.traj)
        except BaseException as e:  # re-raised by finish() in the test's thread
            self.error = e
        self.t_end = time.perf_counter()

    def finish(self, timeout_s: float = 10.0):
        self.join(timeout_s)
        assert not self.is_alive(), "the execution did not end"
        if self.error is not None:
            raise self.error
        return self.result


def assert_stopped_within_one_command(robot: SimRobot, traj: JointTrajectory, result) -> tuple[int, int]:
    """The stop invariants on the last record; returns (stop_requested_at, stopped_at)."""
    record = robot.executions[-1]
    requested, stopped = record.stop_requested_at, record.stopped_at
    assert requested is not None and stopped is not None, record
    assert 0 <= stopped - requested <= 1, (requested, stopped)
    assert not result.completed and not record.completed
    assert result.executed_s == pytest.approx(stopped * DT)
    np.testing.assert_array_equal(result.q_end, traj.q[stopped])
    np.testing.assert_array_equal(robot.state().q, traj.q[stopped])
    assert record.q.shape == (stopped + 1, 7)
    return requested, stopped


@pytest.mark.parametrize("how", ["stop", "user_stop"])
def test_paced_stop_during_a_motion_stops_within_one_command(how):
    robot = SimRobot(config=SimRobotConfig(real_time_factor=1.0))
    traj = min_jerk(Q_READY, SWEEP_RAD, 1.5)
    t_sim0 = robot.clock.now_s
    run = _Execution(robot, traj)
    run.start()
    time.sleep(0.3)
    t_stop = time.perf_counter()
    if how == "stop":
        robot.stop()
    else:
        robot.set_user_stop(True)
    result = run.finish()
    requested, stopped = assert_stopped_within_one_command(robot, traj, result)
    # Wall-clock pacing: ~300 commands after 0.3 s (loose: a loaded 2-core machine).
    assert 150 <= requested <= 450, requested
    assert robot.clock.now_s == pytest.approx(t_sim0 + stopped * DT)
    assert run.t_end - t_stop < 0.2, f"execute() returned {run.t_end - t_stop:.4f} s after the stop"
    if how == "stop":
        assert result.fault is None and robot.mode is RobotMode.IDLE  # a plain stop, no fault
        assert robot.execute(min_jerk(robot.state().q, -0.1 * SWEEP_RAD, 0.3)).completed
    else:
        assert isinstance(result.fault, UserStopError) and robot.mode is RobotMode.USER_STOP


@pytest.mark.parametrize(
    "config", [SimRobotConfig(), SimRobotConfig(collision_check_period_s=0.01)], ids=["2ms-checks", "10ms-checks"]
)
def test_unpaced_stop_from_another_thread_stops_within_one_command(config):
    # Unpaced, the loop runs ahead of any clock and checks several commands per step
    # (up to 10 with 10 ms checks): the arm must still stop at most one command past
    # the index reached when stop() was called.
    robot = SimRobot(config=config)
    for duration_s in (10.0, 60.0):  # a longer stream if the first ended before the stop
        robot.teleport(Q_READY)
        traj = min_jerk(Q_READY, SWEEP_RAD, duration_s)
        run = _Execution(robot, traj)
        run.start()
        deadline = time.perf_counter() + 5.0
        while robot._progress < 100 and run.is_alive() and time.perf_counter() < deadline:
            time.sleep(1e-4)  # until the arm is well under way
        robot.stop()
        result = run.finish()
        if not result.completed:
            break
    else:
        pytest.skip("the simulation outran stop() on a 60 s stream: no stop to measure")
    requested, stopped = assert_stopped_within_one_command(robot, traj, result)
    assert requested >= 100
    assert result.fault is None and robot.mode is RobotMode.IDLE


@pytest.mark.parametrize("at_the_end", [False, True], ids=["mid-stream", "in-the-last-step"])
def test_a_stop_during_a_multi_command_step_rolls_back_to_one_command(at_the_end):
    # Deterministic: stop() is called from inside the collision check of a 10-command
    # step, i.e. while the loop has checked beyond the index it published.
    robot = SimRobot(config=SimRobotConfig(collision_check_period_s=0.01))
    traj = min_jerk(Q_READY, 0.02 * SWEEP_RAD, 1.0)  # slow: 10 commands fit in one step
    n = len(traj.q)
    t0 = robot.clock.now_s
    stop_from_k = n - 1 if at_the_end else 500
    check = robot._check
    called = {}  # the step's command, and the index published, when stop() was called

    def check_and_stop(q, t_s, bodies, held_log):
        k = round((t_s - t0) / DT)
        if k >= stop_from_k and not called:
            called.update(k=k, published=robot._progress)
            robot.stop()
        return check(q, t_s, bodies, held_log)

    robot._check = check_and_stop
    result = robot.execute(traj)
    requested, stopped = assert_stopped_within_one_command(robot, traj, result)
    assert called["k"] - called["published"] >= 2, called  # the step ran ahead of the index
    assert requested == called["published"] and stopped == requested + 1  # not called["k"]
    assert result.fault is None


def test_stop_with_no_execution_running_does_nothing():
    robot = SimRobot()
    robot.stop()
    traj = min_jerk(Q_READY, 0.1 * SWEEP_RAD, 0.3)
    assert robot.execute(traj).completed
    record = robot.executions[-1]
    assert record.stop_requested_at is None and record.stopped_at is None


def test_pacing_follows_the_wall_clock():
    traj = min_jerk(Q_READY, 0.1 * SWEEP_RAD, 0.2)  # 201 commands: the last one is due at 0.2 s
    walls = {}
    for r in (None, 1.0, 4.0):
        robot = SimRobot(config=SimRobotConfig(real_time_factor=r))
        start = time.perf_counter()
        result = robot.execute(traj)
        walls[r] = time.perf_counter() - start
        assert result.completed and result.executed_s == pytest.approx(0.2)
        assert robot.clock.now_s == pytest.approx(0.2)  # simulated time is unchanged by pacing
        np.testing.assert_array_equal(result.q_end, traj.q[-1])
    assert walls[None] < 0.19, walls  # as fast as possible: ~50 us a check
    assert 0.19 <= walls[1.0] < 0.2 + 0.2, walls  # upper bounds loose: a loaded CI machine
    assert 0.049 <= walls[4.0] < 0.05 + 0.1, walls


def test_paced_execution_keeps_the_collision_reflex(model):
    world = World()
    world.add(box_object("box", (0.12, 0.12, 0.04), at_tcp(model, (0.0, 0.0, 0.05))))
    robot = SimRobot(world, config=SimRobotConfig(real_time_factor=20.0))
    result = robot.execute(planned(model, Q_READY, (0.0, 0.0, -0.10)))
    assert result.fault is not None and result.fault.kind == FaultKind.COLLISION.value
    drop_m = T_ready_tcp(model).translation[2] - robot.T_base_tcp().translation[2]
    assert 0.0205 - 0.0011 <= drop_m <= 0.0205  # as unpaced: the 1 mm rule holds


@pytest.mark.parametrize("factor", [0.0, -1.0, math.nan, math.inf, "2"])
def test_real_time_factor_is_validated(factor):
    with pytest.raises(ValueError, match="real_time_factor"):
        SimRobotConfig(real_time_factor=factor)
    assert SimRobotConfig().real_time_factor is None
    assert SimRobotConfig(real_time_factor=0.5).real_time_factor == 0.5
