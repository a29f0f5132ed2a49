"""The Franka backend without a robot: error mapping, trajectory checks and streaming,
recovery and teaching against a small fake of panda-python's objects, the hand.

The fake implements only what cvfd.hal.franka calls (panda_py.Panda's get_robot,
get_state, enable/disable_logging, teaching_mode, get_log, raise_error; libfranka
Robot's control_joint_position, stop, automatic_error_recovery, set_collision_behavior,
set_load; libfranka Gripper); the real driver's types and strings are used where
panda-python is installed.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from cvfd.errors import CommunicationError, ConfigError, DataError, GripperError, ReflexError, RobotFault, UserStopError
from cvfd.hal.franka import FrankaGripper, FrankaRobot, connect_franka, recording_from_log
from cvfd.hal.franka_config import FrankaConfig
from cvfd.hal.franka_errors import (
    REFLEX_KINDS,
    active_errors,
    fault_from_exception,
    fault_from_reflexes,
    is_preemption,
    mode_from_libfranka,
    reflex_names,
)
from cvfd.hal.franka_motion import (
    StreamPlayer,
    WidthSamples,
    check_trajectory,
    command_stream,
    driver_commands,
    resample_width,
)
from cvfd.hal.limits import PANDA_LIMITS
from cvfd.hal.protocols import Gripper, Robot
from cvfd.hal.types import CONTROL_PERIOD_S, FaultKind, GraspResult, JointTrajectory, RobotMode
from cvfd.typed_config import build_section

Q_START = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
REFLEX_MSG = "libfranka: Move command aborted: motion aborted by reflex! [{}]\ncontrol_command_success_rate: 0.97"


def min_jerk(q0, q1, duration_s: float) -> JointTrajectory:
    """A rest-to-rest quintic from q0 to q1 (7,) sampled at 1 kHz."""
    t = np.arange(int(round(duration_s / CONTROL_PERIOD_S)) + 1) * CONTROL_PERIOD_S
    s = t / duration_s
    p = 10 * s**3 - 15 * s**4 + 6 * s**5
    dp = (30 * s**2 - 60 * s**3 + 30 * s**4) / duration_s
    d = np.asarray(q1) - np.asarray(q0)
    return JointTrajectory(times=t, q=q0 + p[:, None] * d, dq=dp[:, None] * d)


# ----------------------------------------------------------------------------- fakes


class FakeDuration:
    def __init__(self, ms: int):
        self.ms = int(ms)

    def to_msec(self) -> int:
        return self.ms

    def to_sec(self) -> float:
        return self.ms * 1e-3


class FakeErrors:
    """libfranka's Errors: boolean attributes, bool() if any, repr lists the names."""

    def __init__(self, names=()):
        self.names = list(names)
        for n in self.names:
            setattr(self, n, True)

    def __bool__(self):
        return bool(self.names)

    def __repr__(self):
        return json.dumps(self.names)


class FakeJointPositions:
    def __init__(self, q):
        self.q = list(q)
        self.motion_finished = False


def fake_state(q, mode="kIdle", errors=(), t_ms=0, q_d=None):
    return SimpleNamespace(
        q=list(q),
        q_d=list(q if q_d is None else q_d),
        dq=[0.0] * 7,
        robot_mode=SimpleNamespace(name=mode),
        current_errors=FakeErrors(errors),
        time=FakeDuration(t_ms),
    )


class FakeRobot:
    """libfranka.Robot: a joint-position loop that follows the commands exactly."""

    def __init__(self, q=Q_START):
        self.state = fake_state(q)
        self.calls: list[str] = []
        self.commands: list[list[float]] = []
        self.fail_at: tuple[int, str, str] | None = None  # (tick, message, mode after)
        self.on_tick = None
        self.periods_ms = None  # periods (ms) after the first tick, then 1 ms each
        self.recovery_result = "kIdle"
        self.recovery_error: str | None = None
        self._stop = False
        self.moving = False

    def set_collision_behavior(self, *args):
        self.calls.append("set_collision_behavior")
        self.collision_args = args

    def set_joint_impedance(self, stiffness):
        self.calls.append("set_joint_impedance")
        self.impedance = stiffness

    def set_load(self, *args):
        self.calls.append("set_load")
        self.load_args = args

    def control_joint_position(self, callback):
        self.calls.append("control_joint_position")
        self.moving = True
        try:
            self._loop(callback)
        finally:
            self.moving = False

    def _loop(self, callback):
        periods = iter(self.periods_ms or ())
        tick, period = 0, 0
        while True:
            if self._stop:
                self._stop = False
                raise RuntimeError("libfranka: Move command preempted!")
            if self.fail_at is not None and tick == self.fail_at[0]:
                self.state.robot_mode = SimpleNamespace(name=self.fail_at[2])
                raise RuntimeError(self.fail_at[1])
            self.state.time = FakeDuration(self.state.time.ms + period)
            cmd = callback(self.state, FakeDuration(period))
            self.commands.append(list(cmd.q))
            self.state.q = list(cmd.q)
            self.state.q_d = list(cmd.q)
            if self.on_tick is not None:
                self.on_tick(tick)
            if cmd.motion_finished:
                return
            tick += 1
            period = next(periods, 1)

    def stop(self):
        self.calls.append("stop")
        self._stop = True

    def automatic_error_recovery(self):
        self.calls.append("automatic_error_recovery")
        if self.recovery_error is not None:
            raise RuntimeError(self.recovery_error)
        self.state.robot_mode = SimpleNamespace(name=self.recovery_result)
        self.state.current_errors = FakeErrors()


