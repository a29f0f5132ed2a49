"""The simulated arm fed one command at a time (the emulated Franka controller's front door) behaves as
``SimRobot.execute`` does with the same commands: the same path, clock, limits, collisions and stop."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from cvfd.errors import ReflexError
from cvfd.hal.types import FaultKind, RobotMode
from cvfd.planning.limits import PANDA_LIMITS
from cvfd.planning.robot_model import Q_READY, PandaModel
from sim_backend.robot import SimRobot
from sim_backend.robot_live import live_stream
from sim_backend.world import World
from test_sim_robot import DT, at_tcp, box_object, planned, stream


@pytest.fixture(scope="module")
def model() -> PandaModel:
    return PandaModel()


def _fed(robot: SimRobot, commands: np.ndarray):
    """Feed ``commands`` (K, 7) one by one; the fault that ended the stream (or None) and its result."""
    live = live_stream(robot)
    fault = None
    for q in commands:
        fault = live.step(q)
        if fault is not None:
            break
    return fault, live.end(completed=fault is None)


def test_a_trajectory_fed_command_by_command_goes_where_execute_goes(model):
    traj = planned(model, Q_READY, (0.05, -0.03, -0.08))
    direct, fed = SimRobot(), SimRobot()
    assert direct.execute(traj).completed
    fault, result = _fed(fed, traj.q)
    assert fault is None and result.completed
    np.testing.assert_allclose(fed.state().q, direct.state().q, atol=1e-12)
    assert fed.clock.now_s == pytest.approx(direct.clock.now_s + DT)  # the arm's start is a command too
    record = fed.executions[-1]
    assert record.kind == "execute" and record.completed and len(record.q) == len(traj.q) + 1
    assert fed.mode is RobotMode.IDLE


def test_a_command_beyond_the_velocity_limit_is_refused_as_by_execute():
    q = np.repeat(Q_READY[None], 100, axis=0)
    q[:, 0] += np.arange(100) * DT * 3.0 * PANDA_LIMITS.dq_max[0]
    direct, fed = SimRobot(), SimRobot()
    expected = direct.execute(stream(q)).fault
    fault, result = _fed(fed, q)
    assert isinstance(fault, ReflexError) and fault.kind == expected.kind == FaultKind.JOINT_VELOCITY_LIMIT.value
    np.testing.assert_allclose(fed.state().q, direct.state().q)  # the first moving command was refused
    assert fed.mode is RobotMode.REFLEX and not result.completed


def test_a_box_in_the_way_stops_the_fed_arm_where_it_stops_the_executed_one(model):
    def cell() -> SimRobot:
        world = World()
        world.add(box_object("box", (0.12, 0.12, 0.04), at_tcp(model, (0.0, 0.0, 0.05))))
        return SimRobot(world)

    traj = planned(model, Q_READY, (0.0, 0.0, -0.10))
    direct, fed = cell(), cell()
    direct.execute(traj)
    fault, result = _fed(fed, traj.q)
    assert fault.kind == FaultKind.COLLISION.value and "box" in str(fault)
    assert fed.executions[-1].contacts[0].world_object == "box"
    drop = np.linalg.norm(fed.T_base_tcp().translation - direct.T_base_tcp().translation)
    assert drop <= 0.0011, "within the collision check's motion bound"


def test_stop_from_another_thread_ends_the_fed_stream_without_a_fault(model):
    robot = SimRobot()
    traj = planned(model, Q_READY, (0.0, 0.0, -0.10))
    live = live_stream(robot)
    for q in traj.q[:100]:
        assert live.step(q) is None
    threading.Thread(target=robot.stop).start()
    threading.Event().wait(0.05)
    assert live.step(traj.q[100]) is None  # a stop is not a fault
    result = live.end(completed=False)
    assert not result.completed and robot.mode is RobotMode.IDLE
    np.testing.assert_allclose(robot.state().q, traj.q[99])
    assert live.step(traj.q[101]) is None and np.allclose(robot.state().q, traj.q[99]), "ended: ignored"


def test_a_robot_that_is_not_idle_refuses_a_stream():
    robot = SimRobot()
    robot.set_user_stop(True)
    with pytest.raises(Exception, match="user stop"):
        live_stream(robot)
