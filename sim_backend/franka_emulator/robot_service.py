"""The Panda's research interface as libfranka 0.9.2 sees it, served from a :class:`~sim_backend.robot.SimRobot`.

One client at a time (as the real controller): TCP commands on ``(host, robot_port)``, robot states over UDP
every millisecond to the port the client named in Connect, from the socket its commands come back to.

Timing. Idle, a state goes out every 1 ms of wall time. During a motion the service is in lock step by
default (``EmulatorConfig.lock_step``): each state waits up to ``command_wait_s`` for the command answering it,
so the Python threads' jitter on either side does not starve the stream and the simulated arm runs
deterministically; without lock step a command has one period. A state whose command does not come in time is
missed: the arm holds its last command and ``control_command_success_rate`` falls. After
``missed_commands_to_violation`` missed in a row the controller stops the motion with libfranka's
``communication_constraints_violation`` reflex. :meth:`RobotService.delay_commands` provokes that in a test:
the next commands are treated as late.

Motion. ``Move`` in joint-position mode (libfranka's ``control_joint_position``, as cvfd streams) is run on the
simulated arm's :class:`~sim_backend.robot_live.LiveStream`: the same limits, collisions, injected faults, stop
and user stop as a direct execution; a fault there becomes libfranka's reflex (the error flag, ``kReflex``, Move
answered ``kReflexAborted``), ``StopMove`` (libfranka's ``Robot::stop``) ends it answered ``kPreempted``. The
state echoes the desired values libfranka's rate limiter and filter start from (``q_d``, ``dq_d``, ``ddq_d``).
Torque control (an external controller, libfranka's joint-velocity generator at zero) holds the arm where it
is, or moves it along :meth:`RobotService.guide_along`: a person guiding the arm in teaching mode.
"""

from __future__ import annotations

import logging
import socket
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from cvfd.errors import ConfigError, RobotFault
from cvfd.hal.types import CONTROL_PERIOD_S, FaultKind, RobotMode as SimMode
import sim_backend.franka_emulator.wire as wire
from sim_backend.franka_emulator.clock_map import ClockMap
from sim_backend.franka_emulator.model_library import model_library_bytes
from sim_backend.franka_emulator.service import SocketService, clients
from sim_backend.robot import SimRobot
from sim_backend.robot_live import live_stream

_log = logging.getLogger(__name__)

#: The Franka Hand's flange-to-nominal-end-effector transform: 103.4 mm along z, turned -45 deg about z.
F_T_NE = pin.SE3(pin.utils.rotate("z", -np.pi / 4), np.array([0.0, 0.0, 0.1034]))
#: The nominal end effector in the panda_hand frame: the fingertips' centre, 103.4 mm along z (F_T_NE above it).
HAND_T_EE = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.1034]))
#: The hand's mass (kg), centre of mass in the flange frame (m) and inertia (kg m^2), as Desk configures it.
HAND_MASS_KG = 0.73
HAND_COM_M = (-0.01, 0.0, 0.03)
HAND_INERTIA_KGM2 = (0.001, 0.0, 0.0, 0.0, 0.0025, 0.0, 0.0, 0.0, 0.0017)
#: Error flag raised for each of the simulated arm's fault kinds.
ERROR_OF_KIND = {
    FaultKind.COLLISION.value: wire.Error.CARTESIAN_REFLEX,
    FaultKind.JOINT_POSITION_LIMIT.value: wire.Error.JOINT_MOTION_GENERATOR_POSITION_LIMITS_VIOLATION,
    FaultKind.JOINT_VELOCITY_LIMIT.value: wire.Error.JOINT_MOTION_GENERATOR_VELOCITY_LIMITS_VIOLATION,
    FaultKind.JOINT_ACCELERATION_DISCONTINUITY.value: wire.Error.JOINT_MOTION_GENERATOR_VELOCITY_DISCONTINUITY,
    FaultKind.JOINT_JERK_DISCONTINUITY.value: wire.Error.JOINT_MOTION_GENERATOR_ACCELERATION_DISCONTINUITY,
    FaultKind.START_MISMATCH.value: wire.Error.JOINT_MOTION_GENERATOR_VELOCITY_DISCONTINUITY,
    FaultKind.COMMUNICATION.value: wire.Error.COMMUNICATION_CONSTRAINTS_VIOLATION,
}
#: The emulated cell's camera and farmer (``cvfd.hal.sim_link``'s default address is on it).
CELL_PORT = 1339
#: How far (in ticks) the state stream may fall behind its schedule before it gives the lost time up (the
#: states of a shorter stall go out back to back; libfranka keeps the newest).
CATCH_UP_TICKS = 50
#: Python's thread switch interval (s) while an emulator runs: its 1 ms ticks cannot wait the default 5 ms for
#: the interpreter behind the simulator's other threads.
SWITCH_INTERVAL_S = 0.0005
#: Ticks over which ``control_command_success_rate`` is counted.
SUCCESS_RATE_WINDOW = 100