class FakePanda:
    """panda_py.Panda: the robot, its cached state, the teaching log."""

    def __init__(self, robot: FakeRobot):
        self.robot = robot
        self.calls: list[tuple] = []
        self.log = {"q": [], "time": []}
        self.clock = None  # callable -> robot time in ms while teaching

    def get_robot(self):
        return self.robot

    def get_state(self):
        if self.clock is not None:
            self.robot.state.time = FakeDuration(self.clock())
        return self.robot.state

    def enable_logging(self, n):
        self.calls.append(("enable_logging", n))

    def disable_logging(self):
        self.calls.append(("disable_logging",))

    def teaching_mode(self, active):
        self.calls.append(("teaching_mode", active))
        self.robot.state.robot_mode = SimpleNamespace(name="kIdle")

    def get_log(self):
        return self.log

    def raise_error(self):
        pass


class FakeHand:
    """libfranka.Gripper."""

    def __init__(self, width=0.04, max_width=0.0805):
        self.state = SimpleNamespace(width=width, max_width=max_width, is_grasped=False)
        self.grasp_result = (True, 0.02, True)  # returned bool, stop width, is_grasped
        self.move_ok = True
        self.error: str | None = None
        self.calls: list[tuple] = []
        self.width_of_time = None

    def read_once(self):
        if self.width_of_time is not None:
            self.state.width = self.width_of_time()
        return self.state

    def _maybe_fail(self):
        if self.error is not None:
            raise RuntimeError(self.error)

    def move(self, width, speed):
        self.calls.append(("move", width, speed))
        self._maybe_fail()
        if self.move_ok:
            self.state.width = width
        return self.move_ok

    def grasp(self, width, speed, force, epsilon_inner, epsilon_outer):
        self.calls.append(("grasp", width, speed, force, epsilon_inner, epsilon_outer))
        self._maybe_fail()
        ok, self.state.width, self.state.is_grasped = self.grasp_result
        return ok

    def homing(self):
        self.calls.append(("homing",))
        self._maybe_fail()
        self.state.max_width = 0.079
        return True


def make_robot(config=FrankaConfig(robot_ip="172.16.0.2"), q=Q_START, hand: FakeHand | None = None):
    fake = FakeRobot(q)
    panda = FakePanda(fake)
    gripper = FrankaGripper(hand) if hand is not None else None
    return FrankaRobot(panda, config, FakeJointPositions, gripper), fake, panda


# ----------------------------------------------------------------------------- config


def test_config_defaults_and_toml_lists_become_tuples():
    c = build_section(
        FrankaConfig,
        {"robot_ip": "172.16.0.2", "load_com_m": [0.0, 0.0, 0.05], "lower_torque_thresholds_nm": [10] * 7},
        "hal.franka",
    )
    assert c.load_com_m == (0.0, 0.0, 0.05) and c.lower_torque_thresholds_nm == (10.0,) * 7
    assert c.driver == "panda-python" and c.max_speed_factor == 1.0


@pytest.mark.parametrize(
    "options, key",
    [
        ({"driver": "libfranka"}, "driver"),
        ({"max_speed_factor": 0.0}, "max_speed_factor"),
        ({"max_speed_factor": 1.5}, "max_speed_factor"),
        ({"start_tolerance_rad": 0.2}, "start_tolerance_rad"),
        ({"load_mass_kg": 3.5}, "load_mass_kg"),
        ({"load_com_m": (0.0, 0.0)}, "load_com_m"),
        ({"lower_torque_thresholds_nm": (30.0,) * 7}, "lower_torque_thresholds_nm"),  # above the upper ones
        ({"upper_force_thresholds_n": (20.0,) * 5}, "upper_force_thresholds_n"),
        ({"load_inertia_kgm2": (1e-3, 1e-4, 0, 0, 1e-3, 0, 0, 0, 1e-3)}, "load_inertia_kgm2"),  # not symmetric
        ({"gripper_sample_hz": 0.0}, "gripper_sample_hz"),
        ({"joint_impedance_nm_per_rad": (20000.0,) * 7}, "joint_impedance_nm_per_rad"),
        ({"realtime": "yes"}, "realtime"),
    ],
)
def test_config_rejects_out_of_range_options_naming_the_key(options, key):
    with pytest.raises(ConfigError, match=key):
        FrankaConfig(robot_ip="172.16.0.2", **options)


