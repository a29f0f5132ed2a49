"""Fault injection for the simulated workstation: off by default, one object per run.

:class:`FaultInjection` is the frozen configuration of a run (what may go wrong, how
often, the seed); :class:`FaultInjector` is its run-time side, shared by the simulated
robot and gripper, which draws from seeded generators and fires one-shot events once.
The camera reads its own fields (``dropped_frame_probability``,
``depth_hole_probability``) and takes its generator from :meth:`FaultInjection.generator`
so that one object configures a whole run and every device draws from its own
reproducible stream (adding a camera fault does not change when the robot faults).

Times ``*_at_s`` are absolute simulated times (:class:`~sim_backend.clock.SimClock`):
the first execution still running at that instant stops there (one that starts
later stops at once), once per run; an execution that something else stopped first
leaves the event armed.
Probabilities ``*_probability`` are per call (per execution, per grasp); the instant
of a probabilistic fault is drawn uniformly over the execution.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from cvfd.errors import ConfigError
from cvfd.hal.types import FaultKind

#: Kinds an injected mid-trajectory reflex may have: the robot's own reflexes.
REFLEX_KINDS = (
    FaultKind.COLLISION,
    FaultKind.JOINT_POSITION_LIMIT,
    FaultKind.JOINT_VELOCITY_LIMIT,
    FaultKind.JOINT_ACCELERATION_DISCONTINUITY,
    FaultKind.JOINT_JERK_DISCONTINUITY,
)


@dataclass(frozen=True)
class FaultInjection:
    """What goes wrong in a simulated run (all off by default).

    Attributes
    ----------
    seed : int
        Seed of every device's generator (:meth:`generator`).
    reflex_at_s : float or None
        Simulated time (s) at which a reflex stops the execution running then (once).
    reflex_probability : float in [0, 1]
        Chance that an execution is stopped by a reflex, at a uniformly drawn instant.
    reflex_kind : FaultKind
        Kind of the injected reflex (one of :data:`REFLEX_KINDS`).
    failed_grasp_probability : float in [0, 1]
        Chance that a grasp finds nothing (an empty tray cell, a pod that slipped).
    failed_grasp_calls : tuple of int
        0-based numbers of the grasp calls that find nothing (``(0,)``: the first).
    comm_loss_at_s : float or None
        Simulated time (s) at which the connection to the robot drops (once).
    comm_loss_probability : float in [0, 1]
        Chance that the connection drops during an execution.
    reconnect_s : float
        Simulated time (s) that :meth:`SimRobot.recover` takes to reconnect.
    dropped_frame_probability : float in [0, 1]
        For the camera: chance that a capture returns no frame.
    depth_hole_probability : float in [0, 1]
        For the camera: chance that a capture has a depth hole at the slot.
    """

    seed: int = 0
    reflex_at_s: float | None = None
    reflex_probability: float = 0.0
    reflex_kind: FaultKind = FaultKind.COLLISION
    failed_grasp_probability: float = 0.0
    failed_grasp_calls: tuple[int, ...] = ()
    comm_loss_at_s: float | None = None
    comm_loss_probability: float = 0.0
    reconnect_s: float = 1.0
    dropped_frame_probability: float = 0.0
    depth_hole_probability: float = 0.0

    def __post_init__(self) -> None:
        for name in (
            "reflex_probability",
            "failed_grasp_probability",
            "comm_loss_probability",
            "dropped_frame_probability",
            "depth_hole_probability",
        ):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ConfigError(f"fault injection: {name} must be in [0, 1], got {p}")
        for name in ("reflex_at_s", "comm_loss_at_s"):
            t = getattr(self, name)
            if t is not None and t < 0.0:
                raise ConfigError(f"fault injection: {name} must be a simulated time >= 0 s, got {t}")
        if self.reconnect_s < 0.0:
            raise ConfigError(f"fault injection: reconnect_s must be >= 0, got {self.reconnect_s}")
        kind = FaultKind(self.reflex_kind)
        if kind not in REFLEX_KINDS:
            raise ConfigError(
                f"fault injection: reflex_kind must be one of {[k.value for k in REFLEX_KINDS]}, got {kind.value!r}"
            )
        object.__setattr__(self, "reflex_kind", kind)
        object.__setattr__(self, "failed_grasp_calls", tuple(int(i) for i in self.failed_grasp_calls))

    @property
    def active(self) -> bool:
        """Whether anything at all is injected."""
        return self != FaultInjection(seed=self.seed, reconnect_s=self.reconnect_s)

    def generator(self, stream: str) -> np.random.Generator:
        """The seeded generator of one device (``"robot"``, ``"gripper"``, ``"camera"``):
        independent streams from one seed (the name's CRC-32 is the second seed word,
        stable across processes unlike ``hash``)."""
        return np.random.default_rng([int(self.seed), zlib.crc32(stream.encode())])


@dataclass(frozen=True)
class InjectedFault:
    """A fault the injector schedules inside an execution: ``after_s`` (s) from its
    start, of ``kind``, with a message for people."""

    after_s: float
    kind: FaultKind
    message: str
    one_shot: str | None = None  # which one-shot event it spends ("reflex", "comm"), if any


class FaultInjector:
    """The run-time side of a :class:`FaultInjection`, shared by robot and gripper."""

    def __init__(self, config: FaultInjection | None = None):
        self.config = config if config is not None else FaultInjection()
        self._rng_robot = self.config.generator("robot")
        self._rng_gripper = self.config.generator("gripper")
        self._reflex_at_fired = False
        self._comm_at_fired = False
        self._grasp_calls = 0

    def execution_fault(self, t_start_s: float, duration_s: float) -> InjectedFault | None:
        """The first injected fault inside an execution from ``t_start_s`` lasting
        ``duration_s`` (s), or None. One-shot faults are spent when returned: the
        caller must stop the execution there."""
        cfg = self.config
        candidates: list[InjectedFault] = []
        t_end_s = t_start_s + duration_s
        if cfg.reflex_at_s is not None and not self._reflex_at_fired and cfg.reflex_at_s <= t_end_s:
            candidates.append(
                InjectedFault(
                    max(0.0, cfg.reflex_at_s - t_start_s),
                    cfg.reflex_kind,
                    f"injected {cfg.reflex_kind.value} reflex at t = {cfg.reflex_at_s:.3f} s",
                    "reflex",
                )
            )
        if cfg.comm_loss_at_s is not None and not self._comm_at_fired and cfg.comm_loss_at_s <= t_end_s:
            candidates.append(
                InjectedFault(
                    max(0.0, cfg.comm_loss_at_s - t_start_s),
                    FaultKind.COMMUNICATION,
                    f"injected loss of communication at t = {cfg.comm_loss_at_s:.3f} s",
                    "comm",
                )
            )
        # Draw only for what is configured: a run without probabilistic faults consumes
        # nothing from the generator.
        if cfg.reflex_probability > 0.0 and self._rng_robot.random() < cfg.reflex_probability:
            candidates.append(
                InjectedFault(
                    float(self._rng_robot.uniform(0.0, duration_s)),
                    cfg.reflex_kind,
                    f"injected {cfg.reflex_kind.value} reflex (p = {cfg.reflex_probability:g} per execution)",
                )
            )
        if cfg.comm_loss_probability > 0.0 and self._rng_robot.random() < cfg.comm_loss_probability:
            candidates.append(
                InjectedFault(
                    float(self._rng_robot.uniform(0.0, duration_s)),
                    FaultKind.COMMUNICATION,
                    f"injected loss of communication (p = {cfg.comm_loss_probability:g} per execution)",
                )
            )
        if not candidates:
            return None
        fault = min(candidates, key=lambda c: c.after_s)
        self._spend(fault, True)
        return fault

    def not_reached(self, fault: InjectedFault) -> None:
        """The execution stopped before ``fault`` (another reflex came first): a
        one-shot event stays armed for the next execution."""
        self._spend(fault, False)

    def _spend(self, fault: InjectedFault, spent: bool) -> None:
        if fault.one_shot == "reflex":
            self._reflex_at_fired = spent
        elif fault.one_shot == "comm":
            self._comm_at_fired = spent

    def grasp_finds_nothing(self) -> bool:
        """Whether this grasp call (counted from 0) is made to find nothing."""
        cfg = self.config
        call = self._grasp_calls
        self._grasp_calls += 1
        if call in cfg.failed_grasp_calls:
            return True
        return cfg.failed_grasp_probability > 0.0 and bool(self._rng_gripper.random() < cfg.failed_grasp_probability)
