"""The simulated Panda: 1 kHz command streams, libfranka-like reflexes, collisions.

:class:`SimRobot` implements :class:`cvfd.hal.protocols.Robot` on simulated time
(:class:`~sim_backend.clock.SimClock`), kinematically: commands are followed exactly
(ideal tracking), and what the real robot would refuse or stop on is refused or
stopped here, with the error kinds cvfd meets on the real robot.

Reflexes of :meth:`SimRobot.execute`, checked in this order before anything moves:

- mode not IDLE: ``NOT_READY`` (user stop engaged: :class:`UserStopError`; no
  connection: :class:`CommunicationError`); nothing moves;
- first command further than ``start_tolerance_rad`` (1e-3 rad) from the arm on any
  joint: ``START_MISMATCH``; nothing moves. Within the tolerance the arm is taken to
  be at the first command (the difference is sensor-noise level), so the stream's
  own finite differences are what is judged, as in :mod:`cvfd.planning.check`;
- the stream's 1 kHz finite differences, robot at rest before and after (libfranka
  differences its position commands the same way): position outside
  ``[q_min, q_max]`` (``JOINT_POSITION_LIMIT``), velocity above ``dq_max``
  (``JOINT_VELOCITY_LIMIT``), acceleration above ``ddq_max``
  (``JOINT_ACCELERATION_DISCONTINUITY``), jerk above ``dddq_max``
  (``JOINT_JERK_DISCONTINUITY``), with PANDA_LIMITS. Only values above the limit are
  rejected (relative slack 1e-6 for float rounding; no safety margin). The arm
  follows the stream up to the command before the first offending one and stops
  there, like the real controller that meets the bad command in its 1 kHz loop;
  when two quantities break at the same command, position is reported before
  velocity, acceleration and jerk. An abrupt end (the stream does not come to rest)
  breaks at the end padding: the arm is at the last command, the fault reported.

Collision reflex: the arm's links 1-7, the hand and the finger boxes (the URDF's
collision geometry, fingers at the width the gripper set) are tested with coal
against :meth:`World.collision_objects` (which leaves out what the gripper holds, so
the fingers never collide with their own object). ``panda_link0`` is not tested: the
base is bolted to the workcell and cannot move into anything. Rate: a check at the
start, then at most every ``collision_check_period_s`` (2 ms) and earlier whenever
the arm may have moved ``max_motion_per_check_m`` (1 mm) since the last check. That
motion is bounded from the joint path lengths since the check: a point at distance
``r_i`` from joint i's axis moves at most ``r_i |dq_i|``, and ``r_i`` (measured at
every check from the placed geometry boxes, plus the 1 mm the motion itself may add)
covers the links, hand, fingers and held objects. So no point of the arm (or of what
it holds) moves more than 1 mm between two checks, and nothing thicker than that (the
robot part and the obstacle together, along the motion; the thinnest finger box is
3.8 mm) can be passed through unseen. A 1 ms step that may move more is checked at
configurations inside the step, 1 mm apart. On contact the arm stops at the last
configuration checked free (within 1 mm of the contact), mode REFLEX, and the fault
names the robot link and the world object. Broad phase: axis-aligned boxes (robot
geometry boxes placed per check, world boxes cached until ``World.version`` changes)
in numpy; narrow phase: ``coal.collide`` on the overlapping pairs only. Cost: about
80 us a check on this kind of machine (2 cores), i.e. a slow insertion runs about
20x faster than real time, a full-speed move about 6x.

Objects attached to the hand (the gripper's grasp) move with it: their ``T_base_obj``
becomes ``T_base_hand * T_hand_obj`` wherever the arm stops (and they are checked at
that pose at every collision check on the way). Their contacts with the world are
logged (not a reflex: the judge needs them, e.g. the pod touching the collar). Every
execution and every guiding stroke leaves an :class:`ExecutionRecord` in
:attr:`SimRobot.executions`: the configurations passed, robot contacts, held-object
contacts, the outcome.

Timing and stop. Simulated time (the :class:`SimClock`) advances by the executed
duration when a stream ends. By default (``SimRobotConfig.real_time_factor`` None) a
stream runs as fast as the CPU allows. With ``real_time_factor`` r it is paced to the
wall clock (``time.perf_counter``): command k of a stream (executions and guiding
strokes; not :meth:`SimRobot.hold` or the gripper) is not passed before
``t0_wall + k * 1 ms / r``, the loop sleeping on the interrupt event until then (no
busy wait), and a collision-check step covers only the commands already due. The
collision-check rule above holds either way. :meth:`SimRobot.stop` (any thread, or
the user stop) stops a running stream within one control cycle: the record keeps
the command index reached at the call (``stop_requested_at``) and where the arm
stopped (``stopped_at``), with ``stopped_at - stop_requested_at <= 1`` in both modes.
Paced and on time, the interrupt is seen before each command (a stop racing with a
command lets that one command pass); otherwise a step already in flight may have
checked commands further on, and the arm stops at ``stop_requested_at + 1`` on the
path found free (commands checked ahead of the controller's time were never passed).
A stop with no stream running does nothing.

Not modelled: dynamics, tracking error, torque limits, self-collision (the planner
checks it), the Cartesian limits, collisions while the gripper's fingers move, the
deceleration of a real stop (the arm is at rest at once).
"""