# ----------------------------------------------------------------------------- connect


def test_pylibfranka_is_refused_for_the_panda_naming_what_to_use():
    with pytest.raises(ConfigError, match=r"FR3 only.*panda-python"):
        connect_franka(FrankaConfig(robot_ip="172.16.0.2", driver="pylibfranka"))


def test_missing_driver_names_the_pip_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "panda_py", None)  # import panda_py raises ImportError
    with pytest.raises(ConfigError, match=r"pip install 'panda-python"):
        connect_franka(FrankaConfig(robot_ip="172.16.0.2"))


def test_the_backend_imports_without_loading_the_driver():
    code = "import sys, cvfd.hal.franka; sys.exit('panda_py' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], timeout=60).returncode == 0


def test_connect_needs_an_address():
    with pytest.raises(ConfigError, match="robot_ip"):
        connect_franka(FrankaConfig())


# ----------------------------------------------------------------------------- error mapping


@pytest.mark.parametrize(
    "reasons, kind, error",
    [
        ('"joint_velocity_violation"', FaultKind.JOINT_VELOCITY_LIMIT, ReflexError),
        ('"joint_motion_generator_position_limits_violation"', FaultKind.JOINT_POSITION_LIMIT, ReflexError),
        ('"joint_motion_generator_velocity_discontinuity"', FaultKind.JOINT_ACCELERATION_DISCONTINUITY, ReflexError),
        ('"joint_motion_generator_acceleration_discontinuity"', FaultKind.JOINT_JERK_DISCONTINUITY, ReflexError),
        ('"cartesian_reflex"', FaultKind.COLLISION, ReflexError),
        ('"joint_position_motion_generator_start_pose_invalid"', FaultKind.START_MISMATCH, ReflexError),
        ('"communication_constraints_violation"', FaultKind.COMMUNICATION, CommunicationError),
        # the cause before its consequence: a collision makes the velocity jump
        ('"joint_velocity_violation", "joint_reflex"', FaultKind.COLLISION, ReflexError),
        (
            '"joint_motion_generator_velocity_discontinuity", "communication_constraints_violation"',
            FaultKind.COMMUNICATION,
            CommunicationError,
        ),
    ],
)
def test_reflex_messages_map_to_the_kind_and_type(reasons, kind, error):
    fault = fault_from_exception(RuntimeError(REFLEX_MSG.format(reasons)), "1.234 s into the trajectory")
    assert type(fault) is error and fault.kind == kind.value
    assert "1.234 s into the trajectory" in str(fault)


def test_reflex_with_a_reason_cvfd_does_not_name_keeps_the_reason():
    fault = fault_from_exception(RuntimeError(REFLEX_MSG.format('"power_limit_violation"')))
    assert isinstance(fault, ReflexError) and fault.kind == "unknown" and "power_limit_violation" in str(fault)


@pytest.mark.parametrize(
    "message, error, kind",
    [
        ("libfranka: Move command aborted: User Stop pressed!", UserStopError, FaultKind.USER_STOP),
        (
            'libfranka: Move command rejected: command not possible in the current mode ("User stopped")!',
            UserStopError,
            FaultKind.USER_STOP,
        ),
        (
            'libfranka: Move command rejected: command not possible in the current mode ("Reflex")!',
            ReflexError,
            FaultKind.NOT_READY,
        ),
        (
            "libfranka: Automatic Error Recovery command rejected: manual error recovery required!",
            ReflexError,
            FaultKind.NOT_READY,
        ),
        (
            "libfranka: Connection timeout. Please check your network connection or settings.",
            CommunicationError,
            FaultKind.COMMUNICATION,
        ),
        ("libfranka: UDP receive: Timeout", CommunicationError, FaultKind.COMMUNICATION),
        ("libfranka: server closed connection", CommunicationError, FaultKind.COMMUNICATION),
        (
            "libfranka: Connection to FCI refused. Please install FCI feature or enable FCI mode in Desk.",
            CommunicationError,
            FaultKind.COMMUNICATION,
        ),
    ],
)
def test_command_and_network_errors_map_to_typed_faults(message, error, kind):
    fault = fault_from_exception(RuntimeError(message))
    assert type(fault) is error and fault.kind == kind.value


