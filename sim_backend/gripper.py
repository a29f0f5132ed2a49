"""The simulated Franka Hand: 0-80 mm, grasps what lies between its fingers.

:class:`SimGripper` implements :class:`cvfd.hal.protocols.Gripper` on the robot's
simulated clock. The fingers are coupled (they move symmetrically about the hand's
y = 0 plane); the closing axis is the hand's y axis.

A grasp closes the fingers until they touch an object lying BETWEEN them, or until
fully closed. "Between" is a geometric test in the ``panda_hand`` frame on the world's
objects of graspable kinds (``pod``, ``stem`` by default): the object's mesh is clipped
to the finger pads' region (the URDF's rubber-tip boxes: x within +-8.75 mm, z from
94.4 to 112.9 mm; the robot's :class:`~sim_backend.hand.FingerGeometry` may make them
longer or shorter), and the clipped part's extent along y, ``[y_lo, y_hi]``, must lie
within the current opening (an object straddling a finger is not between them: the
finger is inside it). The fingers stop at ``y_hi - y_lo`` of all such objects together
and, being coupled, centre them on the closing axis (the objects slide by
``-(y_lo + y_hi) / 2`` along y). ``held`` is libfranka's test: the stopped width within
``[width - epsilon_inner, width + epsilon_outer]``; a held object is attached to the
hand (``attached_to = "hand"``, its ``T_hand_obj`` stored on the robot) and moves with
it. Opening (a ``move`` to a wider width, or homing) releases: the object is detached
where it is, and the release listeners are told (the cell's physics,
:mod:`sim_backend.physics`, then seats it, rests it on a slot's rim or lets it fall).

The force is checked against the hand's range but not modelled (the object does not
deform); a pod slipping along the fingers at the grasp, or falling out of them during a
carry (:meth:`SimGripper.lose`), are the cell's conditions (:mod:`sim_backend.conditions`,
off by default). Time: a finger motion takes ``|change of width| / speed`` of simulated
time, recorded at 1 kHz by the robot while it is in guiding mode (the gripper width of
a demonstration). Collisions are not checked while the fingers move.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import pinocchio as pin
import trimesh

from cvfd.errors import GripperError
from cvfd.hal.types import GraspResult
from sim_backend.faults import FaultInjector
from sim_backend.hand import FingerGeometry
from sim_backend.robot import MAX_FINGER_WIDTH_M, SimRobot
from sim_backend.world import WorldObject

#: Kinds of world objects the fingers can close on.
GRASPABLE_KINDS = ("pod", "stem")
#: Franka Hand speed (m/s) and force (N) ranges (70 N continuous, 140 N peak).
MAX_SPEED_M_S = 0.1
MAX_FORCE_N = 140.0


def _pad_planes(fingers: FingerGeometry) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """The four planes bounding the pad region (normal, point), hand frame: the tips'
    inner faces, whose extent ``fingers`` gives (the URDF's rubber tips by default)."""
    hx, (z_min, z_max) = fingers.pad_half_x_m, fingers.pad_z_range_m
    return tuple(
        (np.array(n, dtype=float), np.array(o, dtype=float))
        for n, o in (
            ((1.0, 0.0, 0.0), (-hx, 0.0, 0.0)),
            ((-1.0, 0.0, 0.0), (hx, 0.0, 0.0)),
            ((0.0, 0.0, 1.0), (0.0, 0.0, z_min)),
            ((0.0, 0.0, -1.0), (0.0, 0.0, z_max)),
        )
    )


#: Slack (m) when deciding that an object lies within the opening (float rounding).
_BETWEEN_SLACK_M = 1e-6


class SimGripper:
    """The Franka Hand on a :class:`SimRobot` (implements the Gripper protocol).

    Parameters
    ----------
    robot : SimRobot
        The arm it is mounted on (its world, clock and fault injector are used).
    graspable_kinds : sequence of str
        Kinds of world objects the fingers can close on.
    width_m : float
        Initial opening (m), fully open by default.
    faults : FaultInjector, optional
        Defaults to the robot's (one injector per run).
    """

    def __init__(
        self,
        robot: SimRobot,
        graspable_kinds: Sequence[str] = GRASPABLE_KINDS,
        width_m: float = MAX_FINGER_WIDTH_M,
        faults: FaultInjector | None = None,
    ):
        self.robot = robot
        #: Called with the names of the objects just grasped / just let go (the
        #: workcell's physics listens: a plant moves with its stem, a pod settles).
        self.grasp_listeners: list = []
        self.release_listeners: list = []
        self.graspable_kinds = tuple(graspable_kinds)
        self.faults = faults if faults is not None else robot.faults
        self._check_width(width_m)
        self._width_m = float(width_m)
        self._held: tuple[str, ...] = ()
        self._fingers = robot.config.fingers
        self._pad_planes = _pad_planes(self._fingers)
        robot.mount_gripper()
        robot.set_finger_width(self._width_m)

    # ------------------------------------------------------------------ protocol

    @property
    def max_width_m(self) -> float:
        return MAX_FINGER_WIDTH_M

    def width(self) -> float:
        """Current opening (m)."""
        return self._width_m

    def move(self, width_m: float, speed_m_s: float = 0.1) -> None:
        """Open or close to ``width_m`` without force control. Opening releases what is
        held; closing onto an object stops at it and raises :class:`GripperError`."""
        self._check_width(width_m)
        self._check_speed(speed_m_s)
        w0 = self._width_m
        if width_m > w0:
            self._release()
            self._run_fingers(w0, width_m, speed_m_s)
            return
        self._close_to(w0, width_m, speed_m_s)

    def _close_to(self, w0: float, width_m: float, speed_m_s: float, timed: bool = True) -> None:
        """Close from ``w0`` to ``width_m`` at the arm's pose now, stopping at what lies
        between the fingers (raises GripperError there); ``timed`` False: their time has
        passed already."""
        objects = [o for o in self._between(w0) if o[0].name not in self._held]
        held_extent = self._held_width()
        stop = max([width_m, held_extent] + [hi - lo for _, lo, hi in objects])
        if timed:
            self._run_fingers(w0, stop, speed_m_s)
        else:
            self._width_m = float(stop)
            self.robot.set_finger_width(self._width_m)
        if stop > width_m + _BETWEEN_SLACK_M:
            what = ", ".join(repr(o[0].name) for o in objects) or ", ".join(repr(n) for n in self._held)
            raise GripperError(
                f"the fingers stopped at {stop * 1e3:.1f} mm on {what} before reaching {width_m * 1e3:.1f} mm; "
                "use grasp() to hold an object."
            )

    def open_while_moving(self, width_m: float, speed_m_s: float = 0.1) -> Callable[[], None]:
        """Open to ``width_m`` while the arm moves on: what is held is let go now and the
        fingers are at ``width_m`` at once for the collision checks (the wider end of their
        way); their time passes with the robot's clock from now on, arm streams included,
        and the returned call lets the part of it not passed yet pass with the arm still.
        Closing is :meth:`move`'s (it may meet an object): refused here."""
        self._check_width(width_m)
        self._check_speed(speed_m_s)
        w0 = self._width_m
        if width_m < w0:
            raise GripperError(
                f"open_while_moving opens: {width_m * 1e3:.1f} mm is narrower than the hand ({w0 * 1e3:.1f} mm)"
            )
        self._release()
        self._width_m = float(width_m)
        self.robot.set_finger_width(self._width_m)
        return self.robot.time_from_now(abs(width_m - w0) / speed_m_s, self._width_m)

    def close_while_moving(self, width_m: float, speed_m_s: float = 0.05, after_s: float = 0.0) -> Callable[[], None]:
        """Close to ``width_m`` while the arm runs its next stream, starting ``after_s``
        into it: the fingers stay at their wider width for the collision checks until the
        returned call, which closes them at the arm's pose then (stopping at what lies
        between them, as :meth:`move` does) and lets the part of their time not passed
        yet pass with the arm still. Opening is :meth:`open_while_moving`'s: refused here."""
        self._check_width(width_m)
        self._check_speed(speed_m_s)
        if after_s < 0.0:
            raise GripperError(f"a finger motion cannot start before now: after_s = {after_s!r} s")
        w0 = self._width_m
        if width_m > w0:
            raise GripperError(
                f"close_while_moving closes: {width_m * 1e3:.1f} mm is wider than the hand ({w0 * 1e3:.1f} mm)"
            )
        fingers_done = self.robot.time_from_now(after_s + (w0 - width_m) / speed_m_s, width_m)

        def wait() -> None:
            fingers_done()
            self._close_to(w0, width_m, speed_m_s, timed=False)

        return wait

    def grasp(
        self,
        width_m: float,
        speed_m_s: float = 0.05,
        force_n: float = 20.0,
        epsilon_inner_m: float = 0.005,
        epsilon_outer_m: float = 0.005,
    ) -> GraspResult:
        """Close until the fingers touch what lies between them (module doc)."""
        self._check_width(width_m)
        self._check_speed(speed_m_s)
        if not 0.0 < force_n <= MAX_FORCE_N:
            raise GripperError(f"grasp force must be in (0, {MAX_FORCE_N:g}] N, got {force_n}")
        if epsilon_inner_m < 0.0 or epsilon_outer_m < 0.0:
            raise GripperError("grasp tolerances epsilon_inner_m and epsilon_outer_m must be >= 0")
        w0 = self._width_m
        found = [] if self.faults.grasp_finds_nothing() else self._between(w0)
        if found:
            lo = min(f[1] for f in found)
            hi = max(f[2] for f in found)
            stop = hi - lo
        else:
            lo = hi = stop = 0.0
        self._run_fingers(w0, stop, speed_m_s)
        held = width_m - epsilon_inner_m <= stop <= width_m + epsilon_outer_m
        for name in self._held:  # re-grasped (or dropped, if not held now): attach afresh
            self.robot.detach(name)
        self._held = ()
        if held and found:
            self._attach(found, centre_y_m=(lo + hi) / 2.0)
        return GraspResult(held=bool(held), width_m=float(stop))

    def homing(self) -> None:
        """Calibrate: the fingers close and open fully (releasing what is held)."""
        self._release()
        w0 = self._width_m
        self.robot.pass_time(w0 / MAX_SPEED_M_S, w0, 0.0)
        self._run_fingers(0.0, MAX_FINGER_WIDTH_M, MAX_SPEED_M_S)

    # ------------------------------------------------------------------ sim-only

    def held_object(self) -> str | None:
        """Name of the object held (the widest, if several are pinched), or None."""
        return self._held[0] if self._held else None

    def held_objects(self) -> tuple[str, ...]:
        """Every object held, widest first."""
        return self._held

    def lose(self, name: str, T_base_obj: pin.SE3) -> None:
        """Sim-only (a fault of the cell): held object ``name`` slips out of the fingers
        at ``T_base_obj`` (where it was when it slipped). It is let go there (the release
        listeners settle it: it falls), and if nothing else is held the fingers close
        fully, as the Franka Hand does when the object it squeezes is gone: ``width()``
        reads 0 from then on. No simulated time passes (the arm's execution goes on)."""
        if name not in self._held:
            raise GripperError(f"the gripper does not hold {name!r}; it holds {list(self._held)}")
        self.robot.detach(name)
        self.robot.world.move(name, T_base_obj)
        self._held = tuple(n for n in self._held if n != name)
        if not self._held:
            self._width_m = 0.0
            self.robot.set_finger_width(0.0)
        for listener in self.release_listeners:
            listener((name,))

    # ------------------------------------------------------------------ internals

    def _check_width(self, width_m: float) -> None:
        if not 0.0 <= width_m <= MAX_FINGER_WIDTH_M:
            raise GripperError(
                f"gripper width must be in [0, {MAX_FINGER_WIDTH_M * 1e3:g}] mm, got {width_m * 1e3:.1f} mm"
            )

    def _check_speed(self, speed_m_s: float) -> None:
        if not 0.0 < speed_m_s <= MAX_SPEED_M_S:
            raise GripperError(f"gripper speed must be in (0, {MAX_SPEED_M_S:g}] m/s, got {speed_m_s}")

    def _run_fingers(self, w_from_m: float, w_to_m: float, speed_m_s: float) -> None:
        self.robot.pass_time(abs(w_to_m - w_from_m) / speed_m_s, w_from_m, w_to_m)
        self._width_m = float(w_to_m)
        self.robot.set_finger_width(self._width_m)

    def _release(self) -> None:
        released = self._held
        for name in released:
            self.robot.detach(name)
        self._held = ()
        for listener in self.release_listeners:
            listener(released)

    def _held_width(self) -> float:
        """Width (m) the held objects keep the fingers apart (0 if none)."""
        if not self._held:
            return 0.0
        objs = {o[0].name: o for o in self._between(self._width_m + 2 * _BETWEEN_SLACK_M)}
        ranges = [objs[n][1:] for n in self._held if n in objs]
        return max(r[1] for r in ranges) - min(r[0] for r in ranges) if ranges else 0.0

    def _between(self, opening_m: float) -> list[tuple[WorldObject, float, float]]:
        """Graspable objects lying between the fingers at ``opening_m``, each with its
        extent ``(y_lo, y_hi)`` (m) along the closing axis within the pad region."""
        T_hand_base = self.robot.T_base_hand().inverse().homogeneous
        out = []
        for obj in self.robot.world.objects.values():
            if obj.kind not in self.graspable_kinds:
                continue
            extent = _extent_in_pads(
                obj, T_hand_base @ obj.T_base_obj.homogeneous, opening_m, self._fingers, self._pad_planes
            )
            if extent is not None:
                out.append((obj, *extent))
        return out

    def _attach(self, found: list[tuple[WorldObject, float, float]], centre_y_m: float) -> None:
        """Attach the pinched objects, centred on the closing axis by the fingers."""
        T_base_hand = self.robot.T_base_hand()
        shift = pin.SE3(np.eye(3), np.array([0.0, -centre_y_m, 0.0]))  # in the hand frame
        found = sorted(found, key=lambda f: f[2] - f[1], reverse=True)
        for obj, _, _ in found:
            T_hand_obj = shift * T_base_hand.inverse() * obj.T_base_obj
            self.robot.attach(obj.name, T_hand_obj)
        self._held = tuple(f[0].name for f in found)
        for listener in self.grasp_listeners:
            listener(self._held)


def _extent_in_pads(
    obj: WorldObject, T_hand_obj: np.ndarray, opening_m: float, fingers: FingerGeometry, pad_planes
) -> tuple[float, float] | None:
    """``(y_lo, y_hi)`` (m, hand frame) of the part of ``obj``'s mesh inside the finger
    pad region of ``fingers`` (bounded by ``pad_planes``), if it lies within the opening
    ``opening_m``; None if no part of it is there, or it reaches past a finger (the
    finger would be inside it)."""
    V = np.asarray(obj.mesh.vertices) @ T_hand_obj[:3, :3].T + T_hand_obj[:3, 3]
    lo, hi = V.min(axis=0), V.max(axis=0)
    reach_y = opening_m / 2.0 + fingers.pad_thickness_m
    hx, (z_min, z_max) = fingers.pad_half_x_m, fingers.pad_z_range_m
    if hi[0] < -hx or lo[0] > hx or hi[2] < z_min or lo[2] > z_max or hi[1] < -reach_y or lo[1] > reach_y:
        return None
    # Clip the surface to x >= -hx, x <= hx, z >= z_min, z <= z_max (each plane keeps
    # the side its normal points to); the clipped triangles' vertices bound the part
    # of the object that the pads can touch.
    faces = np.asarray(obj.mesh.faces)
    for normal, origin in pad_planes:
        if len(faces) == 0:
            return None
        V, faces = trimesh.intersections.slice_faces_plane(V, faces, normal, origin)[:2]
    if len(faces) == 0:
        return None
    y = V[np.asarray(faces).ravel(), 1]
    y_lo, y_hi = float(y.min()), float(y.max())
    half = opening_m / 2.0 + _BETWEEN_SLACK_M
    if y_lo < -half or y_hi > half:
        return None
    return y_lo, y_hi
