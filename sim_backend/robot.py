"""The simulated Panda: 1 kHz command streams, libfranka-like reflexes, collisions.

:class:`SimRobot` implements :class:`cvfd.hal.protocols.Robot` on simulated time (:class:`~sim_backend.clock.SimClock`),
kinematically: commands are followed exactly, and what the real robot would refuse or stop on is refused or stopped
here, with the error kinds cvfd meets on the real robot. Reflexes of :meth:`SimRobot.execute`, in this order: mode not
IDLE (``NOT_READY``; user stop, no connection), first command over ``start_tolerance_rad`` from the arm
(``START_MISMATCH``), both before anything moves; the stream's 1 kHz finite differences against PANDA_LIMITS (position,
velocity, acceleration, jerk: the arm stops at the command before the first offending one); the collision reflex while
it moves (links 1-7, hand, fingers, held objects: it stops within 1 mm of the contact, mode REFLEX). Every execution
and guiding stroke leaves an :class:`ExecutionRecord`. SI units (rad, m, s); simulated time, or paced to the wall clock
by ``real_time_factor``; :meth:`SimRobot.stop` stops within one control cycle. Not modelled: dynamics, tracking error,
torque limits, self-collision, the Cartesian limits, collisions while the fingers move, a real stop's deceleration.

Design notes: docs/design/simulated-robot.md
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from cvfd.errors import CommunicationError, DataError, RobotFault, UserStopError
from cvfd.hal.command_stream import LIMIT_SLACK, POSITION_SLACK_RAD, first_violation
from cvfd.hal.types import (
    CONTROL_PERIOD_S,
    ExecutionResult,
    FaultKind,
    GuidingRecording,
    JointState,
    JointTrajectory,
    RobotMode,
)
from cvfd.planning.limits import PANDA_LIMITS, JointLimits
from cvfd.planning.robot_model import Q_READY
from sim_backend.clock import SimClock
from sim_backend.faults import FaultInjection, FaultInjector
from sim_backend.hand import FingerGeometry
from sim_backend.robot_collision import ARM_DOF, ArmCollision, Bodies, Contact, HeldContact
from sim_backend.robot_reflexes import (
    collision_fault,
    guided_collision_fault,
    injected_fault,
    limit_fault,
    not_ready,
    offline_refusal,
    start_mismatch,
    user_stop_pressed,
    user_stop_refusal,
)
from sim_backend.robot_stream import FollowOutcome, StreamFollower
from sim_backend.world import World

#: Franka Hand: largest opening (m), i.e. 4 cm per finger.
MAX_FINGER_WIDTH_M = 0.08
#: What an attached object is attached to (``WorldObject.attached_to``).
ATTACHED_TO_HAND = "hand"


@dataclass(frozen=True)
class SimRobotConfig:
    """Options of :class:`SimRobot` (SI units).

    Attributes
    ----------
    limits : JointLimits
        Position, velocity, acceleration and jerk limits the reflexes hold.
    limit_slack : float
        Relative slack on the dynamic limits for float rounding (not a margin).
    position_slack_rad : float
        Absolute slack on the position limits (rad), for float rounding.
    start_tolerance_rad : float
        Largest difference between the first command and the arm (any joint).
    collision_check_period_s : float
        Longest time between two collision checks while moving.
    max_motion_per_check_m : float
        Largest motion of any point of the arm (or of a held object) between two
        collision checks; also how far before a contact the arm can stop.
    real_time_factor : float or None
        None: command streams run as fast as the CPU allows (simulated time only).
        A number ``r`` > 0 paces them to the wall clock: command k of a stream is not
        passed before ``k * 1 ms / r`` of wall time after the stream started (1.0: real
        time; 2.0: twice as fast). See docs/design/simulated-robot.md, "Timing and stop".
    fingers : FingerGeometry
        The fingertips' size against the Franka Hand's (the standard hand by default).
    """

    limits: JointLimits = field(default_factory=lambda: PANDA_LIMITS)
    limit_slack: float = LIMIT_SLACK
    position_slack_rad: float = POSITION_SLACK_RAD
    start_tolerance_rad: float = 1e-3
    collision_check_period_s: float = 0.002
    max_motion_per_check_m: float = 0.001
    real_time_factor: float | None = None
    fingers: FingerGeometry = field(default_factory=FingerGeometry)

    def __post_init__(self) -> None:
        r = self.real_time_factor
        number = isinstance(r, numbers.Real) and not isinstance(r, bool)
        if r is not None and not (number and math.isfinite(r) and r > 0.0):
            raise ValueError(f"real_time_factor must be None or a finite number > 0, got {r!r}")
        if self.collision_check_period_s < CONTROL_PERIOD_S:
            raise ValueError("collision_check_period_s must be at least one control period (1 ms)")
        if not self.max_motion_per_check_m > 0.0:
            raise ValueError("max_motion_per_check_m must be > 0")
        if not self.start_tolerance_rad >= 0.0:
            raise ValueError("start_tolerance_rad must be >= 0")


@dataclass
class ExecutionRecord:
    """What one execution (or guiding stroke) did, for the judge.

    ``kind``: ``"execute"`` or ``"guide"``; ``t_start_s``, ``t_end_s``: simulated time;
    ``q`` (n, 7): the configurations the arm went through at 1 kHz, from its start to
    where it stopped (for an execution a view of the command stream, no copy);
    ``contacts``: robot parts touching the world (a collision reflex);
    ``held_contacts``: held objects touching the world, at every collision check;
    ``completed`` and ``fault``: the outcome.
    ``stop_requested_at``: the command index (of ``q``'s stream) the arm had reached
    when :meth:`SimRobot.stop` (or the user stop) was called during this execution,
    None if it was not; ``stopped_at``: the index where that stop left the arm, None
    unless the execution was interrupted. ``stopped_at - stop_requested_at <= 1``.
    """

    kind: str
    t_start_s: float
    t_end_s: float
    q: np.ndarray
    contacts: list[Contact]
    held_contacts: list[HeldContact]
    completed: bool
    fault: RobotFault | None
    stop_requested_at: int | None = None
    stopped_at: int | None = None


# ----------------------------------------------------------------------------- robot


class SimRobot:
    """The Panda in simulation (implements :class:`cvfd.hal.protocols.Robot`).

    Parameters
    ----------
    world : World, optional
        What the arm can collide with (an empty world if omitted).
    clock : SimClock, optional
        Shared simulated time (a new clock at 0 s if omitted).
    faults : FaultInjection or FaultInjector, optional
        Injected faults (none by default); the gripper shares the injector.
    config : SimRobotConfig
        Reflex options and pacing (``real_time_factor``: None, as fast as possible).
    q_start : ndarray (7,), optional
        Initial joint angles (rad), Franka's ready pose by default.

    :meth:`stop` and :meth:`set_user_stop` may be called from any thread while
    :meth:`execute` runs in another; everything else is single-threaded.
    """

    def __init__(
        self,
        world: World | None = None,
        clock: SimClock | None = None,
        faults: FaultInjection | FaultInjector | None = None,
        config: SimRobotConfig = SimRobotConfig(),
        q_start: np.ndarray | None = None,
    ):
        self.world = world if world is not None else World()
        self.clock = clock if clock is not None else SimClock()
        self.faults = faults if isinstance(faults, FaultInjector) else FaultInjector(faults)
        self.config = config
        self.executions: list[ExecutionRecord] = []
        #: Called as ``listener(record, commanded_s)`` after each :meth:`execute` that
        #: started (not a refused one), with its :class:`ExecutionRecord` and the
        #: commanded duration (s): the cell's conditions hook in here (a pod that falls
        #: out of the fingers during a carry); a listener may edit the record.
        self.execution_listeners: list = []

        self._collision = ArmCollision(config.fingers)
        self._finger_width_m = MAX_FINGER_WIDTH_M
        self._q = np.array(Q_READY if q_start is None else q_start, dtype=float)
        self._check_q(self._q, "q_start")
        self._dq = np.zeros(ARM_DOF)
        self._mode = RobotMode.IDLE
        self._user_stop_engaged = False
        self._stream = StreamFollower()  # stop() / set_user_stop(True) may stop it from any thread
        self._attached: dict[str, np.ndarray] = {}  # name -> T_hand_obj (4, 4)
        self._gripper_mounted = False
        self._recording: tuple[list[np.ndarray], list[np.ndarray]] | None = None  # q and width chunks

    # ------------------------------------------------------------------ protocol

    @property
    def mode(self) -> RobotMode:
        return self._mode

    def state(self) -> JointState:
        """Joint state now; raises :class:`CommunicationError` while the link is down."""
        if self._mode is RobotMode.OFFLINE:
            raise CommunicationError(
                "no connection to the robot: its state is unknown. Check the network cable and "
                "the robot's controller, then call recover().",
                kind=FaultKind.COMMUNICATION.value,
            )
        return JointState(t_s=self.clock.now_s, q=self._q.copy(), dq=self._dq.copy(), mode=self._mode)

    def execute(self, trajectory: JointTrajectory) -> ExecutionResult:
        """Run a 1 kHz command stream to its end or to the first reflex (module doc;
        docs/design/simulated-robot.md)."""
        if not isinstance(trajectory, JointTrajectory):
            raise DataError(f"execute() takes a JointTrajectory, got {type(trajectory).__name__}")
        if abs(trajectory.period_s - CONTROL_PERIOD_S) > 1e-12:
            raise DataError(
                f"the Panda takes commands every {CONTROL_PERIOD_S * 1e3:g} ms; this trajectory is sampled every "
                f"{trajectory.period_s * 1e3:g} ms. Resample it with JointTrajectory.from_trajectory()."
            )
        t0 = self.clock.now_s
        refusal = self._refusal(trajectory.q[0])
        if refusal is not None:
            return self._finish("execute", t0, self._q[None].copy(), FollowOutcome(0, [], False, []), False, refusal)

        q_cmd = trajectory.q
        K = len(q_cmd)
        rate_hz = 1.0 / CONTROL_PERIOD_S
        cfg = self.config
        violation = first_violation(q_cmd, cfg.limits, rate_hz, cfg.limit_slack, cfg.position_slack_rad)
        injected = self.faults.execution_fault(t0, (K - 1) * CONTROL_PERIOD_S)

        # Candidate ends: (number of commands executed, what ends it). Earliest wins;
        # at a tie the robot's own limit check comes first (it acts on the command).
        ends: list[tuple[int, int, object]] = [(K, 2, None)]
        if violation is not None:
            ends.append((max(1, min(violation.command, K)), 0, violation))
        if injected is not None:
            ends.append((min(K, int(math.floor(injected.after_s / CONTROL_PERIOD_S + 1e-9)) + 1), 1, injected))
        n_run, _, cause = min(ends, key=lambda e: (e[0], e[1]))

        self._q = q_cmd[0].copy()
        self._mode = RobotMode.MOVING
        outcome = self._follow_stream(q_cmd[:n_run], t0)
        at = outcome.at

        fault: RobotFault | None = None
        injected_fired = False
        if outcome.contacts:
            fault = collision_fault(outcome.contacts, t0)
            self._mode = RobotMode.REFLEX
        elif outcome.interrupted:
            fault = self._interrupted_fault()
        elif cause is violation and violation is not None:
            fault = limit_fault(violation, K, rate_hz)
            self._mode = RobotMode.REFLEX
        elif cause is injected and injected is not None:
            injected_fired = True
            fault = injected_fault(injected, self.clock.now_s, at)
            self._mode = RobotMode.OFFLINE if injected.kind is FaultKind.COMMUNICATION else RobotMode.REFLEX
        else:
            self._mode = RobotMode.IDLE
        if injected is not None and not injected_fired:
            self.faults.not_reached(injected)  # stopped before it: a one-shot event stays armed
        completed = fault is None and not outcome.interrupted and at == K - 1
        self._dq = trajectory.dq[-1].copy() if completed else np.zeros(ARM_DOF)
        result = self._finish("execute", t0, q_cmd[: at + 1], outcome, completed, fault)
        for listener in self.execution_listeners:
            listener(self.executions[-1], (K - 1) * CONTROL_PERIOD_S)
        return result

    def stop(self) -> None:
        """Stop the motion within one control cycle (callable from any thread; the arm
        is kinematic: it is at rest at once). The execution record keeps the command
        index reached now (``stop_requested_at``) and where the arm stopped
        (``stopped_at``, at most one command later). An execution stopped this way
        reports ``completed=False`` without a fault. With no execution running it does
        nothing: the next execution starts afresh."""
        self._stream.request_stop()

    def recover(self) -> None:
        """REFLEX -> IDLE; USER_STOP -> IDLE once the user stop is released (raises
        :class:`UserStopError` while it is engaged); OFFLINE -> IDLE after reconnecting
        (takes ``faults.config.reconnect_s`` of simulated time)."""
        if self._mode is RobotMode.USER_STOP or self._user_stop_engaged:
            if self._user_stop_engaged:
                raise UserStopError(
                    "the user stop is engaged: release it (turn the button) before recovering.",
                    kind=FaultKind.USER_STOP.value,
                )
            self._mode = RobotMode.IDLE
        elif self._mode is RobotMode.OFFLINE:
            self.clock.advance(self.faults.config.reconnect_s)
            self._mode = RobotMode.IDLE
        elif self._mode is RobotMode.REFLEX:
            self._mode = RobotMode.IDLE
        self._dq = np.zeros(ARM_DOF)

    def start_guiding(self) -> None:
        """Enter guiding mode (from IDLE); the joint stream is recorded from now."""
        if self._mode is not RobotMode.IDLE:
            raise not_ready(self._mode, "start guiding")
        self._mode = RobotMode.GUIDING
        self._recording = ([self._q[None].copy()], [np.array([self._finger_width_m])])

    def stop_guiding(self) -> GuidingRecording:
        """Leave guiding mode; the 1 kHz joint stream (and gripper width, if a gripper
        is mounted) since :meth:`start_guiding`."""
        if self._recording is None:
            raise not_ready(self._mode, "stop guiding (it was not started)")
        qs, ws = self._recording
        self._recording = None
        if self._mode is RobotMode.GUIDING:
            self._mode = RobotMode.IDLE
        q = np.concatenate(qs)
        t = np.arange(len(q)) * CONTROL_PERIOD_S
        width = np.concatenate(ws) if self._gripper_mounted else None
        return GuidingRecording(t=t, q=q, gripper_width_m=width)

    # ------------------------------------------------------------------ sim-only

    def set_user_stop(self, engaged: bool) -> None:
        """Press (True) or release (False) the user stop. Pressing stops any motion
        and puts the robot in USER_STOP; after release, :meth:`recover` clears it."""
        self._user_stop_engaged = bool(engaged)
        if engaged:
            self._stream.request_stop()  # the same bookkeeping and latency as stop()
            self._mode = RobotMode.USER_STOP
            self._dq = np.zeros(ARM_DOF)

    def guide(self, q_target: np.ndarray, duration_s: float) -> ExecutionResult:
        """A person pulls the arm smoothly (minimum-jerk) to ``q_target`` (7,) rad over
        ``duration_s``, in 1 kHz steps that are recorded. A collision stops the arm at
        the obstacle (the person cannot push through): ``completed=False`` with a
        collision fault; the robot stays in guiding mode."""
        q_target = np.asarray(q_target, dtype=float)
        self._check_q(q_target, "q_target")
        n = max(1, int(round(duration_s / CONTROL_PERIOD_S)))
        tau = np.arange(1, n + 1) / n
        s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
        return self.guide_along(self._q + s[:, None] * (q_target - self._q))

    def guide_along(self, q_samples: np.ndarray) -> ExecutionResult:
        """A person moves the arm through ``q_samples`` (N, 7) rad, one per control
        period after the current configuration (recorded; collisions stop it)."""
        if self._mode is not RobotMode.GUIDING:
            raise not_ready(self._mode, "be guided (call start_guiding() first)")
        q_samples = np.atleast_2d(np.asarray(q_samples, dtype=float))
        if q_samples.ndim != 2 or q_samples.shape[1] != ARM_DOF or not np.all(np.isfinite(q_samples)):
            raise DataError(f"guide_along() takes finite joint samples (N, 7), got shape {q_samples.shape}")
        lim = self.config.limits
        slack = self.config.position_slack_rad
        if np.any(q_samples < lim.q_min - slack) or np.any(q_samples > lim.q_max + slack):
            raise DataError("a person cannot move the arm beyond its joint limits: samples out of range")
        t0 = self.clock.now_s
        stream = np.concatenate([self._q[None], q_samples])
        outcome = self._follow_stream(stream, t0)
        passed = stream[1 : outcome.at + 1]
        self._record(passed)
        fault: RobotFault | None = None
        if outcome.contacts:
            fault = guided_collision_fault(outcome.contacts[0])
        elif outcome.interrupted:
            fault = self._interrupted_fault()
        moving = outcome.at > 0 and fault is None
        self._dq = (stream[outcome.at] - stream[outcome.at - 1]) / CONTROL_PERIOD_S if moving else np.zeros(ARM_DOF)
        completed = fault is None and outcome.at == len(stream) - 1
        return self._finish("guide", t0, stream[: outcome.at + 1], outcome, completed, fault)

    def hold(self, duration_s: float) -> None:
        """Let ``duration_s`` pass with the arm still (recorded while guiding)."""
        self.pass_time(duration_s, self._finger_width_m, self._finger_width_m)

    def teleport(self, q: np.ndarray) -> None:
        """Put the arm at ``q`` (7,) rad at once (test set-up; no collision check).
        Held objects come along."""
        q = np.asarray(q, dtype=float)
        self._check_q(q, "q")
        self._q = q.copy()
        self._dq = np.zeros(ARM_DOF)
        self._move_attached(self._placements(self._q)[1])

    # -------------------------------------------------------------- hand, gripper

    def T_base_hand(self) -> pin.SE3:
        """Pose of the ``panda_hand`` frame now."""
        return pin.SE3(self._placements(self._q)[1])

    def hand_pose_at(self, q: np.ndarray) -> pin.SE3:
        """Pose of the ``panda_hand`` frame at joint angles ``q`` (7,) (sim-only, judge)."""
        return pin.SE3(self._placements(np.asarray(q, dtype=float))[1])

    def T_base_tcp(self) -> pin.SE3:
        """Pose of the ``panda_hand_tcp`` frame (between the fingertips) now."""
        return pin.SE3(self._placements(self._q)[1] @ self._collision.T_hand_tcp)

    @property
    def finger_width_m(self) -> float:
        return self._finger_width_m

    def set_finger_width(self, width_m: float) -> None:
        """Finger opening (m) for the collision geometry: the gripper sets it."""
        if not 0.0 <= width_m <= MAX_FINGER_WIDTH_M + 1e-9:
            raise DataError(f"finger width must be in [0, {MAX_FINGER_WIDTH_M}] m, got {width_m}")
        self._finger_width_m = float(min(width_m, MAX_FINGER_WIDTH_M))

    def mount_gripper(self) -> None:
        """A gripper is on the flange: guiding recordings carry its width."""
        self._gripper_mounted = True

    def attach(self, name: str, T_hand_obj: pin.SE3) -> None:
        """Attach world object ``name`` to the hand at ``T_hand_obj``: it moves with
        the hand and leaves the collision set (``attached_to = "hand"``)."""
        obj = self.world.objects[name]
        obj.attached_to = ATTACHED_TO_HAND
        self._attached[name] = np.array(T_hand_obj.homogeneous)
        self.world.move(name, pin.SE3(self._placements(self._q)[1] @ self._attached[name]))

    def detach(self, name: str) -> None:
        """Let go of ``name``: it stays where it is and collides again."""
        self._attached.pop(name, None)
        obj = self.world.objects.get(name)
        if obj is not None:
            obj.attached_to = None
            self.world.move(name, obj.T_base_obj)  # same pose; marks the world changed

    def attached_objects(self) -> dict[str, pin.SE3]:
        """Attached objects and their ``T_hand_obj``."""
        return {n: pin.SE3(T) for n, T in self._attached.items()}

    def pass_time(self, duration_s: float, width_from_m: float, width_to_m: float) -> None:
        """Let time pass with the arm still while the gripper's fingers move from
        ``width_from_m`` to ``width_to_m`` (sim-only, for the gripper); recorded at
        1 kHz while guiding, the width interpolated linearly."""
        if duration_s < 0.0:
            raise DataError(f"a duration must be >= 0 s, got {duration_s}")
        n = int(round(duration_s / CONTROL_PERIOD_S))
        if self._mode is RobotMode.GUIDING and self._recording is not None and n > 0:
            f = np.arange(1, n + 1) / n
            self._recording[0].append(np.repeat(self._q[None], n, axis=0))
            self._recording[1].append(width_from_m + f * (width_to_m - width_from_m))
            self.clock.advance(n * CONTROL_PERIOD_S)
        else:
            self.clock.advance(duration_s)

    def time_from_now(self, duration_s: float, width_m: float) -> Callable[[], None]:
        """Sim-only, for the gripper: ``duration_s`` of the fingers' own motion (to
        ``width_m``) that runs from now alongside whatever passes on the clock (an arm
        stream). The returned call lets the part not passed yet pass, the arm still."""
        if duration_s < 0.0:
            raise DataError(f"a duration must be >= 0 s, got {duration_s}")
        t_done = self.clock.now_s + duration_s

        def wait() -> None:
            left = t_done - self.clock.now_s
            if left > 0.0:
                self.pass_time(left, width_m, width_m)

        return wait

    # ------------------------------------------------------------------ internals

    def _check_q(self, q: np.ndarray, what: str) -> None:
        if q.shape != (ARM_DOF,) or not np.all(np.isfinite(q)):
            raise DataError(f"{what}: 7 finite joint angles expected, got {q!r}")
        lim = self.config.limits
        slack = self.config.position_slack_rad
        if np.any(q < lim.q_min - slack) or np.any(q > lim.q_max + slack):
            raise DataError(f"{what}: joint angles outside the Panda's limits: {np.round(q, 4)}")

    def _placements(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Collision geometry poses (G, 4, 4), ``T_base_hand`` (4, 4) and joint poses at
        ``q``, the fingers at the width the gripper set (:meth:`ArmCollision.placements`)."""
        return self._collision.placements(q, self._finger_width_m)

    def _move_attached(self, T_base_hand: np.ndarray) -> None:
        """Held objects follow the hand (the collision checks' world snapshot stays valid)."""
        self._collision.move_held(self.world, T_base_hand, self._attached)

    def _check(
        self, q: np.ndarray, t_s: float, bodies: Bodies, held_log: list[HeldContact]
    ) -> tuple[list[Contact], np.ndarray]:
        """:meth:`ArmCollision.check` of the arm at ``q`` (and what it holds) in this
        robot's world, fingers at the width the gripper set: the robot's contacts
        (empty: free) and the joint radii (7,) m for the motion bound of the next check."""
        return self._collision.check(self.world, q, self._finger_width_m, t_s, bodies, held_log)

    @property
    def _progress(self) -> int:
        """The index of the running stream the arm has passed (published after each step)."""
        return self._stream.progress

    def _follow_stream(self, stream: np.ndarray, t0_s: float) -> FollowOutcome:
        """Move the arm through ``stream`` (n, 7), one sample per control period from its
        first (the arm is there), with the collision checks, pacing and stop of
        :meth:`StreamFollower.follow` (a stop requested before this call is forgotten);
        leave the arm (and held objects) where it stopped. The clock is the caller's."""
        cfg = self.config
        bodies = self._collision.bodies(self.world, self._attached)
        outcome = self._stream.follow(
            stream,
            t0_s,
            lambda q, t_s, held_log: self._check(q, t_s, bodies, held_log),
            cfg.collision_check_period_s,
            cfg.max_motion_per_check_m,
            cfg.real_time_factor,
        )
        self._q = stream[outcome.at].copy()
        self._move_attached(self._placements(self._q)[1])
        return outcome

    def _finish(
        self,
        kind: str,
        t0_s: float,
        q_passed: np.ndarray,
        outcome: FollowOutcome,
        completed: bool,
        fault: RobotFault | None,
        clock_advanced: bool = False,
    ) -> ExecutionResult:
        """Advance the clock over what was executed (unless ``clock_advanced``: a live
        stream's steps did), log it, and report."""
        executed_s = outcome.at * CONTROL_PERIOD_S
        if kind == "execute" and not clock_advanced:
            self.clock.advance(executed_s)
        # (guide_along's clock advance happens in _record.)
        self.executions.append(
            ExecutionRecord(
                kind=kind,
                t_start_s=t0_s,
                t_end_s=self.clock.now_s,
                q=q_passed,
                contacts=outcome.contacts,
                held_contacts=outcome.held_contacts,
                completed=completed,
                fault=fault,
                stop_requested_at=outcome.stop_requested_at,
                stopped_at=outcome.at if outcome.interrupted else None,
            )
        )
        # What the real arm's contact detection reports: a held object pressing on the world.
        felt = min((h.t_s for h in outcome.held_contacts), default=None)
        return ExecutionResult(
            completed=completed,
            executed_s=executed_s,
            q_end=self._q.copy(),
            fault=fault,
            contact_at_s=None if felt is None else max(felt - t0_s, 0.0),
        )

    def _record(self, q_passed: np.ndarray) -> None:
        """Guiding: append the passed samples (and the finger width) and let their time pass."""
        if self._recording is not None and len(q_passed):
            self._recording[0].append(np.array(q_passed))
            self._recording[1].append(np.full(len(q_passed), self._finger_width_m))
        self.clock.advance(len(q_passed) * CONTROL_PERIOD_S)

    def _refusal(self, q_first: np.ndarray) -> RobotFault | None:
        """Why the robot would not start a stream whose first command is ``q_first``
        (7,) rad at all, or None."""
        if self._mode is RobotMode.USER_STOP or self._user_stop_engaged:
            return user_stop_refusal()
        if self._mode is RobotMode.OFFLINE:
            return offline_refusal()
        if self._mode is not RobotMode.IDLE:
            return not_ready(self._mode, "execute a trajectory")
        return start_mismatch(q_first, self._q, self.config.start_tolerance_rad)

    def _interrupted_fault(self) -> RobotFault | None:
        """The fault of a stream stopped by stop() (None) or by the user stop."""
        if self._user_stop_engaged:
            self._mode = RobotMode.USER_STOP
            return user_stop_pressed()
        if self._mode is RobotMode.MOVING:
            self._mode = RobotMode.IDLE
        return None