def test_exception_class_names_of_other_bindings_are_read():
    ControlException = type("ControlException", (RuntimeError,), {})
    NetworkException = type("NetworkException", (RuntimeError,), {})
    assert fault_from_exception(ControlException('["joint_reflex"]')).kind == FaultKind.COLLISION.value
    assert isinstance(fault_from_exception(NetworkException("socket gone")), CommunicationError)


def test_preemption_is_recognised_and_a_reflex_is_not():
    assert is_preemption(RuntimeError("libfranka: Move command preempted!"))
    assert not is_preemption(RuntimeError(REFLEX_MSG.format('"joint_reflex"')))


def test_error_flags_and_their_repr_are_read():
    errors = FakeErrors(["cartesian_reflex", "tau_J_range_violation"])
    assert active_errors(errors) == ["cartesian_reflex", "tau_J_range_violation"]
    assert fault_from_reflexes(active_errors(errors)).kind == FaultKind.COLLISION.value
    assert reflex_names('aborted [ "a", "b" ]') == ["a", "b"] and reflex_names("no reasons") == []


def test_mapped_reason_names_are_libfrankas_own():
    """Every reason name the mapping knows is a string of the libfranka panda-python ships."""
    pytest.importorskip("panda_py")
    libs = [f for f in metadata.files("panda-python") if "libfranka" in f.name and ".so" in f.name]
    assert libs, "panda-python ships libfranka"
    blob = Path(libs[0].locate()).read_bytes()
    missing = [name for name in REFLEX_KINDS if name.encode() not in blob]
    assert not missing


def test_real_driver_modes_and_errors_map():
    lf = pytest.importorskip("panda_py.libfranka")
    got = {m: mode_from_libfranka(getattr(lf.RobotMode, m)) for m in lf.RobotMode.__members__}
    assert got["kIdle"] is RobotMode.IDLE and got["kUserStopped"] is RobotMode.USER_STOP
    assert got["kReflex"] is RobotMode.REFLEX and got["kGuiding"] is RobotMode.GUIDING
    assert got["kMove"] is RobotMode.MOVING and got["kAutomaticErrorRecovery"] is RobotMode.REFLEX
    assert active_errors(lf.Errors()) == []


# ----------------------------------------------------------------------------- trajectory


def test_trajectory_within_limits_passes_and_start_is_checked():
    traj = min_jerk(Q_START, Q_START + 0.3, 2.0)
    assert check_trajectory(traj, Q_START + 5e-4, 1e-3) is None
    fault = check_trajectory(traj, Q_START + np.r_[0, 0, 0.01, 0, 0, 0, 0], 1e-3)
    assert fault.kind == FaultKind.START_MISMATCH.value and "joint 3" in str(fault)


def test_limit_refusals_name_the_kind_joint_and_time():
    over_position = min_jerk(Q_START, np.r_[Q_START[:5], PANDA_LIMITS.q_max[5] + 0.1, Q_START[6]], 3.0)
    assert check_trajectory(over_position, Q_START, 1e-3).kind == FaultKind.JOINT_POSITION_LIMIT.value
    # peak velocity of a quintic is 1.875 d / T: 1.2 x joint 1's limit
    d = 1.2 * PANDA_LIMITS.dq_max[0] * 1.0 / 1.875
    fast = min_jerk(Q_START, Q_START + np.r_[d, 0, 0, 0, 0, 0, 0], 1.0)
    fault = check_trajectory(fast, Q_START, 1e-3)
    assert fault.kind == FaultKind.JOINT_VELOCITY_LIMIT.value and "joint 1" in str(fault)


def test_speed_factor_scales_the_limits():
    d = 0.8 * PANDA_LIMITS.dq_max[1] / 1.875 * 2.0  # 0.8 x joint 2's velocity limit, over 2 s
    traj = min_jerk(Q_START, Q_START + np.r_[0, d, 0, 0, 0, 0, 0], 2.0)
    assert check_trajectory(traj, Q_START, 1e-3, speed_factor=1.0) is None
    assert check_trajectory(traj, Q_START, 1e-3, speed_factor=0.5).kind == FaultKind.JOINT_VELOCITY_LIMIT.value


def test_an_abrupt_end_is_refused():
    t = np.arange(200) * CONTROL_PERIOD_S
    dq = np.zeros((200, 7))
    dq[:, 0] = 0.5
    q = Q_START + t[:, None] * dq  # still moving at 0.5 rad/s when it ends
    fault = check_trajectory(JointTrajectory(t, q, dq), Q_START, 1e-3)
    assert fault.kind in (FaultKind.JOINT_ACCELERATION_DISCONTINUITY.value, FaultKind.JOINT_JERK_DISCONTINUITY.value)