from __future__ import annotations

import math
import numbers
import threading
import time
from dataclasses import dataclass, field

import coal
import numpy as np
import pinocchio as pin

from cvfd.errors import CommunicationError, ConfigError, DataError, ReflexError, RobotFault, UserStopError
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
from cvfd.planning.robot_model import FINGER_JOINTS, Q_READY, panda_description_files
from cvfd.skill.demonstration import TCP_FRAME
from sim_backend.clock import SimClock
from sim_backend.faults import FaultInjection, FaultInjector
from sim_backend.hand import FingerGeometry
from sim_backend.world import World

#: Joints of the arm (the model's first 7 configuration entries).
ARM_DOF = 7
#: The frame the gripper, the camera and held objects are placed in.
HAND_FRAME = "panda_hand"
#: Franka Hand: largest opening (m), i.e. 4 cm per finger.
MAX_FINGER_WIDTH_M = 0.08
#: Links whose geometry is never tested against the world (the base is bolted down).
STATIC_LINKS = ("panda_link0",)
#: Rest samples before and after a stream: a jerk stencil reaches three samples back.
_REST_PADDING = 3
#: Quantities of the finite-difference checks, in reporting priority, with the kind.
_DIFFERENCE_KINDS = (
    ("velocity", FaultKind.JOINT_VELOCITY_LIMIT, "rad/s"),
    ("acceleration", FaultKind.JOINT_ACCELERATION_DISCONTINUITY, "rad/s^2"),
    ("jerk", FaultKind.JOINT_JERK_DISCONTINUITY, "rad/s^3"),
)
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
        time; 2.0: twice as fast). See the module doc, "Timing and stop".
    fingers : FingerGeometry
        The fingertips' size against the Franka Hand's (the standard hand by default).
    """

    limits: JointLimits = field(default_factory=lambda: PANDA_LIMITS)
    limit_slack: float = 1e-6
    position_slack_rad: float = 1e-9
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


@dataclass(frozen=True)
class Contact:
    """A robot part touching a world object at ``t_s`` (simulated time, s)."""

    t_s: float
    robot_part: str
    world_object: str


@dataclass(frozen=True)
class HeldContact:
    """An object held by the gripper touching a world object at ``t_s`` (s)."""

    t_s: float
    held_object: str
    world_object: str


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


@dataclass(frozen=True)
class _LimitViolation:
    """The first command ``index`` at which a stream breaks a limit (``index`` may be
    past the stream's end: the stop after it is abrupt)."""

    index: int
    kind: FaultKind
    message: str


@dataclass(frozen=True)
class _Bodies:
    """The boxes checked against the world: the arm's G geometries, then H held
    objects. ``centre``, ``half`` (B, 3) in each body's frame, ``half_diag`` (B,),
    ``distal`` (7, B): moved by arm joint i; ``T_hand_held`` (H, 4, 4)."""

    geometries: list
    centre: np.ndarray
    half: np.ndarray
    half_diag: np.ndarray
    distal: np.ndarray
    held_names: list[str]
    held_geometries: list
    T_hand_held: np.ndarray


@dataclass
class _FollowOutcome:
    """Where :meth:`SimRobot._follow` left the arm: index ``at`` of the stream,
    the contacts that stopped it (empty: none), whether stop() or a user stop
    interrupted it, the held-object contacts seen, the index reached when a stop was
    requested (None: none was)."""

    at: int
    contacts: list[Contact]
    interrupted: bool
    held_contacts: list[HeldContact]
    stop_requested_at: int | None = None


# ----------------------------------------------------------------------------- limits


def first_limit_violation(
    q: np.ndarray, limits: JointLimits, rate_hz: float, slack: float = 1e-6, position_slack_rad: float = 1e-9
) -> _LimitViolation | None:
    """The first command of the stream ``q`` (K, 7) rad that breaks a limit, or None.

    The stream is padded with the robot at rest at ``q[0]`` before and at ``q[-1]``
    after; velocity, acceleration and jerk are backward differences at ``rate_hz``
    (as in :func:`cvfd.planning.check.finite_differences`). A difference belongs to
    the newest command of its stencil: that is the command the controller refuses.
    """
    K = len(q)
    dt = 1.0 / rate_hz
    P = np.concatenate([np.repeat(q[:1], _REST_PADDING, axis=0), q, np.repeat(q[-1:], _REST_PADDING, axis=0)])
    candidates: list[tuple[int, int, _LimitViolation]] = []  # (command, priority, violation)

    outside = np.maximum(limits.q_min - position_slack_rad - q, q - limits.q_max - position_slack_rad)  # > 0: out
    bad = np.flatnonzero((outside > 0.0).any(axis=1))
    if len(bad):
        k = int(bad[0])
        j = int(np.argmax(outside[k]))
        limit = limits.q_min[j] if q[k, j] < limits.q_min[j] else limits.q_max[j]
        candidates.append((k, 0, _LimitViolation(
            k, FaultKind.JOINT_POSITION_LIMIT,
            f"joint {j + 1} commanded to {q[k, j]:.4f} rad, beyond its limit {limit:.4f} rad, "
            f"at command {k} (t = {k * dt:.3f} s of the trajectory)")))

    d = P
    caps = (limits.dq_max, limits.ddq_max, limits.dddq_max)
    for order, ((name, kind, unit), cap) in enumerate(zip(_DIFFERENCE_KINDS, caps), start=1):
        d = np.diff(d, axis=0)  # order-th difference, unscaled: (K + 2P - order, 7)
        ratio = np.abs(d) * (rate_hz**order / cap)
        bad = np.flatnonzero((ratio > 1.0 + slack).any(axis=1))
        if not len(bad):
            continue
        i = int(bad[0])
        # d[i] has P[i + order] as its newest sample, which is command i + order - P.
        k = i + order - _REST_PADDING
        j = int(np.argmax(ratio[i]))
        value = d[i, j] * rate_hz**order
        where = f"at command {k} (t = {k * dt:.3f} s of the trajectory)" if k < K else "when the stream ends (it does not come to rest)"
        candidates.append((k, order, _LimitViolation(
            k, kind,
            f"joint {j + 1} {name} {value:.4g} {unit} above its limit {cap[j]:.4g} {unit} "
            f"({abs(value) / cap[j]:.2f} x) {where}")))
    if not candidates:
        return None
    return min(candidates, key=lambda c: (c[0], c[1]))[2]


# -------------------------------------------------------------------------- geometry


def _obb_to_aabb(T: np.ndarray, centre: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box (lo, hi), each (..., 3), of local boxes ``centre``/``half``
    (..., 3) placed by homogeneous transforms ``T`` (..., 4, 4)."""
    R = T[..., :3, :3]
    c = np.einsum("...ij,...j->...i", R, centre) + T[..., :3, 3]
    h = np.einsum("...ij,...j->...i", np.abs(R), half)
    return c - h, c + h


def _local_box(geometry) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half extents (3,) of a coal geometry's box in its own frame."""
    geometry.computeLocalAABB()
    lo = np.array(geometry.aabb_local.min_, dtype=float)
    hi = np.array(geometry.aabb_local.max_, dtype=float)
    return (lo + hi) / 2.0, (hi - lo) / 2.0


def _coal_transform(T: np.ndarray) -> coal.Transform3s:
    return coal.Transform3s(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]))


