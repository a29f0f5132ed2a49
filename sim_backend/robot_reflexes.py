"""What the simulated Panda's refusals and reflexes say: the faults :class:`sim_backend.robot.SimRobot` reports,
with the error kinds (:class:`cvfd.hal.types.FaultKind`) cvfd meets on the real robot and a message saying what to
do. When each one applies, and the robot's mode after it, are the robot's.

Design notes: docs/design/simulated-robot.md
"""

from __future__ import annotations

import numpy as np

from cvfd.errors import CommunicationError, ReflexError, RobotFault, UserStopError
from cvfd.hal.command_stream import StreamViolation
from cvfd.hal.types import CONTROL_PERIOD_S, FaultKind, RobotMode
from sim_backend.faults import InjectedFault
from sim_backend.robot_collision import Contact

# ----------------------------------------------------------------- refusals


def user_stop_refusal() -> UserStopError:
    """A stream refused while the user stop is engaged (or not yet recovered from)."""
    return UserStopError(
        "the user stop is engaged: nothing moves until it is released and recover() is called.",
        kind=FaultKind.USER_STOP.value,
    )


def offline_refusal() -> CommunicationError:
    """A stream refused with no connection to the robot."""
    return CommunicationError(
        "no connection to the robot: call recover() to reconnect.", kind=FaultKind.COMMUNICATION.value
    )


def not_ready(mode: RobotMode, what: str) -> ReflexError:
    """The robot cannot do ``what`` in ``mode`` (``NOT_READY``)."""
    hint = " Call recover() first." if mode is RobotMode.REFLEX else ""
    if mode is RobotMode.GUIDING:
        hint = " Call stop_guiding() first."
    return ReflexError(f"the robot cannot {what} in mode {mode.value!r}.{hint}", kind=FaultKind.NOT_READY.value)


def start_mismatch(q_first: np.ndarray, q_arm: np.ndarray, tolerance_rad: float) -> ReflexError | None:
    """``START_MISMATCH`` if the first command ``q_first`` (7,) rad is further than
    ``tolerance_rad`` from the arm at ``q_arm`` on any joint, else None."""
    err = np.abs(q_first - q_arm)
    if err.max() > tolerance_rad:
        j = int(np.argmax(err))
        return ReflexError(
            f"the trajectory starts {err[j]:.4f} rad away from the arm on joint {j + 1} (tolerance "
            f"{tolerance_rad:g} rad); nothing moved. Plan it from the robot's current "
            "state().q.",
            kind=FaultKind.START_MISMATCH.value,
        )
    return None


# ------------------------------------------------------------------ reflexes


def _violation_text(v: StreamViolation, n_commands: int, rate_hz: float) -> str:
    """What broke, where: the reflex message's middle part."""
    dt = 1.0 / rate_hz
    if v.kind == FaultKind.JOINT_POSITION_LIMIT:
        return (
            f"joint {v.joint + 1} commanded to {v.value:.4f} rad, beyond its limit {v.limit:.4f} rad, "
            f"at command {v.command} (t = {v.command * dt:.3f} s of the trajectory)"
        )
    where = (
        f"at command {v.command} (t = {v.command * dt:.3f} s of the trajectory)"
        if v.command < n_commands
        else "when the stream ends (it does not come to rest)"
    )
    return (
        f"joint {v.joint + 1} {v.quantity} {v.value:.4g} {v.unit} above its limit {v.limit:.4g} {v.unit} "
        f"({v.ratio:.2f} x) {where}"
    )


def limit_fault(v: StreamViolation, n_commands: int, rate_hz: float) -> ReflexError:
    """The position, velocity, acceleration or jerk reflex at the stream's first
    offending command ``v`` (a stream of ``n_commands`` at ``rate_hz``)."""
    what = _violation_text(v, n_commands, rate_hz)
    return ReflexError(
        f"{v.kind.value.replace('_', ' ')} reflex: {what}; the arm stopped at the "
        "last command before it. Nothing beyond was executed: time-scale the path within the robot's "
        "limits (cvfd.planning.timescale) and call recover().",
        kind=v.kind.value,
    )


def collision_fault(contacts: list[Contact], t0_s: float) -> ReflexError:
    """The collision reflex of an execution started at ``t0_s`` (simulated time, s),
    named after its first contact."""
    c = contacts[0]
    others = f" (and {len(contacts) - 1} more contacts)" if len(contacts) > 1 else ""
    return ReflexError(
        f"collision reflex: {c.robot_part} touched {c.world_object!r}{others} at t = {c.t_s:.3f} s, "
        f"{c.t_s - t0_s:.3f} s into the trajectory; the arm stopped there. Call recover() and move it away "
        "from the obstacle; check the object poses the plan used.",
        kind=FaultKind.COLLISION.value,
    )


def guided_collision_fault(contact: Contact) -> ReflexError:
    """A person guided the arm into an obstacle (it stopped there)."""
    return ReflexError(
        f"guided into an obstacle: {contact.robot_part} touched {contact.world_object!r} at t = {contact.t_s:.3f} s",
        kind=FaultKind.COLLISION.value,
    )


def injected_fault(injected: InjectedFault, now_s: float, at: int) -> RobotFault:
    """An injected fault that stopped an execution at command ``at``, the clock still
    at ``now_s`` (s, where the execution started): a lost connection
    (:class:`CommunicationError`) or a reflex."""
    if injected.kind is FaultKind.COMMUNICATION:
        return CommunicationError(
            f"{injected.message}: the robot stopped at t = {now_s + at * CONTROL_PERIOD_S:.3f} s; "
            "call recover() to reconnect.",
            kind=FaultKind.COMMUNICATION.value,
        )
    return ReflexError(
        f"{injected.message} (fault injection); the arm stopped {at * CONTROL_PERIOD_S:.3f} s into the "
        "trajectory. Call recover().",
        kind=injected.kind.value,
    )


def user_stop_pressed() -> UserStopError:
    """The user stop was pressed while the arm moved."""
    return UserStopError(
        "the user stop was pressed: the arm stopped. Release it and call recover().", kind=FaultKind.USER_STOP.value
    )