def test_a_trajectory_not_sampled_at_1_ms_is_a_data_error():
    t = np.arange(10) * 0.002
    traj = JointTrajectory(t, np.repeat(Q_START[None], 10, 0), np.zeros((10, 7)), period_s=0.002)
    with pytest.raises(DataError, match="1 ms"):
        check_trajectory(traj, Q_START, 1e-3)


def test_command_stream_starts_at_the_robots_command_and_keeps_the_trajectory_after_the_blend():
    traj = min_jerk(Q_START, Q_START + 0.2, 1.0)
    q_d = Q_START + np.r_[8e-4, -8e-4, 0, 0, 5e-4, 0, 0]
    cmd = command_stream(traj, q_d, blend_s=0.2)
    assert cmd.shape == traj.q.shape
    np.testing.assert_array_equal(cmd[0], q_d)
    np.testing.assert_array_equal(cmd[200:], traj.q[200:])
    # the blend adds far less than the limits allow
    extra = cmd - traj.q
    assert np.abs(np.diff(extra, axis=0)).max() / CONTROL_PERIOD_S < 0.01 * PANDA_LIMITS.dq_max.min()
    assert np.abs(np.diff(extra, 2, axis=0)).max() / CONTROL_PERIOD_S**2 < 0.02 * PANDA_LIMITS.ddq_max.min()
    assert np.abs(np.diff(extra, 3, axis=0)).max() / CONTROL_PERIOD_S**3 < 0.01 * PANDA_LIMITS.dddq_max.min()


def test_a_short_trajectory_blends_within_itself_or_is_refused():
    traj = min_jerk(Q_START, Q_START + 1e-4, 0.02)
    assert check_trajectory(traj, Q_START, 1e-3) is None
    cmd = command_stream(traj, Q_START + 1e-6, blend_s=0.2)
    np.testing.assert_array_equal(cmd[-1], traj.q[-1])  # the blend is over by the end
    robot, fake, _ = make_robot(q=Q_START)
    fake.state.q_d = list(Q_START + 9e-4)  # as far as the tolerance allows, on a 20 ms motion
    result = robot.execute(traj)
    assert not result.completed and "start_blend_s" in str(result.fault) and "control_joint_position" not in fake.calls


def test_player_follows_the_robots_clock_and_ends_with_motion_finished():
    commands = driver_commands(np.arange(10 * 7, dtype=float).reshape(10, 7), FakeJointPositions)
    assert [c.motion_finished for c in commands] == [False] * 9 + [True]
    player = StreamPlayer(commands)
    got = [player(None, FakeDuration(p)).q[0] for p in (0, 1, 1, 3, 1, 10)]
    assert got == [0.0, 7.0, 14.0, 35.0, 42.0, 63.0]  # a late tick skips ahead; the end is held
    assert player.index == 9


def test_player_remembers_when_the_robot_first_felt_a_contact():
    from types import SimpleNamespace

    player = StreamPlayer(driver_commands(np.zeros((10, 7)), FakeJointPositions))
    for k, contact in enumerate([0, 0, 0, 1, 1, 0]):
        player(SimpleNamespace(cartesian_contact=[0.0] * 5 + [float(contact)]), FakeDuration(0 if k == 0 else 1))
    assert player.contact_index == 3
    quiet = StreamPlayer(driver_commands(np.zeros((3, 7)), FakeJointPositions))
    quiet(SimpleNamespace(cartesian_contact=[0.0] * 6), FakeDuration(0))
    quiet(None, FakeDuration(1))  # a state without the flags (an older driver): no contact
    assert quiet.contact_index is None


def test_driver_commands_are_libfrankas_joint_positions():
    lf = pytest.importorskip("panda_py.libfranka")
    q = min_jerk(Q_START, Q_START + 0.1, 0.05).q
    commands = driver_commands(q, lf.JointPositions)
    assert len(commands) == len(q) and commands[-1].motion_finished and not commands[0].motion_finished
    np.testing.assert_allclose(np.array([c.q for c in commands]), q)


# ----------------------------------------------------------------------------- execution


def test_configuration_reaches_the_driver():
    config = FrankaConfig(
        robot_ip="172.16.0.2", upper_torque_thresholds_nm=(40.0,) * 7, load_mass_kg=0.12, load_com_m=(0.0, 0.05, 0.03)
    )
    robot, fake, _ = make_robot(config)
    assert isinstance(robot, Robot)
    assert fake.calls[:3] == ["set_collision_behavior", "set_joint_impedance", "set_load"]
    assert fake.impedance == list(config.joint_impedance_nm_per_rad)
    assert fake.collision_args[1] == [40.0] * 7 and fake.collision_args[0] == list(config.lower_torque_thresholds_nm)
    assert fake.load_args == (0.12, [0.0, 0.05, 0.03], [0.0] * 9)


