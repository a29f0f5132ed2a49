"""The real arm and hand: a Franka Emika Panda (FER) and its Franka Hand, through panda-python.

Driver ``panda_py`` (libfranka 0.9.2, ``pip install 'cvfd[franka]'``); ``hal.franka.driver = "pylibfranka"`` is
refused (FR3 only). Trajectories (time-scaled, sampled every 1 ms) are streamed as they are, never re-timed. Before
anything moves, the robot must be idle, the trajectory must start within ``start_tolerance_rad`` of the measured
position (``START_MISMATCH``) and stay within ``max_speed_factor`` times the Panda's limits, else it is refused with
the fault and the arm does not move. The GIL is held while a trajectory runs: keep other threads light
(``hal.franka.realtime`` in production). :meth:`FrankaRobot.stop` from another thread brakes the arm to rest
(``completed=False``, no fault); meanwhile :meth:`FrankaRobot.state` is the control loop's last state.
:meth:`FrankaRobot.start_guiding` / :meth:`FrankaRobot.stop_guiding` teach (zero-torque, 1 kHz log, hand widths).
:meth:`FrankaRobot.recover` raises :class:`~cvfd.errors.UserStopError` while the user stop is pressed and raises
unless the arm ends idle. Driver errors are mapped by :mod:`cvfd.hal.franka_errors`; the hand's failures raise
:class:`~cvfd.errors.GripperError`.

Design notes: docs/design/franka-backend.md
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from cvfd.errors import CommunicationError, ConfigError, DataError, GripperError, ReflexError, RobotFault, UserStopError
from cvfd.hal.franka_config import FrankaConfig
from cvfd.hal.franka_errors import (
    Disconnected,
    active_errors,
    fault_from_exception,
    is_preemption,
    mode_from_libfranka,
)
from cvfd.hal.franka_gripper import FrankaGripper
from cvfd.hal.franka_motion import StreamPlayer, check_trajectory, command_stream, driver_commands
from cvfd.hal.franka_teaching import WidthSampler, recording_from_log
from cvfd.hal.types import (
    CONTROL_PERIOD_S,
    ExecutionResult,
    FaultKind,
    GuidingRecording,
    JointState,
    JointTrajectory,
    RobotMode,
)

_log = logging.getLogger(__name__)

#: The pip command that installs the Panda's driver.
PANDA_PY_INSTALL = "pip install 'panda-python==1.1.1'  (from a cvfd checkout: pip install -e \".[franka]\")"
#: Joint samples per second of panda-python's state log (one per control cycle).
LOG_RATE_HZ = 1.0 / CONTROL_PERIOD_S
#: libfranka's robot modes by name (compared by name so a fake driver needs no enum).
_USER_STOPPED, _GUIDING, _IDLE = "kUserStopped", "kGuiding", "kIdle"
_NEEDS_RECOVERY = ("kReflex", "kOther", "kAutomaticErrorRecovery")


def _import_panda_py():
    """panda_py and its libfranka module, or ConfigError saying how to install them."""
    try:
        import panda_py
        import panda_py.libfranka as libfranka
    except ImportError as e:
        raise ConfigError(
            f"hal.franka.driver = 'panda-python', but panda_py is not installed here ({e}). Install "
            f"it: {PANDA_PY_INSTALL}"
        ) from e
    return panda_py, libfranka


def connect_franka(config: FrankaConfig) -> tuple["FrankaRobot", FrankaGripper]:
    """Connect to the arm and its hand at ``config.robot_ip``, set the collision
    thresholds and the load; raises :class:`~cvfd.errors.ConfigError` for a driver that
    is missing or does not serve the Panda, :class:`~cvfd.errors.CommunicationError`
    if the robot cannot be reached."""
    if config.driver == "pylibfranka":
        raise ConfigError(
            "hal.franka.driver = 'pylibfranka': Franka's pylibfranka binds libfranka >= 0.15, which serves the FR3 "
            "only; the Panda (FER) of this cell needs libfranka 0.9.x. Set hal.franka.driver = 'panda-python' "
            f"({PANDA_PY_INSTALL}). For an FR3, cvfd has no backend yet (pip install pylibfranka would be its driver)."
        )
    if not config.robot_ip:
        raise ConfigError("hal.franka.robot_ip: the arm's FCI address is needed (e.g. 172.16.0.2)")
    panda_py, libfranka = _import_panda_py()
    realtime = libfranka.RealtimeConfig.kEnforce if config.realtime else libfranka.RealtimeConfig.kIgnore
    try:
        panda = panda_py.Panda(config.robot_ip, realtime_config=realtime)
    except getattr(panda_py, "IncompatibleVersionError", ()) as e:  # panda-python >= 1.1 names the build
        raise ConfigError(
            f"hal.franka: the robot at {config.robot_ip} speaks another libfranka protocol than this panda-python: {e}"
        ) from e
    except RuntimeError as e:
        if "realtime" in str(e).lower():
            raise ConfigError(
                f"hal.franka.realtime = true, but {e} Run cvfd on a PREEMPT_RT kernel with an rtprio "
                "limit, or set hal.franka.realtime = false."
            ) from e
        raise fault_from_exception(e, f"connecting to {config.robot_ip}") from e
    try:
        hand = libfranka.Gripper(config.robot_ip)
    except RuntimeError as e:
        raise GripperError(
            f"cannot connect to the Franka Hand at {config.robot_ip}: {e}. Check that the hand is "
            "mounted and enabled in Desk."
        ) from e
    gripper = FrankaGripper(hand)
    return FrankaRobot(panda, config, libfranka.JointPositions, gripper), gripper


class FrankaRobot:
    """The Panda as a :class:`cvfd.hal.protocols.Robot` (module doc).

    Parameters
    ----------
    panda : panda_py.Panda
        The connected driver object (or a fake with the same methods, for tests).
    config : FrankaConfig
        Limits scale, start tolerance, collision thresholds, load, teaching options.
    joint_positions_type : type
        libfranka's ``JointPositions`` command type.
    gripper : FrankaGripper, optional
        The hand, whose width is recorded while teaching.
    """

    def __init__(self, panda, config: FrankaConfig, joint_positions_type, gripper: FrankaGripper | None = None):
        self._panda = panda
        self._robot = panda.get_robot()
        self.config = config
        self._joint_positions = joint_positions_type
        self._gripper = gripper
        self._player: StreamPlayer | None = None
        self._stop_requested = threading.Event()
        self._read_lock = threading.Lock()
        self._guiding = False
        self._sampler: WidthSampler | None = None
        self._configured = False
        try:
            self._configure()
        except RobotFault as e:  # e.g. connected in reflex: retried before the first motion
            _log.warning("%s", e)

    def _configure(self) -> None:
        """Collision thresholds, joint impedance and load, once; the robot refuses them
        outside idle."""
        if self._configured:
            return
        c = self.config
        try:
            self._robot.set_collision_behavior(
                list(c.lower_torque_thresholds_nm),
                list(c.upper_torque_thresholds_nm),
                list(c.lower_force_thresholds_n),
                list(c.upper_force_thresholds_n),
            )
            self._robot.set_joint_impedance(list(c.joint_impedance_nm_per_rad))
            self._robot.set_load(c.load_mass_kg, list(c.load_com_m), list(c.load_inertia_kgm2))
        except RuntimeError as e:
            raise fault_from_exception(e, "while setting the collision thresholds, impedance and load") from e
        self._configured = True

    def close(self) -> None:
        """Disconnect from the arm (and its hand): libfranka closes its connection when the driver objects go.
        Later calls fail as on a lost connection (:class:`~cvfd.errors.CommunicationError`)."""
        if self._player is not None:
            raise ReflexError("cannot close while a trajectory runs: stop() it first.", kind=FaultKind.NOT_READY.value)
        if self._guiding:
            self.stop_guiding()
        self._panda = self._robot = Disconnected("the Panda")
        if self._gripper is not None:
            self._gripper.close()

    # ------------------------------------------------------------------ state

    def _read(self):
        """The latest libfranka RobotState: the control loop's while a trajectory
        runs, else a fresh read (panda-python's cached one while teaching)."""
        player = self._player
        if player is not None and player.state is not None:
            return player.state
        try:
            # One reader at a time: panda-python's get_state from two threads at once (the daemon's
            # watchdog and its worker) never returns, and holds the GIL (found against the emulated
            # controller; tests/test_franka_emulator.py).
            with self._read_lock:
                return self._panda.get_state()
        except RuntimeError as e:
            raise fault_from_exception(e, "while reading the robot state") from e

    def _mode_of(self, s) -> RobotMode:
        # panda-python's teaching mode is a torque controller: libfranka reports kMove.
        mode = mode_from_libfranka(s.robot_mode)
        return RobotMode.GUIDING if self._guiding and mode in (RobotMode.MOVING, RobotMode.IDLE) else mode

    def state(self) -> JointState:
        s = self._read()
        return JointState(
            t_s=s.time.to_sec(), q=np.array(s.q, dtype=float), dq=np.array(s.dq, dtype=float), mode=self._mode_of(s)
        )

    @property
    def mode(self) -> RobotMode:
        try:
            return self._mode_of(self._read())
        except CommunicationError:
            return RobotMode.OFFLINE

    # ------------------------------------------------------------------ motion

    def _not_ready(self, what: str, state) -> RobotFault:
        name = getattr(state.robot_mode, "name", str(state.robot_mode))
        if name == _USER_STOPPED:
            return UserStopError(
                f"cannot {what}: the user stop is engaged. Release it, then call recover().",
                kind=FaultKind.USER_STOP.value,
            )
        hint = "call stop_guiding() first" if self._guiding or name == _GUIDING else "call recover() first"
        errors = active_errors(state.current_errors)
        listed = f" (errors: {', '.join(errors)})" if errors else ""
        return ReflexError(f"cannot {what} in libfranka mode {name}{listed}: {hint}.", kind=FaultKind.NOT_READY.value)

    def execute(self, trajectory: JointTrajectory) -> ExecutionResult:
        """Stream ``trajectory`` (1 ms samples) to the arm; returns when it ended, was
        stopped, or a reflex stopped it. Refused (nothing moves) when the arm is not
        idle, the start is off, or a limit would be broken (module doc)."""
        if not isinstance(trajectory, JointTrajectory):
            raise DataError(f"execute() takes a JointTrajectory, got {type(trajectory).__name__}")
        s = self._read()
        q_now = np.array(s.q, dtype=float)
        if self._guiding or getattr(s.robot_mode, "name", None) != _IDLE:
            return ExecutionResult(False, 0.0, q_now, self._not_ready("execute a trajectory", s))
        c = self.config
        try:
            self._configure()
            fault = check_trajectory(trajectory, q_now, c.start_tolerance_rad, c.max_speed_factor)
        except RobotFault as e:
            fault = e
        if fault is None:
            q_cmd = command_stream(trajectory, np.array(s.q_d, dtype=float), c.start_blend_s)
            blended = JointTrajectory(trajectory.times, q_cmd, trajectory.dq)
            fault = check_trajectory(blended, q_cmd[0], c.start_tolerance_rad, c.max_speed_factor)
            if fault is not None:
                fault = type(fault)(
                    f"{fault} (after blending the start difference of "
                    f"{np.abs(q_cmd[0] - trajectory.q[0]).max():.2g} rad out over "
                    f"hal.franka.start_blend_s: start the trajectory at state().q or make it "
                    "longer)",
                    kind=fault.kind,
                )
        if fault is not None:
            return ExecutionResult(False, 0.0, q_now, fault)
        player = StreamPlayer(driver_commands(q_cmd, self._joint_positions))
        return self._run(player, len(q_cmd))

    def _run(self, player: StreamPlayer, n_commands: int) -> ExecutionResult:
        self._stop_requested.clear()
        self._player = player
        fault: RobotFault | None = None
        try:
            self._robot.control_joint_position(player)
        except RuntimeError as e:
            if not (self._stop_requested.is_set() and is_preemption(e)):  # our stop() is not a fault
                fault = fault_from_exception(e, f"{max(player.index, 0) * CONTROL_PERIOD_S:.3f} s into the trajectory")
        finally:
            self._player = None
        try:
            q_end = np.array(self._read().q, dtype=float)
        except RobotFault as e:
            fault = fault or e
            q_end = np.array(player.state.q, dtype=float) if player.state is not None else np.full(7, np.nan)
        completed = fault is None and not self._stop_requested.is_set() and player.index == n_commands - 1
        felt = None if player.contact_index is None else player.contact_index * CONTROL_PERIOD_S
        return ExecutionResult(completed, max(player.index, 0) * CONTROL_PERIOD_S, q_end, fault, felt)

    def stop(self) -> None:
        """Stop a running trajectory now (any thread): libfranka's ``Robot.stop()``
        preempts it and the arm brakes to rest. Does nothing while idle or teaching."""
        self._stop_requested.set()
        if self._player is None:
            return
        try:
            self._robot.stop()
        except RuntimeError as e:
            _log.warning("stop(): %s (the motion ends anyway when the connection drops)", e)

    def recover(self) -> None:
        """Clear a reflex so that the arm accepts commands again (module doc); raises
        :class:`UserStopError` while the user stop is pressed, a
        :class:`~cvfd.errors.RobotFault` if the arm is still not idle afterwards."""
        if self._player is not None:
            raise ReflexError(
                "cannot recover while a trajectory runs: stop() it first.", kind=FaultKind.NOT_READY.value
            )
        if self._guiding:
            raise ReflexError(
                "cannot recover while teaching: call stop_guiding() first.", kind=FaultKind.NOT_READY.value
            )
        s = self._read()
        name = getattr(s.robot_mode, "name", str(s.robot_mode))
        if name == _USER_STOPPED:
            raise UserStopError(
                "the user stop is pressed: release it (turn the button until it pops out), then call recover() again.",
                kind=FaultKind.USER_STOP.value,
            )
        if name == _GUIDING:
            raise ReflexError(
                "the arm is being guided with the buttons on its hand: release them, then call recover().",
                kind=FaultKind.NOT_READY.value,
            )
        if name in _NEEDS_RECOVERY or bool(s.current_errors):
            try:
                self._robot.automatic_error_recovery()
            except RuntimeError as e:
                raise fault_from_exception(e, "during automatic error recovery") from e
        after = self._read()
        if getattr(after.robot_mode, "name", None) != _IDLE:
            raise self._not_ready("resume after recovery", after)

    # ------------------------------------------------------------------ teaching

    def start_guiding(self) -> None:
        """Teaching mode from idle: the arm floats, the joint stream and the hand's
        width are recorded until :meth:`stop_guiding`."""
        s = self._read()
        if self._guiding or getattr(s.robot_mode, "name", None) != _IDLE:
            raise self._not_ready("start guiding", s)
        self._configure()  # the load matters most here: it is what gravity compensation holds
        try:
            self._panda.enable_logging(int(self.config.max_guiding_s * LOG_RATE_HZ))
            self._panda.teaching_mode(True)
        except RuntimeError as e:
            self._panda.disable_logging()
            raise fault_from_exception(e, "while starting teaching mode") from e
        self._guiding = True
        if self._gripper is not None:
            self._sampler = WidthSampler(self._gripper, self._panda, self.config.gripper_sample_hz)
            self._sampler.start()

    def stop_guiding(self) -> GuidingRecording:
        """Leave teaching mode; the joint stream since :meth:`start_guiding` at the
        driver's 1 kHz, with the hand's width interpolated onto it."""
        if not self._guiding:
            raise ReflexError(
                "stop_guiding(): teaching mode was not started (call start_guiding()).", kind=FaultKind.NOT_READY.value
            )
        samples = self._sampler.stop() if self._sampler is not None else None
        self._sampler = None
        self._guiding = False
        # The demonstration is kept whatever went wrong on the way out: the log is read
        # even if leaving teaching mode failed, and the fault is only logged (mode tells).
        for step in (self._panda.raise_error, lambda: self._panda.teaching_mode(False)):
            try:
                step()
            except RuntimeError as e:
                _log.warning("teaching mode: %s", fault_from_exception(e, "while teaching"))
        try:
            log = self._panda.get_log()
        except RuntimeError as e:
            raise fault_from_exception(e, "while reading the teaching log") from e
        finally:
            self._panda.disable_logging()
        return recording_from_log(log, samples, int(self.config.max_guiding_s * LOG_RATE_HZ))