@dataclass(frozen=True)
class EmulatorConfig:
    """How the emulated controller serves (see the module doc).

    ``host``: the address it listens on (loopback only: the client loads the model library this controller
    sends); ``robot_port``, ``gripper_port``: TCP ports (libfranka connects to 1337 and 1338); ``cell_port``: the
    camera's and farmer's (:mod:`~sim_backend.franka_emulator.cell_service`);
    ``lock_step``: during a motion each state waits for its command; ``command_wait_s``: how long (s) in lock
    step; ``missed_commands_to_violation``: missed commands in a row that stop a motion with the
    communication reflex; ``gripper_state_rate_hz``: the hand's state stream; ``idle_timeout_s``: the
    service stops by itself after this long (s) without a client (0: never); ``real_time_factor``: a motion's
    ticks run this many times faster than real time (1.0: as the Panda; None: each as soon as its command came,
    as fast as the client goes, with lock step), idle ones at 1 kHz always."""

    host: str = "127.0.0.1"
    robot_port: int = wire.ROBOT_PORT
    gripper_port: int = wire.GRIPPER_PORT
    cell_port: int = CELL_PORT
    lock_step: bool = True
    command_wait_s: float = 0.1
    missed_commands_to_violation: int = 20
    gripper_state_rate_hz: float = 100.0
    idle_timeout_s: float = 0.0
    real_time_factor: float | None = 1.0

    def __post_init__(self) -> None:
        r = self.real_time_factor
        if r is not None and not 0.0 < r <= 1000.0:
            raise ConfigError(f"real_time_factor must be in (0, 1000] or None (as fast as the client), got {r}")
        if r is None and not self.lock_step:
            raise ConfigError("real_time_factor None (as fast as the client answers) needs lock_step")
        if not self.host.startswith("127."):
            raise ConfigError(
                f"the emulated Franka controller serves loopback only (127.x.x.x), got host {self.host!r}: "
                "its clients load the model library it sends"
            )
        if not 0.0 < self.command_wait_s <= 1.0:
            raise ConfigError(
                f"command_wait_s must be in (0, 1] s (libfranka times out after 1 s), got {self.command_wait_s}"
            )
        if self.missed_commands_to_violation < 1:
            raise ConfigError("missed_commands_to_violation must be at least 1")


class _Motion:
    """A running Move: its request, the live stream on the arm, what the client commanded."""

    def __init__(self, command_id: int, move, stream, q: np.ndarray):
        self.command_id = command_id
        self.controller = wire.MoveControllerMode(int(move["controller_mode"]))
        self.generator = wire.MoveMotionGeneratorMode(int(move["motion_generator_mode"]))
        self.stream = stream
        self.q_desired = np.repeat(q[None], 3, axis=0)  # the last three desired positions, oldest first
        self.tau_desired = np.zeros(7)
        self.commands_seen = 0
        self.missed_in_a_row = 0
        self.received: deque[int] = deque(maxlen=SUCCESS_RATE_WINDOW)  # 1: the command came in time

    @property
    def torque_controlled(self) -> bool:
        return self.controller is wire.MoveControllerMode.EXTERNAL_CONTROLLER