def test_execute_streams_the_commands_as_sampled():
    robot, fake, _ = make_robot()
    traj = min_jerk(Q_START, Q_START + 0.25, 0.8)
    result = robot.execute(traj)
    assert result.completed and result.fault is None
    assert result.executed_s == pytest.approx(traj.duration_s)
    np.testing.assert_allclose(np.array(fake.commands), traj.q, atol=1e-12)
    np.testing.assert_allclose(result.q_end, traj.q[-1])


def test_a_late_tick_skips_ahead_on_the_robots_clock():
    robot, fake, _ = make_robot()
    fake.periods_ms = [1, 1, 4]  # the third period came 4 ms after the second
    traj = min_jerk(Q_START, Q_START + 0.1, 0.5)
    assert robot.execute(traj).completed
    np.testing.assert_allclose(np.array(fake.commands[:5]), traj.q[[0, 1, 2, 6, 7]])
    assert len(fake.commands) == len(traj.q) - 3


def test_execute_refuses_before_moving():
    robot, fake, _ = make_robot()
    off = robot.execute(min_jerk(Q_START + 0.01, Q_START + 0.2, 1.0))
    assert not off.completed and off.fault.kind == FaultKind.START_MISMATCH.value
    fake.state.robot_mode = SimpleNamespace(name="kReflex")
    not_ready = robot.execute(min_jerk(Q_START, Q_START + 0.2, 1.0))
    assert not_ready.fault.kind == FaultKind.NOT_READY.value and "recover()" in str(not_ready.fault)
    fake.state.robot_mode = SimpleNamespace(name="kUserStopped")
    assert isinstance(robot.execute(min_jerk(Q_START, Q_START + 0.2, 1.0)).fault, UserStopError)
    assert "control_joint_position" not in fake.calls
    with pytest.raises(DataError):
        robot.execute("not a trajectory")


def test_a_reflex_during_execution_is_reported_with_where_it_happened():
    robot, fake, _ = make_robot()
    fake.fail_at = (300, REFLEX_MSG.format('"joint_reflex"'), "kReflex")
    result = robot.execute(min_jerk(Q_START, Q_START + 0.2, 1.0))
    assert not result.completed and isinstance(result.fault, ReflexError)
    assert result.fault.kind == FaultKind.COLLISION.value and "0.299 s" in str(result.fault)
    assert result.executed_s == pytest.approx(0.299)
    assert robot.mode is RobotMode.REFLEX


def test_stop_preempts_the_motion_without_a_fault():
    robot, fake, _ = make_robot()
    fake.on_tick = lambda tick: robot.stop() if tick == 50 else None
    result = robot.execute(min_jerk(Q_START, Q_START + 0.2, 1.0))
    assert not result.completed and result.fault is None and "stop" in fake.calls
    assert result.executed_s == pytest.approx(0.050)
    q_here = np.array(fake.state.q)
    fake.on_tick = None
    assert robot.execute(min_jerk(q_here, Q_START, 0.5)).completed  # the stop does not stick to the next motion
    robot.stop()  # idle: nothing to preempt
    assert fake.calls.count("stop") == 1


def test_state_while_moving_is_the_control_loops():
    """libfranka forbids a second read while a control loop runs: state() then gives
    the state the loop last received."""
    robot, fake, panda = make_robot()
    seen, reads_while_moving = [], []
    fake.on_tick = lambda tick: seen.append(robot.state().q[0]) if tick == 100 else None
    get_state = panda.get_state
    panda.get_state = lambda: reads_while_moving.append(fake.moving) or get_state()
    traj = min_jerk(Q_START, Q_START + 0.2, 0.5)
    assert robot.execute(traj).completed
    assert seen == [pytest.approx(traj.q[100, 0])] and not any(reads_while_moving)


# ----------------------------------------------------------------------------- recovery


def test_recover_refuses_while_the_user_stop_is_pressed():
    robot, fake, _ = make_robot()
    fake.state.robot_mode = SimpleNamespace(name="kUserStopped")
    with pytest.raises(UserStopError, match="release it"):
        robot.recover()
    assert "automatic_error_recovery" not in fake.calls


def test_recover_clears_a_reflex_and_checks_the_mode_afterwards():
    robot, fake, _ = make_robot()
    fake.state.robot_mode = SimpleNamespace(name="kReflex")
    fake.state.current_errors = FakeErrors(["joint_reflex"])
    robot.recover()
    assert fake.calls.count("automatic_error_recovery") == 1 and robot.mode is RobotMode.IDLE

    fake.state.robot_mode = SimpleNamespace(name="kReflex")
    fake.recovery_result = "kReflex"
    with pytest.raises(RobotFault, match="recover"):
        robot.recover()


