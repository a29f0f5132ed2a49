"""One 1 kHz stream checker (cvfd.hal.command_stream): the planner's verification, the
Franka backend's refusal and the simulated robot's reflex judge a stream alike."""

import numpy as np
import pytest

from cvfd.hal.command_stream import REST_PADDING, first_violation, padded_differences
from cvfd.hal.franka_motion import check_trajectory
from cvfd.hal.limits import PANDA_LIMITS
from cvfd.hal.types import CONTROL_PERIOD_S, FaultKind, JointTrajectory
from cvfd.planning.check import check_command_stream
from cvfd.planning.robot_model import Q_READY
from sim_backend.robot import SimRobot

RATE_HZ = 1.0 / CONTROL_PERIOD_S


def _stream(q: np.ndarray) -> JointTrajectory:
    dq = np.vstack([np.zeros((1, 7)), np.diff(q, axis=0) * RATE_HZ])
    return JointTrajectory(times=np.arange(len(q)) * CONTROL_PERIOD_S, q=q, dq=dq)


def _velocity_step_at(k: int, joint: int = 4, factor: float = 1.2) -> np.ndarray:
    """Still commands, then from command k on one joint moving at ``factor`` x its
    velocity limit to the end of the stream (which does not come to rest)."""
    q = np.repeat(np.asarray(Q_READY, dtype=float)[None], 60, axis=0)
    step = factor * PANDA_LIMITS.dq_max[joint] * CONTROL_PERIOD_S
    q[k:, joint] += step * np.arange(1, 60 - k + 1)
    return q


def test_differences_of_a_stream_at_rest_are_zero_and_padded():
    q = np.repeat(np.asarray(Q_READY, dtype=float)[None], 5, axis=0)
    velocity, acceleration, jerk = padded_differences(q, RATE_HZ)
    assert velocity.shape == (7, 5 + 2 * REST_PADDING - 1) and jerk.shape == (7, 5 + 2 * REST_PADDING - 3)
    assert not velocity.any() and not acceleration.any() and not jerk.any()
    assert first_violation(q, PANDA_LIMITS, RATE_HZ) is None


def test_the_earliest_offending_command_is_named_and_position_comes_first():
    q = _velocity_step_at(10)
    v = first_violation(q, PANDA_LIMITS, RATE_HZ)
    # a jump to 1.2 x the velocity limit breaks the acceleration limit first, at the same command
    assert v is not None and v.command == 10 and v.joint == 4
    assert v.kind in (FaultKind.JOINT_ACCELERATION_DISCONTINUITY, FaultKind.JOINT_VELOCITY_LIMIT)
    q[10, 5] = PANDA_LIMITS.q_max[5] + 0.01  # and a position beyond its limit at the same command
    v = first_violation(q, PANDA_LIMITS, RATE_HZ)
    assert v.kind == FaultKind.JOINT_POSITION_LIMIT and v.command == 10 and v.joint == 5 and v.ratio > 1.0


@pytest.mark.parametrize("k", [5, 23])
def test_planner_franka_backend_and_simulated_robot_agree(k):
    q = _velocity_step_at(k)
    v = first_violation(q, PANDA_LIMITS, RATE_HZ)
    assert not check_command_stream(q, PANDA_LIMITS, RATE_HZ).ok
    refusal = check_trajectory(_stream(q), q[0], 1e-3)
    assert refusal is not None and refusal.kind == v.kind.value and f"joint {v.joint + 1}" in str(refusal)
    robot = SimRobot()
    result = robot.execute(_stream(q))
    assert not result.completed and result.fault.kind == v.kind.value
    np.testing.assert_allclose(result.q_end, q[k - 1])  # stopped at the last command before it
    # within the limits all three let it pass
    calm = _velocity_step_at(k, factor=0.0)
    assert first_violation(calm, PANDA_LIMITS, RATE_HZ) is None and check_trajectory(_stream(calm), q[0], 1e-3) is None
