"""The Franka Hand through libfranka's ``Gripper`` (panda-python's ``panda_py.libfranka``).

libfranka's gripper commands block until done and return False when they did not
succeed (``move`` blocked, ``grasp`` stopped outside its tolerances); they raise
``RuntimeError`` (libfranka's ``CommandException``: "libfranka gripper: Command
failed!") when the hand refuses the command. Both become
:class:`~cvfd.errors.GripperError`, except a grasp that closed on nothing, which is a
normal ``GraspResult(held=False)``. panda-python releases the GIL for the commands,
not for ``read_once``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from cvfd.errors import GripperError
from cvfd.hal.franka_errors import Disconnected
from cvfd.hal.types import GraspResult

#: Franka Hand: largest opening (m), speed (m/s) and grasp force (N: 70 continuous, 140 peak).
HAND_MAX_WIDTH_M = 0.08
HAND_MAX_SPEED_M_S = 0.1
HAND_MAX_FORCE_N = 140.0
#: A homed hand measures its own opening, a little above the nominal 80 mm (m).
HOMED_WIDTH_SLACK_M = 0.005
#: A finger motion asked for while the arm moves starts at most this long after (s):
#: longer than any arm stream that ends at a grasp.
MAX_DELAY_S = 30.0


class FrankaGripper:
    """The Franka Hand as a :class:`cvfd.hal.protocols.Gripper`, over libfranka's
    ``Gripper`` (blocking commands that return False when they did not succeed)."""

    def __init__(self, hand):
        self._hand = hand
        self._max_width_m = self._read_max_width()

    def close(self) -> None:
        """Disconnect from the hand (libfranka lets go of its connection with the last reference); later
        calls raise :class:`~cvfd.errors.GripperError`."""
        self._hand = Disconnected("the Franka Hand")

    def _state(self):
        try:
            return self._hand.read_once()
        except RuntimeError as e:
            raise GripperError(
                f"cannot read the Franka Hand: {e}. Check that it is mounted and enabled in Desk."
            ) from e

    def _read_max_width(self) -> float:
        # max_width is known only after a homing; until then assume the hand's spec.
        w = float(self._state().max_width)
        return w if 0.0 < w <= HAND_MAX_WIDTH_M + HOMED_WIDTH_SLACK_M else HAND_MAX_WIDTH_M

    @property
    def max_width_m(self) -> float:
        return self._max_width_m

    def width(self) -> float:
        return float(self._state().width)

    def _check(self, width_m: float, speed_m_s: float) -> None:
        if not 0.0 <= width_m <= self._max_width_m:
            raise GripperError(f"width {width_m} m is outside the hand's 0 to {self._max_width_m:g} m")
        if not 0.0 < speed_m_s <= HAND_MAX_SPEED_M_S:
            raise GripperError(f"speed {speed_m_s} m/s is outside the hand's (0, {HAND_MAX_SPEED_M_S:g}] m/s")

    def _command(self, what: str, call):
        try:
            return bool(call())
        except RuntimeError as e:
            raise GripperError(
                f"the Franka Hand failed to {what}: {e}. Check for an obstacle between the fingers; "
                "run homing() if the hand lost its calibration."
            ) from e

    def move(self, width_m: float, speed_m_s: float = 0.1) -> None:
        self._check(width_m, speed_m_s)
        if not self._command(f"move to {width_m:.4f} m", lambda: self._hand.move(width_m, speed_m_s)):
            raise GripperError(
                f"the Franka Hand did not reach {width_m:.4f} m (at {self.width():.4f} m): something "
                "blocks the fingers; clear it and try again."
            )

    def open_while_moving(self, width_m: float, speed_m_s: float = 0.1) -> Callable[[], None]:
        """:meth:`move` to ``width_m`` on a thread of its own (libfranka's hand is a
        connection of its own, apart from the arm's); the returned call joins it and
        raises what :meth:`move` raised."""
        self._check(width_m, speed_m_s)
        return self._on_own_thread(lambda: self.move(width_m, speed_m_s), "cvfd-hand-open")

    def close_while_moving(self, width_m: float, speed_m_s: float = 0.05, after_s: float = 0.0) -> Callable[[], None]:
        """:meth:`move` to ``width_m`` on a thread of its own, ``after_s`` (s) from now;
        the returned call joins it and raises what :meth:`move` raised."""
        self._check(width_m, speed_m_s)
        if not 0.0 <= after_s <= MAX_DELAY_S:
            raise GripperError(f"a finger motion may start 0..{MAX_DELAY_S:g} s from now, got {after_s!r} s")

        def close() -> None:
            time.sleep(after_s)
            self.move(width_m, speed_m_s)

        return self._on_own_thread(close, "cvfd-hand-close")

    @staticmethod
    def _on_own_thread(motion: Callable[[], None], name: str) -> Callable[[], None]:
        """Run ``motion`` on a thread; return the call that joins it and raises what it raised."""
        errors: list[BaseException] = []

        def run() -> None:
            try:
                motion()
            except BaseException as e:  # noqa: BLE001 - handed to the caller's wait
                errors.append(e)

        thread = threading.Thread(target=run, name=name, daemon=True)
        thread.start()

        def wait() -> None:
            thread.join()
            if errors:
                raise errors[0]

        return wait

    def grasp(
        self,
        width_m: float,
        speed_m_s: float = 0.05,
        force_n: float = 20.0,
        epsilon_inner_m: float = 0.005,
        epsilon_outer_m: float = 0.005,
    ) -> GraspResult:
        """Close on an object ``width_m`` wide with ``force_n``; ``held`` when libfranka
        reports success (fingers stopped within ``[width - epsilon_inner, width +
        epsilon_outer]``) and the hand still reports an object (``is_grasped``)."""
        self._check(width_m, speed_m_s)
        if not 0.0 < force_n <= HAND_MAX_FORCE_N:
            raise GripperError(f"grasp force {force_n} N is outside the hand's (0, {HAND_MAX_FORCE_N:g}] N")
        if epsilon_inner_m < 0.0 or epsilon_outer_m < 0.0:
            raise GripperError("grasp tolerances epsilon_inner_m and epsilon_outer_m must be >= 0")
        ok = self._command(
            f"grasp at {width_m:.4f} m",
            lambda: self._hand.grasp(width_m, speed_m_s, force_n, epsilon_inner_m, epsilon_outer_m),
        )
        s = self._state()
        return GraspResult(held=ok and bool(s.is_grasped), width_m=float(s.width))

    def homing(self) -> None:
        if not self._command("home", self._hand.homing):
            raise GripperError("the Franka Hand's homing did not finish: clear the fingers' way and try again.")
        self._max_width_m = self._read_max_width()