def test_recover_from_idle_with_errors_up_and_from_a_clean_idle():
    robot, fake, _ = make_robot()
    robot.recover()
    assert "automatic_error_recovery" not in fake.calls
    fake.state.current_errors = FakeErrors(["communication_constraints_violation"])
    robot.recover()
    assert fake.calls.count("automatic_error_recovery") == 1


def test_recover_that_libfranka_rejects_says_what_to_do():
    robot, fake, _ = make_robot()
    fake.state.robot_mode = SimpleNamespace(name="kReflex")
    fake.recovery_error = "libfranka: Automatic Error Recovery command rejected: manual error recovery required!"
    with pytest.raises(ReflexError, match="Desk"):
        robot.recover()


# ----------------------------------------------------------------------------- teaching


def test_width_resampling_interpolates_and_holds_the_ends():
    samples = WidthSamples(t_s=np.array([0.3, 0.1, 0.2, 0.2]), width_m=np.array([0.03, 0.01, 0.015, 0.025]))
    w = resample_width(np.array([0.0, 0.1, 0.15, 0.2, 0.25, 0.5]), samples)
    np.testing.assert_allclose(w, [0.01, 0.01, 0.015, 0.02, 0.025, 0.03])
    assert resample_width(np.array([0.0]), WidthSamples(np.array([]), np.array([]))) is None


def test_recording_from_the_drivers_log():
    log = {"q": [np.full((7, 1), 0.1 * i) for i in range(5)], "time": [np.array([[1000.0 + i]]) for i in range(5)]}
    rec = recording_from_log(log, WidthSamples(np.array([1.000, 1.004]), np.array([0.08, 0.04])))
    np.testing.assert_allclose(rec.t, [0.0, 0.001, 0.002, 0.003, 0.004])
    assert rec.q.shape == (5, 7) and rec.q[4, 0] == pytest.approx(0.4)
    np.testing.assert_allclose(rec.gripper_width_m, [0.08, 0.07, 0.06, 0.05, 0.04])
    assert recording_from_log(log, None).gripper_width_m is None
    with pytest.raises(ReflexError):
        recording_from_log({"q": [], "time": []}, None)


def test_guiding_records_the_joint_log_and_the_hands_width_on_the_robots_clock():
    hand = FakeHand()
    robot, fake, panda = make_robot(FrankaConfig(robot_ip="172.16.0.2", gripper_sample_hz=200.0), hand=hand)
    t0 = time.monotonic()
    panda.clock = lambda: int((time.monotonic() - t0) * 1e3) + 5000  # robot clock, ms
    hand.width_of_time = lambda: 0.08 - 0.2 * (time.monotonic() - t0)  # closing at 0.2 m/s
    robot.start_guiding()
    assert ("enable_logging", 600_000) in panda.calls and ("teaching_mode", True) in panda.calls
    fake.state.robot_mode = SimpleNamespace(name="kMove")  # teaching mode is a torque controller
    assert robot.mode is RobotMode.GUIDING
    with pytest.raises(ReflexError, match="stop_guiding"):
        robot.recover()
    time.sleep(0.12)
    n = 100
    panda.log = {"q": [np.full(7, 0.01 * i) for i in range(n)], "time": [[5010.0 + i] for i in range(n)]}
    rec = robot.stop_guiding()
    assert ("teaching_mode", False) in panda.calls and panda.calls[-1] == ("disable_logging",)
    assert robot.mode is RobotMode.IDLE
    assert rec.t[0] == 0.0 and rec.t[-1] == pytest.approx(0.099) and rec.q.shape == (n, 7)
    expected = 0.08 - 0.2 * (5.010 + rec.t - 5.0)
    np.testing.assert_allclose(rec.gripper_width_m, expected, atol=0.0025)  # 1 ms clock steps, 5 ms sampling
    with pytest.raises(ReflexError, match="not started"):
        robot.stop_guiding()


def test_thresholds_refused_at_connect_are_set_before_the_first_motion():
    fake = FakeRobot()
    refusals = iter(
        [
            RuntimeError(
                "libfranka: Set Collision Behavior command rejected: command not possible in "
                'the current mode ("Reflex")!'
            )
        ]
    )

    def set_collision_behavior(*args):
        error = next(refusals, None)
        if error is not None:
            raise error
        fake.calls.append("set_collision_behavior")

    fake.set_collision_behavior = set_collision_behavior
    robot = FrankaRobot(FakePanda(fake), FrankaConfig(robot_ip="172.16.0.2"), FakeJointPositions)
    assert "set_collision_behavior" not in fake.calls
    assert robot.execute(min_jerk(Q_START, Q_START + 0.1, 0.5)).completed
    assert fake.calls[:4] == ["set_collision_behavior", "set_joint_impedance", "set_load", "control_joint_position"]