class RobotService(SocketService):
    """The emulated controller's robot side (module doc). ``start()`` binds and serves on threads of its own;
    ``close()`` (or the context manager) stops them. ``lock`` serialises it with the hand's service."""

    def __init__(self, robot: SimRobot, config: EmulatorConfig = EmulatorConfig(), lock=None):
        super().__init__()
        self.robot = robot
        self.config = config
        self._lock = lock if lock is not None else threading.RLock()  # shared with the hand: one world
        self._client: socket.socket | None = None
        self._udp_target: tuple[str, int] | None = None
        self._motion: _Motion | None = None
        self._errors = np.zeros(wire.N_ERRORS, dtype=bool)
        self._last_motion_errors = np.zeros(wire.N_ERRORS, dtype=bool)
        self._stop_requested = False
        self._delayed_commands = 0
        self._guide: deque[np.ndarray] = deque()
        self._load = (0.0, np.zeros(3), np.zeros(9))
        self._message_id = 0
        self._switch_interval_s: float | None = None
        self._ee_cache: tuple[bytes, np.ndarray] = (b"", np.zeros(16))
        r = config.real_time_factor
        self._motion_tick_s = 0.0 if r is None else CONTROL_PERIOD_S / r
        self._last_client_s = time.monotonic()
        #: Wall time (s) of each state sent and each command received, for the timing figures.
        self.state_times_s: deque[float] = deque(maxlen=200_000)
        self.round_trips_s: deque[float] = deque(maxlen=200_000)
        #: libfranka's clock against the simulated one (the judge finds a task's executions with it).
        self.clock_map = ClockMap()

    # ------------------------------------------------------------------ life cycle

    def start(self) -> RobotService:
        self._switch_interval_s = sys.getswitchinterval()  # given back at close: the process is not ours
        sys.setswitchinterval(min(self._switch_interval_s, SWITCH_INTERVAL_S))
        self._open(self.config.host, self.config.robot_port, self._serve_tcp, self._stream_states, "franka-robot")
        return self

    def _sockets(self) -> tuple[socket.socket | None, ...]:
        return (self._client, *super()._sockets())

    def close(self) -> None:
        super().close()
        if self._switch_interval_s is not None:
            sys.setswitchinterval(self._switch_interval_s)
            self._switch_interval_s = None

    @property
    def connected(self) -> bool:
        """Whether a client is connected now."""
        return self._client is not None

    def __enter__(self) -> RobotService:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def timing(self) -> dict:
        """The stream's figures so far: ``states`` sent and their rate (Hz), the gaps between them (p99, max,
        s), ``commands`` received in time and their round trip from the state they answer (p50, p99, max, s)."""
        states = np.array(self.state_times_s)
        trips = np.array(self.round_trips_s)
        out: dict = {"states": len(states), "commands": len(trips)}
        if len(states) > 1:
            out["state_rate_hz"] = float((len(states) - 1) / (states[-1] - states[0]))
            gaps = np.diff(states)
            out["state_gap_p99_s"], out["state_gap_max_s"] = float(np.percentile(gaps, 99)), float(gaps.max())
        if len(trips):
            p50, p99 = np.percentile(trips, [50, 99])
            out["round_trip_p50_s"], out["round_trip_p99_s"], out["round_trip_max_s"] = (
                float(p50),
                float(p99),
                float(trips.max()),
            )
        return out

    # ------------------------------------------------------------------ test and simulator hooks

    def delay_commands(self, n: int) -> None:
        """Treat the next ``n`` commands as arriving too late (a network that stalls)."""
        with self._lock:
            self._delayed_commands = int(n)

    def guide_along(self, q_samples: np.ndarray) -> None:
        """A person guides the arm through ``q_samples`` (n, 7) rad, one per millisecond, while the arm is
        torque controlled (panda-python's teaching mode)."""
        with self._lock:
            self._guide.extend(np.asarray(q_samples, dtype=float).reshape(-1, 7))

    @property
    def guiding_left(self) -> int:
        """Samples of :meth:`guide_along` not yet passed."""
        return len(self._guide)

    # ------------------------------------------------------------------ TCP

    def _stop_when_idle(self) -> None:
        """Stop by itself after ``idle_timeout_s`` without a client (EmulatorConfig)."""
        if self.config.idle_timeout_s and time.monotonic() - self._last_client_s > self.config.idle_timeout_s:
            _log.info("franka emulator: no client for %.0f s, stopping", self.config.idle_timeout_s)
            self._closed.set()

    def _serve_tcp(self) -> None:
        assert self._tcp is not None
        for client in clients(self._tcp, self._closed, self._stop_when_idle):
            client.settimeout(0.1)
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._client = client
            try:
                self._serve_client(client)
            finally:
                with self._lock:
                    if self._motion is not None:
                        self._end_motion(None, completed=False)
                    self._udp_target = None
                client.close()
                self._client = None
                self._last_client_s = time.monotonic()

    def _serve_client(self, client: socket.socket) -> None:
        buffer = b""
        while not self._closed.is_set():
            try:
                chunk = client.recv(65536)
            except TimeoutError:
                continue
            except OSError as e:
                _log.warning("franka emulator: the client's connection broke: %s", e)
                return
            if not chunk:
                _log.info("franka emulator: the client disconnected")
                return  # the client closed the connection
            buffer += chunk
            while len(buffer) >= wire.ROBOT_HEADER.itemsize:
                header = np.frombuffer(buffer[: wire.ROBOT_HEADER.itemsize], dtype=wire.ROBOT_HEADER)[0]
                size = int(header["size"])
                if len(buffer) < size:
                    break
                request, buffer = buffer[:size], buffer[size:]
                command, command_id = int(header["command"]), int(header["command_id"])
                try:
                    self._handle(client, command, command_id, request)
                except Exception:  # every request is answered: libfranka waits for its answer forever
                    _log.exception("franka emulator: robot command %d failed", command)
                    self._reply(client, command, command_id, wire.SetterStatus.COMMAND_NOT_POSSIBLE_REJECTED)

    def _reply(self, client: socket.socket, command: int, command_id: int, status: int, body: bytes = b"") -> None:
        with self._lock:
            try:
                client.sendall(wire.robot_response(command, command_id, status, body))
            except OSError as e:
                _log.warning("franka emulator: reply to command %d lost: %s", command, e)

    def _handle(self, client: socket.socket, command: int, command_id: int, request: bytes) -> None:
        body = request[wire.ROBOT_HEADER.itemsize :]
        try:
            kind = wire.RobotCommand(command)
        except ValueError:
            _log.warning("franka emulator: unknown robot command %d ignored", command)
            return
        if len(request) != wire.ROBOT_REQUEST_SIZE[kind]:
            _log.warning(
                "franka emulator: %s of %d bytes (libfranka 0.9.2 sends %d): rejected",
                kind.name,
                len(request),
                wire.ROBOT_REQUEST_SIZE[kind],
            )
            self._reply(client, command, command_id, wire.SetterStatus.COMMAND_NOT_POSSIBLE_REJECTED)
            return
        if kind is wire.RobotCommand.CONNECT:
            self._connect(client, command_id, body)
        elif kind is wire.RobotCommand.LOAD_MODEL_LIBRARY:
            try:
                library = model_library_bytes()
            except ConfigError as e:
                _log.error("franka emulator: %s", e)
                self._reply(client, command, command_id, 1)
                return
            self._reply(client, command, command_id, 0, library)
        elif kind is wire.RobotCommand.MOVE:
            self._move(client, command_id, np.frombuffer(body, dtype=wire.MOVE)[0])
        elif kind is wire.RobotCommand.STOP_MOVE:
            self._stop_move(client, command_id)
        elif kind is wire.RobotCommand.AUTOMATIC_ERROR_RECOVERY:
            self._recover(client, command_id)
        else:
            self._setter(client, kind, command_id, body)

    def _connect(self, client: socket.socket, command_id: int, body: bytes) -> None:
        request = np.frombuffer(body, dtype=wire.CONNECT)[0]
        version = wire.ROBOT_VERSION.to_bytes(2, "little")
        if int(request["version"]) != wire.ROBOT_VERSION:
            self._reply(client, wire.RobotCommand.CONNECT, command_id, 1, version)
            return
        with self._lock:
            self._udp_target = (client.getpeername()[0], int(request["udp_port"]))
        self._reply(client, wire.RobotCommand.CONNECT, command_id, 0, version)

    def _setter(self, client: socket.socket, kind: wire.RobotCommand, command_id: int, body: bytes) -> None:
        """Commands 3-11: accepted while the arm is idle, as the controller does."""
        if self._mode() is not wire.RobotMode.IDLE:
            self._reply(client, kind, command_id, wire.SetterStatus.COMMAND_NOT_POSSIBLE_REJECTED)
            return
        if kind is wire.RobotCommand.SET_LOAD:
            values = np.frombuffer(body, dtype="<f8")
            with self._lock:
                self._load = (float(values[0]), values[1:4].copy(), values[4:13].copy())
        if kind is wire.RobotCommand.GET_CARTESIAN_LIMIT:
            limit = np.zeros(3 + 16, dtype="<f8").tobytes() + b"\x00"
            self._reply(client, kind, command_id, wire.SetterStatus.SUCCESS, limit)
            return
        self._reply(client, kind, command_id, wire.SetterStatus.SUCCESS)

    def _move(self, client: socket.socket, command_id: int, move) -> None:
        rejected = wire.MoveStatus.COMMAND_NOT_POSSIBLE_REJECTED
        with self._lock:
            if self._motion is not None or self._mode() is not wire.RobotMode.IDLE:
                self._reply(client, wire.RobotCommand.MOVE, command_id, rejected)
                return
            generator = int(move["motion_generator_mode"])
            controller = int(move["controller_mode"])
            position = generator == wire.MoveMotionGeneratorMode.JOINT_POSITION
            torque = (
                generator == wire.MoveMotionGeneratorMode.JOINT_VELOCITY
                and controller == wire.MoveControllerMode.EXTERNAL_CONTROLLER
            )
            if not (position or torque):
                _log.warning("franka emulator: only joint-position and torque control are emulated")
                self._reply(client, wire.RobotCommand.MOVE, command_id, wire.MoveStatus.INVALID_ARGUMENT_REJECTED)
                return
            try:
                stream = live_stream(self.robot)
            except RobotFault:
                self._reply(client, wire.RobotCommand.MOVE, command_id, rejected)
                return
            self._stop_requested = False
            self._motion = _Motion(command_id, move, stream, self.robot.state().q)
        self._reply(client, wire.RobotCommand.MOVE, command_id, wire.MoveStatus.MOTION_STARTED)

    def _stop_move(self, client: socket.socket, command_id: int) -> None:
        with self._lock:
            if self._motion is None:
                self._reply(client, wire.RobotCommand.STOP_MOVE, command_id, wire.StopMoveStatus.SUCCESS)
                return
            self.robot.stop()
            self._stop_requested = True
        self._reply(client, wire.RobotCommand.STOP_MOVE, command_id, wire.StopMoveStatus.SUCCESS)

    def _recover(self, client: socket.socket, command_id: int) -> None:
        command = wire.RobotCommand.AUTOMATIC_ERROR_RECOVERY
        with self._lock:
            if self._motion is not None:
                self._reply(client, command, command_id, wire.RecoveryStatus.COMMAND_NOT_POSSIBLE_REJECTED)
                return
            try:
                self.robot.recover()
            except RobotFault:  # the user stop is still engaged
                self._reply(client, command, command_id, wire.RecoveryStatus.EMERGENCY_ABORTED)
                return
            self._errors[:] = False
        self._reply(client, command, command_id, wire.RecoveryStatus.SUCCESS)

    # ------------------------------------------------------------------ UDP

    def _mode(self) -> wire.RobotMode:
        if self._motion is not None:
            return wire.RobotMode.MOVE
        sim = self.robot.mode
        if sim is SimMode.USER_STOP:
            return wire.RobotMode.USER_STOPPED
        if sim in (SimMode.REFLEX, SimMode.OFFLINE) or self._errors.any():
            return wire.RobotMode.REFLEX
        if sim is SimMode.GUIDING:
            return wire.RobotMode.GUIDING
        return wire.RobotMode.IDLE

    def _O_T_EE(self, q: np.ndarray) -> np.ndarray:
        """(16,) the end effector's pose, column-major: computed again only when the arm moved (the 1 kHz
        stream repeats the same joints while it stands)."""
        key = q.tobytes()
        if key != self._ee_cache[0]:
            T_base_ee = self.robot.T_base_hand() * HAND_T_EE
            self._ee_cache = (key, wire.column_major(T_base_ee.homogeneous))
        return self._ee_cache[1]

    def _state(self) -> bytes:
        s = np.zeros((), dtype=wire.ROBOT_STATE)
        q = self.robot.state().q
        motion = self._motion
        s["message_id"] = self._message_id
        O_T_EE = self._O_T_EE(q)
        for name in ("O_T_EE", "O_T_EE_d", "O_T_EE_c"):
            s[name] = O_T_EE
        s["F_T_NE"] = s["F_T_EE"] = wire.column_major(F_T_NE.homogeneous)
        s["NE_T_EE"] = s["EE_T_K"] = wire.column_major(np.eye(4))
        s["m_ee"], s["F_x_Cee"], s["I_ee"] = HAND_MASS_KG, HAND_COM_M, HAND_INERTIA_KGM2
        s["m_load"], s["F_x_Cload"], s["I_load"] = self._load
        s["q"] = s["theta"] = q
        s["elbow"] = s["elbow_d"] = s["elbow_c"] = (q[2], -1.0)
        if motion is not None:
            qd = motion.q_desired
            s["q_d"] = qd[-1]
            s["dq_d"] = (qd[-1] - qd[-2]) / CONTROL_PERIOD_S
            s["ddq_d"] = (qd[-1] - 2 * qd[-2] + qd[-3]) / CONTROL_PERIOD_S**2
            s["dq"] = s["dtheta"] = s["dq_d"]
            s["tau_J_d"] = motion.tau_desired
            s["motion_generator_mode"] = wire.STATE_MODE_OF_MOVE[motion.generator]
            s["controller_mode"] = int(motion.controller)  # the same numbers for the first three
            received = motion.received
            s["control_command_success_rate"] = sum(received) / len(received) if received else 0.0
        else:
            s["q_d"] = q
            s["motion_generator_mode"] = wire.StateMotionGeneratorMode.IDLE
            s["controller_mode"] = wire.StateControllerMode.JOINT_IMPEDANCE
        s["errors"] = self._errors
        s["reflex_reason"] = self._last_motion_errors
        s["robot_mode"] = self._mode()
        return s.tobytes()

    def _stream_states(self) -> None:
        """One state per tick; in a motion, the command answering it (module doc)."""
        assert self._udp is not None
        udp, period = self._udp, CONTROL_PERIOD_S
        next_tick = time.perf_counter()
        while not self._closed.is_set():
            with self._lock:
                target = self._udp_target
                if target is not None:
                    self._message_id += 1
                    self.clock_map.book(self._message_id, self.robot.clock.now_s)
                    payload = self._state()
            if target is None:
                time.sleep(0.01)
                next_tick = time.perf_counter()
                continue
            sent = time.perf_counter()
            try:
                udp.sendto(payload, target)
            except OSError:
                pass
            self.state_times_s.append(sent)
            motion = self._motion
            waiting = motion is not None and motion.commands_seen > 0
            wait_s = self.config.command_wait_s if waiting and self.config.lock_step else period
            command = self._receive_command(self._message_id, sent + wait_s)
            if command is not None:
                self.round_trips_s.append(time.perf_counter() - sent)
            with self._lock:
                if self._motion is not None:
                    try:
                        self._tick(command)
                    except Exception:  # the motion ends as a reflex; the controller streams on
                        _log.exception("franka emulator: a motion step failed")
                        if self._motion is not None:
                            self._end_motion(wire.Error.CARTESIAN_REFLEX, completed=False)
            # A tick of the motion takes 1 ms / real_time_factor of wall time (as soon as its command came,
            # with none); idle, 1 ms.
            tick_s = period if self._motion is None else self._motion_tick_s
            next_tick += tick_s  # a late tick shortens the next pause: the rate holds on average
            now = time.perf_counter()
            if now - next_tick > CATCH_UP_TICKS * period:
                next_tick = now  # far behind (a stall): go on from now rather than rush
            pause = next_tick - now
            if pause > 0:
                time.sleep(pause)

    def simulated_time_at(self, robot_time_s: float) -> float:
        """The simulated clock (s) when libfranka's state clock (``RobotState.time``, s) read ``robot_time_s``."""
        return self.clock_map.simulated_time_at(robot_time_s, self.robot.clock.now_s)

    def _receive_command(self, message_id: int, deadline: float):
        """The command answering state ``message_id``, or None by ``deadline`` (perf_counter s); older ones
        are dropped, as the controller drops late packets."""
        assert self._udp is not None
        while True:
            left = deadline - time.perf_counter()
            if left <= 0:
                return None
            self._udp.settimeout(left)
            try:
                data = self._udp.recv(4096)
            except (TimeoutError, BlockingIOError):
                return None
            except OSError:
                return None
            if len(data) != wire.ROBOT_COMMAND.itemsize:
                continue
            command = np.frombuffer(data, dtype=wire.ROBOT_COMMAND)[0]
            if int(command["message_id"]) == message_id:
                return command

    def _tick(self, command) -> None:
        """Apply this tick's command (None: none came in time) to the running motion."""
        motion = self._motion
        assert motion is not None
        if command is not None:
            motion.commands_seen += 1
            if self._delayed_commands > 0:  # arrived, but (as the test asked) too late to act on
                self._delayed_commands -= 1
                command = None
        if command is None:
            if motion.commands_seen == 0:
                return  # libfranka reads states before its first command: not a miss
            motion.received.append(0)
            motion.missed_in_a_row += 1
            if motion.missed_in_a_row >= self.config.missed_commands_to_violation:
                self._end_motion(wire.Error.COMMUNICATION_CONSTRAINTS_VIOLATION, completed=False)
                return
            q_next = self._guide.popleft() if motion.torque_controlled and self._guide else None
        else:
            motion.received.append(1)
            motion.missed_in_a_row = 0
            motion.tau_desired = np.array(command["tau_J_d"], dtype=float)
            if motion.torque_controlled:
                q_next = self._guide.popleft() if self._guide else None
            else:
                q_next = np.array(command["q_c"], dtype=float)
        fault = None
        if q_next is not None:
            fault = motion.stream.step(q_next, guided=motion.torque_controlled)
            motion.q_desired = np.vstack([motion.q_desired[1:], q_next[None]])
        elif motion.torque_controlled:
            motion.q_desired = np.vstack([motion.q_desired[1:], motion.q_desired[-1:]])
        if self._stop_requested:
            self._end_motion(None, completed=False, status=wire.MoveStatus.PREEMPTED)
        elif fault is not None:
            self._end_motion(ERROR_OF_KIND.get(fault.kind, wire.Error.CARTESIAN_REFLEX), completed=False)
        elif command is not None and bool(command["motion_generation_finished"]):
            self._end_motion(None, completed=True)

    def _end_motion(self, error: wire.Error | None, completed: bool, status: wire.MoveStatus | None = None) -> None:
        """End the running motion; answer its Move (``kSuccess``, ``status``, or ``kReflexAborted`` with the
        ``error`` flag raised)."""
        motion = self._motion
        assert motion is not None
        self._motion = None
        reflex = None
        if error is not None:  # the arm's own fault, if it raised one, stays the stream's
            kind = FaultKind.COMMUNICATION if error is wire.Error.COMMUNICATION_CONSTRAINTS_VIOLATION else None
            reflex = RobotFault(f"emulated controller: {error.name.lower()}", (kind or FaultKind.COLLISION).value)
        result = motion.stream.end(completed, reflex)
        flags = np.zeros(wire.N_ERRORS, dtype=bool)
        if error is not None:
            flags[int(error)] = True
        self._errors = flags.copy()
        self._last_motion_errors = flags
        if status is None:
            status = wire.MoveStatus.SUCCESS if error is None else wire.MoveStatus.REFLEX_ABORTED
        if self.robot.mode is SimMode.USER_STOP:
            status = wire.MoveStatus.EMERGENCY_ABORTED
        _log.debug("franka emulator: motion ended (%s), %d commands", status.name, result.executed_s * 1e3)
        if self._client is not None:
            self._reply(self._client, wire.RobotCommand.MOVE, motion.command_id, status)