class _WorldSnapshot:
    """The world's collision objects with their base-frame boxes, valid for one
    ``World.version`` (rebuilt when something else moved)."""

    def __init__(self, world: World, box_cache: dict[str, tuple[object, np.ndarray, np.ndarray]]):
        self.names: list[str] = []
        self.geometries: list[object] = []
        self.transforms: list[coal.Transform3s] = []
        lo, hi = [], []
        for name, geometry, T_base_obj in world.collision_objects():
            cached = box_cache.get(name)
            if cached is None or cached[0] is not geometry:
                cached = (geometry, *_local_box(geometry))
                box_cache[name] = cached
            T = T_base_obj.homogeneous
            a, b = _obb_to_aabb(T, cached[1], cached[2])
            self.names.append(name)
            self.geometries.append(geometry)
            self.transforms.append(_coal_transform(T))
            lo.append(a)
            hi.append(b)
        self.lo = np.array(lo).reshape(-1, 3)
        self.hi = np.array(hi).reshape(-1, 3)

    def overlapping(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Indices (M, 2) of (query box, world object) pairs whose boxes overlap;
        ``lo``, ``hi`` (Q, 3) the query boxes."""
        if not len(self.names) or not len(lo):
            return np.zeros((0, 2), dtype=int)
        # Coarse pass on the union of the query boxes: most of the world is far away.
        near = ((self.lo <= hi.max(axis=0)) & (self.hi >= lo.min(axis=0))).all(axis=1).nonzero()[0]
        if not len(near):
            return np.zeros((0, 2), dtype=int)
        hit = ((lo[:, None, :] <= self.hi[near][None]) & (hi[:, None, :] >= self.lo[near][None])).all(axis=2)
        pairs = np.argwhere(hit)
        pairs[:, 1] = near[pairs[:, 1]]
        return pairs


class _ArmGeometry:
    """The collision geometry of links 1-7, hand and fingers, on the full model."""

    def __init__(self, model: pin.Model, geom_model: pin.GeometryModel):
        keep = [
            g for g in geom_model.geometryObjects if model.frames[g.parentFrame].name not in STATIC_LINKS
        ]
        self.link_names = [model.frames[g.parentFrame].name for g in keep]
        self.geometries = [g.geometry for g in keep]
        self.joint_ids = sorted({int(g.parentJoint) for g in keep})  # joints whose placement is read
        slot = {j: i for i, j in enumerate(self.joint_ids)}
        self.joint_slot = np.array([slot[int(g.parentJoint)] for g in keep])
        self.arm_joint_slot = np.array([slot[j] for j in range(1, ARM_DOF + 1)])
        for j in range(1, ARM_DOF + 1):
            if model.joints[j].shortname() != "JointModelRZ":
                raise ConfigError(f"the Panda model's joint {j} does not turn about its z axis")
        self.T_joint_geom = np.array([g.placement.homogeneous for g in keep])  # (G, 4, 4)
        boxes = [_local_box(g.geometry) for g in keep]
        self.centre = np.array([c for c, _ in boxes])  # (G, 3) in the geometry frames
        self.half = np.array([h for _, h in boxes])  # (G, 3)
        self.half_diag = np.linalg.norm(self.half, axis=1)  # (G,)
        # distal[i, g]: geometry g moves when arm joint i + 1 turns (serial chain; the
        # finger joints 8, 9 hang off joint 7).
        parent = np.array([int(g.parentJoint) for g in keep])
        self.distal = parent[None, :] >= np.arange(1, ARM_DOF + 1)[:, None]  # (7, G)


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

        urdf, _, share = panda_description_files()
        self._model = pin.buildModelFromUrdf(str(urdf))
        self._data = self._model.createData()
        geom = pin.buildGeomFromUrdf(self._model, str(urdf), pin.COLLISION, package_dirs=[str(share)])
        config.fingers.apply(self._model, geom)
        self._arm = _ArmGeometry(self._model, geom)
        self._finger_idx_q = [self._model.joints[self._model.getJointId(n)].idx_q for n in FINGER_JOINTS]
        self._hand_joint, self._T_joint_hand = self._frame_on_joint(HAND_FRAME)
        _, self._T_joint_tcp = self._frame_on_joint(TCP_FRAME)
        self._hand_slot = self._arm.joint_ids.index(self._hand_joint)
        self._T_hand_tcp = np.linalg.solve(self._T_joint_hand, self._T_joint_tcp)

        self._q_full = pin.neutral(self._model)
        self._finger_width_m = MAX_FINGER_WIDTH_M
        self._q = np.array(Q_READY if q_start is None else q_start, dtype=float)
        self._check_q(self._q, "q_start")
        self._dq = np.zeros(ARM_DOF)
        self._mode = RobotMode.IDLE
        self._user_stop_engaged = False
        self._interrupt = threading.Event()  # set by stop() / set_user_stop(True) from any thread
        # Stop bookkeeping, shared with stop() callers' threads. _progress: the stream
        # index the arm has passed (written by _follow only; an int, read without a
        # lock). The lock makes a stop request and the start / end of a stream atomic
        # to each other, so a request is booked on the stream it interrupts.
        self._stop_lock = threading.Lock()
        self._following = False
        self._progress = 0
        self._stop_requested_at: int | None = None
        self._attached: dict[str, np.ndarray] = {}  # name -> T_hand_obj (4, 4)
        self._gripper_mounted = False
        self._recording: tuple[list[np.ndarray], list[np.ndarray]] | None = None  # q and width chunks

        self._box_cache: dict[str, tuple[object, np.ndarray, np.ndarray]] = {}
        self._snapshot: _WorldSnapshot | None = None
        self._snapshot_version = -1
        self._req = coal.CollisionRequest()
        self._res = coal.CollisionResult()

    # ------------------------------------------------------------------ protocol

    @property
    def mode(self) -> RobotMode:
        return self._mode

    def state(self) -> JointState:
        """Joint state now; raises :class:`CommunicationError` while the link is down."""
        if self._mode is RobotMode.OFFLINE:
            raise CommunicationError(
                "no connection to the robot: its state is unknown. Check the network cable and "
                "the robot's controller, then call recover().", kind=FaultKind.COMMUNICATION.value)
        return JointState(t_s=self.clock.now_s, q=self._q.copy(), dq=self._dq.copy(), mode=self._mode)

    def execute(self, trajectory: JointTrajectory) -> ExecutionResult:
        """Run a 1 kHz command stream to its end or to the first reflex (module doc)."""
        if not isinstance(trajectory, JointTrajectory):
            raise DataError(f"execute() takes a JointTrajectory, got {type(trajectory).__name__}")
        if abs(trajectory.period_s - CONTROL_PERIOD_S) > 1e-12:
            raise DataError(
                f"the Panda takes commands every {CONTROL_PERIOD_S * 1e3:g} ms; this trajectory is sampled every "
                f"{trajectory.period_s * 1e3:g} ms. Resample it with JointTrajectory.from_trajectory().")
        t0 = self.clock.now_s
        refusal = self._refusal(trajectory)
        if refusal is not None:
            return self._finish("execute", t0, self._q[None].copy(), _FollowOutcome(0, [], False, []), False, refusal)

        q_cmd = trajectory.q
        K = len(q_cmd)
        rate_hz = 1.0 / CONTROL_PERIOD_S
        cfg = self.config
        violation = first_limit_violation(q_cmd, cfg.limits, rate_hz, cfg.limit_slack, cfg.position_slack_rad)
        injected = self.faults.execution_fault(t0, (K - 1) * CONTROL_PERIOD_S)

        # Candidate ends: (number of commands executed, what ends it). Earliest wins;
        # at a tie the robot's own limit check comes first (it acts on the command).
        ends: list[tuple[int, int, object]] = [(K, 2, None)]
        if violation is not None:
            ends.append((max(1, min(violation.index, K)), 0, violation))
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
            c = outcome.contacts[0]
            others = f" (and {len(outcome.contacts) - 1} more contacts)" if len(outcome.contacts) > 1 else ""
            fault = ReflexError(
                f"collision reflex: {c.robot_part} touched {c.world_object!r}{others} at t = {c.t_s:.3f} s, "
                f"{c.t_s - t0:.3f} s into the trajectory; the arm stopped there. Call recover() and move it away "
                "from the obstacle; check the object poses the plan used.", kind=FaultKind.COLLISION.value)
            self._mode = RobotMode.REFLEX
        elif outcome.interrupted:
            fault = self._interrupted_fault()
        elif cause is violation and violation is not None:
            fault = ReflexError(
                f"{violation.kind.value.replace('_', ' ')} reflex: {violation.message}; the arm stopped at the "
                "last command before it. Nothing beyond was executed: time-scale the path within the robot's "
                "limits (cvfd.planning.timescale) and call recover().", kind=violation.kind.value)
            self._mode = RobotMode.REFLEX
        elif cause is injected and injected is not None:
            injected_fired = True
            if injected.kind is FaultKind.COMMUNICATION:
                fault = CommunicationError(
                    f"{injected.message}: the robot stopped at t = {self.clock.now_s + at * CONTROL_PERIOD_S:.3f} s; "
                    "call recover() to reconnect.", kind=FaultKind.COMMUNICATION.value)
                self._mode = RobotMode.OFFLINE
            else:
                fault = ReflexError(
                    f"{injected.message} (fault injection); the arm stopped {at * CONTROL_PERIOD_S:.3f} s into the "
                    "trajectory. Call recover().", kind=injected.kind.value)
                self._mode = RobotMode.REFLEX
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
        self._request_stop()

    def _request_stop(self) -> None:
        """Book the index reached by the running stream (the first request counts) and
        raise the interrupt flag that :meth:`_follow` checks."""
        with self._stop_lock:
            if self._following and self._stop_requested_at is None:
                self._stop_requested_at = self._progress
            self._interrupt.set()

    def recover(self) -> None:
        """REFLEX -> IDLE; USER_STOP -> IDLE once the user stop is released (raises
        :class:`UserStopError` while it is engaged); OFFLINE -> IDLE after reconnecting
        (takes ``faults.config.reconnect_s`` of simulated time)."""
        if self._mode is RobotMode.USER_STOP or self._user_stop_engaged:
            if self._user_stop_engaged:
                raise UserStopError(
                    "the user stop is engaged: release it (turn the button) before recovering.",
                    kind=FaultKind.USER_STOP.value)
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
            raise self._not_ready("start guiding")
        self._mode = RobotMode.GUIDING
        self._recording = ([self._q[None].copy()], [np.array([self._finger_width_m])])

    def stop_guiding(self) -> GuidingRecording:
        """Leave guiding mode; the 1 kHz joint stream (and gripper width, if a gripper
        is mounted) since :meth:`start_guiding`."""
        if self._recording is None:
            raise self._not_ready("stop guiding (it was not started)")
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
            self._request_stop()  # the same bookkeeping and latency as stop()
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
            raise self._not_ready("be guided (call start_guiding() first)")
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
            c = outcome.contacts[0]
            fault = ReflexError(
                f"guided into an obstacle: {c.robot_part} touched {c.world_object!r} at t = {c.t_s:.3f} s",
                kind=FaultKind.COLLISION.value)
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
        return pin.SE3(self._placements(self._q)[1] @ self._T_hand_tcp)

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

    # ------------------------------------------------------------------ internals

    def _frame_on_joint(self, frame: str) -> tuple[int, np.ndarray]:
        fid = self._model.getFrameId(frame)
        f = self._model.frames[fid]
        return int(f.parentJoint), np.array(f.placement.homogeneous)

    def _check_q(self, q: np.ndarray, what: str) -> None:
        if q.shape != (ARM_DOF,) or not np.all(np.isfinite(q)):
            raise DataError(f"{what}: 7 finite joint angles expected, got {q!r}")
        lim = self.config.limits
        if np.any(q < lim.q_min - self.config.position_slack_rad) or np.any(q > lim.q_max + self.config.position_slack_rad):
            raise DataError(f"{what}: joint angles outside the Panda's limits: {np.round(q, 4)}")

    def _placements(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Collision geometry poses (G, 4, 4), ``T_base_hand`` (4, 4) and the poses of
        the joints the geometry hangs on (J, 4, 4, in ``_ArmGeometry.joint_ids`` order)
        at ``q``."""
        qf = self._q_full
        qf[:ARM_DOF] = q
        half = self._finger_width_m / 2.0
        for i in self._finger_idx_q:
            qf[i] = half
        pin.forwardKinematics(self._model, self._data, qf)
        oMi = self._data.oMi
        T_joint = np.array([oMi[j].homogeneous for j in self._arm.joint_ids])
        T_geom = T_joint[self._arm.joint_slot] @ self._arm.T_joint_geom
        T_hand = T_joint[self._hand_slot] @ self._T_joint_hand
        return T_geom, T_hand, T_joint

    def _world_snapshot(self) -> _WorldSnapshot:
        if self._snapshot is None or self.world.version != self._snapshot_version:
            self._snapshot = _WorldSnapshot(self.world, self._box_cache)
            self._snapshot_version = self.world.version
        return self._snapshot

    def _move_attached(self, T_base_hand: np.ndarray) -> None:
        """Held objects follow the hand; the snapshot stays valid (they are not in it)."""
        if not self._attached:
            return
        fresh = self.world.version == self._snapshot_version
        for name, T_hand_obj in self._attached.items():
            self.world.move(name, pin.SE3(T_base_hand @ T_hand_obj))
        if fresh:
            self._snapshot_version = self.world.version

    def _collide(self, snapshot: _WorldSnapshot, geometry, T: np.ndarray, w: int) -> bool:
        self._res.clear()
        return coal.collide(geometry, _coal_transform(T), snapshot.geometries[w], snapshot.transforms[w],
                            self._req, self._res) > 0

    def _bodies(self) -> "_Bodies":
        """What moves with the arm for the collision checks: the arm's geometry and the
        held objects (fixed during one stream: the gripper does not act meanwhile)."""
        arm = self._arm
        names = list(self._attached)
        if not names:
            return _Bodies(arm.geometries, arm.centre, arm.half, arm.half_diag, arm.distal, [], [], np.zeros((0, 4, 4)))
        held = [self.world.objects[n] for n in names]
        boxes = [self._held_box(o) for o in held]
        return _Bodies(
            geometries=arm.geometries + [o.coal_geometry() for o in held],
            centre=np.concatenate([arm.centre, np.array([c for c, _ in boxes])]),
            half=np.concatenate([arm.half, np.array([h for _, h in boxes])]),
            half_diag=np.concatenate([arm.half_diag, np.linalg.norm([h for _, h in boxes], axis=1)]),
            distal=np.concatenate([arm.distal, np.ones((ARM_DOF, len(held)), dtype=bool)], axis=1),
            held_names=names,
            held_geometries=[o.coal_geometry() for o in held],
            T_hand_held=np.array([self._attached[n] for n in names]),
        )

    def _check(self, q: np.ndarray, t_s: float, bodies: "_Bodies",
               held_log: list[HeldContact]) -> tuple[list[Contact], np.ndarray]:
        """Test the arm at ``q`` (and what it holds) against the world; log the held
        objects' contacts.

        Returns the robot's contacts with the world (empty: free) and, for the motion
        bound of the next interval, ``r`` (7,) m: for each arm joint, an upper bound
        of the distance from its axis to any point of what it moves."""
        T_geom, T_hand, T_joint = self._placements(q)
        snapshot = self._world_snapshot()
        arm = self._arm
        G = len(arm.geometries)
        T_all = np.concatenate([T_geom, T_hand @ bodies.T_hand_held]) if bodies.held_names else T_geom
        lo, hi = _obb_to_aabb(T_all, bodies.centre, bodies.half)  # (B, 3) each

        contacts: list[Contact] = []
        for b, w in snapshot.overlapping(lo, hi):
            if not self._collide(snapshot, bodies.geometries[b], T_all[b], w):
                continue
            if b < G:
                contact = Contact(t_s, arm.link_names[b], snapshot.names[w])
                if contact not in contacts:
                    contacts.append(contact)
            else:
                held_log.append(HeldContact(t_s, bodies.held_names[b - G], snapshot.names[w]))

        # Distances from the joint axes: each box's centre plus its half diagonal
        # bounds every point of it.
        axes = T_joint[arm.arm_joint_slot]  # (7, 4, 4): joint i turns about its z axis
        rel = ((lo + hi) / 2.0)[None] - axes[:, None, :3, 3]  # (7, B, 3)
        along = np.einsum("jbk,jk->jb", rel, axes[:, :3, 2])
        off_axis = np.sqrt(np.maximum(np.einsum("jbk,jbk->jb", rel, rel) - along * along, 0.0)) + bodies.half_diag
        radius = np.where(bodies.distal, off_axis, 0.0).max(axis=1)
        return contacts, radius

    def _held_box(self, obj) -> tuple[np.ndarray, np.ndarray]:
        """Centre and half extents (3,) of a held object's box in its own frame (cached)."""
        geometry = obj.coal_geometry()
        cached = self._box_cache.get(obj.name)
        if cached is None or cached[0] is not geometry:
            cached = (geometry, *_local_box(geometry))
            self._box_cache[obj.name] = cached
        return cached[1], cached[2]

    def _follow_stream(self, stream: np.ndarray, t0_s: float) -> _FollowOutcome:
        """:meth:`_follow` with the stop bookkeeping: a stop requested before this
        point is forgotten (the interrupt is cleared), one requested while the stream
        runs is booked on it (``_FollowOutcome.stop_requested_at``)."""
        with self._stop_lock:
            self._interrupt.clear()
            self._stop_requested_at = None
            self._progress = 0
            self._following = True
        try:
            outcome = self._follow(stream, t0_s)
        finally:
            with self._stop_lock:
                self._following = False
        outcome.stop_requested_at = self._stop_requested_at
        return outcome

    def _follow(self, stream: np.ndarray, t0_s: float) -> _FollowOutcome:
        """Move the arm through ``stream`` (n, 7), one sample per control period from
        its first (the arm is there), with the collision checks of the module doc.
        Leaves the arm (and held objects) where it stopped; the clock is the caller's.

        Motion bound between two checks: a point at distance ``r_i`` from joint i's
        axis moves ``r_i |dq_i|`` when joint i turns ``dq_i``; ``r_i`` depends only on
        the joints after i, and changes by no more than the motion itself, so with the
        distances ``r`` measured at the last check, ``sum_i |dq_i| (r_i + b) <= b``
        keeps every point of the arm and of what it holds within ``b`` of where it was
        (``|dq_i|``: the joint's path length, summed over the commands in between).

        Pacing (``real_time_factor`` r): before each step the loop waits until the next
        command is due (``t0_wall + k * 1 ms / r``) and the step covers only the
        commands due by then, so when on time it passes one command per step and sees
        the interrupt before each command. Stop: the interrupt is checked before each
        step; ``_progress`` is published after each step. A stop booked at index p
        leaves the arm at ``min(reached, p + 1)``: a step in flight when stop() came may
        have checked commands beyond p + 1 (unpaced, or paced but behind the clock),
        but those were computed ahead of the controller's time, not passed; they were
        found free, so stopping at p + 1 is stopping on a checked-free path.
        """
        cfg = self.config
        dt = CONTROL_PERIOD_S
        n = len(stream)
        b = cfg.max_motion_per_check_m
        period = max(1, int(round(cfg.collision_check_period_s / dt)))
        travel = np.concatenate([np.zeros((1, ARM_DOF)), np.cumsum(np.abs(np.diff(stream, axis=0)), axis=0)])  # (n, 7)
        held_log: list[HeldContact] = []
        bodies = self._bodies()
        paced = cfg.real_time_factor is not None
        wall_period_s = dt / cfg.real_time_factor if cfg.real_time_factor is not None else 0.0
        t0_wall = time.perf_counter()

        def stop(at: int, contacts: list[Contact], interrupted: bool = False) -> _FollowOutcome:
            self._q = stream[at].copy()
            self._move_attached(self._placements(self._q)[1])
            return _FollowOutcome(at, contacts, interrupted, held_log)

        def halt(reached: int) -> _FollowOutcome:
            """The interrupt was seen with the arm checked up to ``reached``."""
            requested = self._stop_requested_at  # booked before the flag was raised
            at = reached if requested is None else min(reached, requested + 1)
            if at < reached:  # contacts logged ahead of the stop were never reached
                held_log[:] = [c for c in held_log if c.t_s <= t0_s + at * dt]
            return stop(at, [], True)

        contacts, radius = self._check(stream[0], t0_s, bodies, held_log)
        if contacts:
            return stop(0, contacts)
        last = 0
        while last < n - 1:
            if paced:
                # Event.wait returns at once on stop(): the latency is not the wait's.
                self._wait_until(t0_wall + (last + 1) * wall_period_s)
            if self._interrupt.is_set():
                return halt(last)
            end = min(last + period, n - 1)
            if paced:  # only the commands whose time has come (at least the next one)
                end = min(end, max(last + 1, int((time.perf_counter() - t0_wall) / wall_period_s)))
            window = travel[last + 1 : end + 1] - travel[last]  # (<= period, 7)
            fits = np.flatnonzero(window @ (radius + b) <= b)
            # The bound grows with k: the fitting commands are the first ones.
            if len(fits):
                k = last + 1 + int(fits[-1])
                contacts, radius = self._check(stream[k], t0_s + k * dt, bodies, held_log)
                if contacts:
                    return stop(last, contacts)
                last = self._progress = k
                continue
            # One command moves more than b: check at configurations inside the step,
            # each at most b further, measured afresh at every check.
            k = last + 1
            q_at = stream[last]
            while True:
                remaining = stream[k] - q_at
                need = float(np.abs(remaining) @ (radius + b))
                f = min(1.0, b / need) if need > 0.0 else 1.0
                q_at = stream[k].copy() if f >= 1.0 else q_at + f * remaining
                contacts, radius = self._check(q_at, t0_s + k * dt, bodies, held_log)
                if contacts:
                    return stop(last, contacts)
                if f >= 1.0:
                    break
            last = self._progress = k
        # A stop that came during the last step, more than one command before the end,
        # still stops the arm (the last step ran ahead of it).
        requested = self._stop_requested_at
        if self._interrupt.is_set() and requested is not None and requested + 1 < n - 1:
            return halt(n - 1)
        return stop(n - 1, [])

    def _wait_until(self, t_wall_s: float) -> None:
        """Sleep until ``time.perf_counter()`` reaches ``t_wall_s`` or the interrupt is
        raised, whichever comes first (no busy wait)."""
        while True:
            ahead = t_wall_s - time.perf_counter()
            if ahead <= 0.0 or self._interrupt.wait(ahead):
                return

    def _finish(self, kind: str, t0_s: float, q_passed: np.ndarray, outcome: _FollowOutcome,
                completed: bool, fault: RobotFault | None) -> ExecutionResult:
        """Advance the clock over what was executed, log it, and report."""
        executed_s = outcome.at * CONTROL_PERIOD_S
        if kind == "execute":
            self.clock.advance(executed_s)
        # (guide_along's clock advance happens in _record.)
        self.executions.append(ExecutionRecord(
            kind=kind, t_start_s=t0_s, t_end_s=self.clock.now_s, q=q_passed, contacts=outcome.contacts,
            held_contacts=outcome.held_contacts, completed=completed, fault=fault,
            stop_requested_at=outcome.stop_requested_at, stopped_at=outcome.at if outcome.interrupted else None))
        # What the real arm's contact detection reports: a held object pressing on the world.
        felt = min((h.t_s for h in outcome.held_contacts), default=None)
        return ExecutionResult(completed=completed, executed_s=executed_s, q_end=self._q.copy(), fault=fault,
                               contact_at_s=None if felt is None else max(felt - t0_s, 0.0))

    def _record(self, q_passed: np.ndarray) -> None:
        """Guiding: append the passed samples (and the finger width) and let their time pass."""
        if self._recording is not None and len(q_passed):
            self._recording[0].append(np.array(q_passed))
            self._recording[1].append(np.full(len(q_passed), self._finger_width_m))
        self.clock.advance(len(q_passed) * CONTROL_PERIOD_S)

    def _refusal(self, trajectory: JointTrajectory) -> RobotFault | None:
        """Why the robot would not start this stream at all, or None."""
        if self._mode is RobotMode.USER_STOP or self._user_stop_engaged:
            return UserStopError(
                "the user stop is engaged: nothing moves until it is released and recover() is called.",
                kind=FaultKind.USER_STOP.value)
        if self._mode is RobotMode.OFFLINE:
            return CommunicationError("no connection to the robot: call recover() to reconnect.",
                                      kind=FaultKind.COMMUNICATION.value)
        if self._mode is not RobotMode.IDLE:
            return self._not_ready("execute a trajectory")
        err = np.abs(trajectory.q[0] - self._q)
        if err.max() > self.config.start_tolerance_rad:
            j = int(np.argmax(err))
            return ReflexError(
                f"the trajectory starts {err[j]:.4f} rad away from the arm on joint {j + 1} (tolerance "
                f"{self.config.start_tolerance_rad:g} rad); nothing moved. Plan it from the robot's current "
                "state().q.", kind=FaultKind.START_MISMATCH.value)
        return None

    def _not_ready(self, what: str) -> ReflexError:
        hint = " Call recover() first." if self._mode is RobotMode.REFLEX else ""
        if self._mode is RobotMode.GUIDING:
            hint = " Call stop_guiding() first."
        return ReflexError(f"the robot cannot {what} in mode {self._mode.value!r}.{hint}",
                           kind=FaultKind.NOT_READY.value)

    def _interrupted_fault(self) -> RobotFault | None:
        if self._user_stop_engaged:
            self._mode = RobotMode.USER_STOP
            return UserStopError("the user stop was pressed: the arm stopped. Release it and call recover().",
                                 kind=FaultKind.USER_STOP.value)
        if self._mode is RobotMode.MOVING:
            self._mode = RobotMode.IDLE
        return None