def test_a_reflex_while_teaching_keeps_what_was_recorded(caplog):
    robot, fake, panda = make_robot()
    robot.start_guiding()
    panda.log = {"q": [np.zeros(7), np.ones(7)], "time": [[10.0], [11.0]]}

    def raise_error():
        raise RuntimeError(REFLEX_MSG.format('"joint_position_limits_violation"'))

    panda.raise_error = raise_error
    rec = robot.stop_guiding()
    assert rec.q.shape == (2, 7) and rec.gripper_width_m is None
    assert "joint position limit" in caplog.text and panda.calls[-1] == ("disable_logging",)


def test_guiding_needs_an_idle_arm():
    robot, fake, _ = make_robot()
    fake.state.robot_mode = SimpleNamespace(name="kReflex")
    with pytest.raises(ReflexError, match="recover"):
        robot.start_guiding()


# ----------------------------------------------------------------------------- hand


def test_grasp_reports_held_only_when_libfranka_and_the_hand_agree():
    hand = FakeHand()
    gripper = FrankaGripper(hand)
    assert isinstance(gripper, Gripper) and gripper.max_width_m == pytest.approx(0.0805)
    res = gripper.grasp(0.02, 0.05, 30.0, 0.004, 0.006)
    assert res.held and res.width_m == 0.02 and hand.calls[-1] == ("grasp", 0.02, 0.05, 30.0, 0.004, 0.006)
    hand.grasp_result = (False, 0.0, False)  # closed on nothing
    assert gripper.grasp(0.02) == GraspResult(held=False, width_m=0.0)
    hand.grasp_result = (True, 0.02, False)  # the object slipped out since
    assert not gripper.grasp(0.02).held


def test_hand_refuses_bad_input_before_commanding_and_maps_failures():
    hand = FakeHand()
    gripper = FrankaGripper(hand)
    for call in (
        lambda: gripper.move(0.1),
        lambda: gripper.move(0.02, speed_m_s=0.5),
        lambda: gripper.grasp(0.02, force_n=200.0),
        lambda: gripper.grasp(0.02, epsilon_inner_m=-1e-3),
    ):
        with pytest.raises(GripperError):
            call()
    assert hand.calls == []
    hand.move_ok = False
    with pytest.raises(GripperError, match="did not reach"):
        gripper.move(0.01)
    hand.error = "libfranka gripper: Command failed!"
    with pytest.raises(GripperError, match="Command failed"):
        gripper.grasp(0.02)


def test_the_hand_opens_on_a_thread_of_its_own_and_its_wait_reports_a_blocked_finger():
    import threading

    hand = FakeHand(width=0.02)
    release = threading.Event()
    real_move = hand.move

    def slow_move(width, speed):  # libfranka's move blocks until the fingers are there
        release.wait(2.0)
        return real_move(width, speed)

    hand.move = slow_move
    gripper = FrankaGripper(hand)
    wait = gripper.open_while_moving(0.035, 0.1)
    assert hand.calls == []  # returned before the hand got there: the arm may move meanwhile
    release.set()
    wait()
    assert hand.calls == [("move", 0.035, 0.1)] and gripper.width() == pytest.approx(0.035)
    hand.move_ok = False
    wait = gripper.open_while_moving(0.04, 0.1)
    with pytest.raises(GripperError, match="did not reach"):
        wait()
    with pytest.raises(GripperError):
        gripper.open_while_moving(0.1)  # past the hand's opening: refused before commanding


def test_the_hand_closes_ahead_on_a_thread_of_its_own_after_the_delay_asked(monkeypatch):
    from cvfd.hal import franka_gripper

    hand = FakeHand(width=0.04)
    slept = []
    monkeypatch.setattr(franka_gripper.time, "sleep", slept.append)
    gripper = FrankaGripper(hand)
    wait = gripper.close_while_moving(0.025, 0.05, after_s=0.3)
    wait()
    assert slept == [0.3] and hand.calls == [("move", 0.025, 0.05)]  # the delay first, then the move
    hand.move_ok = False
    wait = gripper.close_while_moving(0.02, 0.05)
    with pytest.raises(GripperError, match="did not reach"):
        wait()
    with pytest.raises(GripperError, match="start"):
        gripper.close_while_moving(0.02, 0.05, after_s=-1.0)  # refused before commanding


def test_max_width_before_and_after_homing():
    hand = FakeHand(max_width=0.0)  # not homed yet
    gripper = FrankaGripper(hand)
    assert gripper.max_width_m == 0.08
    gripper.homing()
    assert gripper.max_width_m == pytest.approx(0.079)
