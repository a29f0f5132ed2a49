"""The simulated farmer: kinesthetic demonstrations of transplanting and harvesting.

A person guiding the Panda by hand moves in smooth strokes at a human pace, curves
through free space, slows down and pauses at the pod and at the slot, and trembles a
little. The farmer here does the same, in joint space, at the robot's recording rate:

- strokes between task waypoints, each with a minimum-jerk time law; free-space strokes
  bulge upwards through a via point (people do not move on straight screws);
- pauses at the waypoints, longer where the gripper closes or opens;
- tremble: band-limited noise on the joints (about a millimetre at the TCP);
- the gripper width signal: open, closing on the pod (or stem), opening at release.

The workcell geometry is a :class:`Layout`: a panel plane facing the robot whose slot
axes point into the tube, tilted down by ``slot_angle_rad``; a sapling tray with pods; a
collection tray. Object frames: ``pod`` at the top of the pod, z up; ``slot`` at the
centre of the slot's mouth, z along the slot axis into the tube; ``tray`` at the centre
of the collection tray's opening, z up.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin
from scipy.interpolate import CubicSpline

from cvfd.cell.layout import CellLayout
from cvfd.hal.types import CONTROL_PERIOD_S, GuidingRecording
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.planning.sclerp_rmrc import RmrcConfig, ScrewFollower
from cvfd.skill.demonstration import Demonstration, TaskInstance, TaskKind
from sim_backend.hand import FingerGeometry

_CELL = CellLayout()  # where cvfd's [cell] defaults and the simulated cell put the trays


def _rot_x(a: float) -> np.ndarray:
    return pin.utils.rotate("x", a)


def _translate(x: float, y: float, z: float) -> pin.SE3:
    return pin.SE3(np.eye(3), np.array([x, y, z]))


@dataclass(frozen=True)
class Layout:
    """Geometry of the simulated workcell (m, rad), robot base frame (x forward, z up)."""

    panel_x_m: float = 0.55
    slot_angle_rad: float = np.radians(45.0)
    pod_tray_position_m: tuple[float, float, float] = _CELL.sapling_tray_position_m
    collection_tray_position_m: tuple[float, float, float] = _CELL.collection_tray_position_m
    open_width_m: float = 0.08
    pod_width_m: float = _CELL.pod_width_m
    stem_width_m: float = 0.008
    approach_height_m: float = 0.10
    pre_insertion_m: float = 0.08
    #: TCP along the slot axis at insertion and at the harvest grip (m; negative =
    #: outside the mouth). The Franka fingertips reach 9.5 mm past the TCP and span
    #: 45 mm around a 15 mm pod, wider than any bore: they must stay out of the collar.
    insertion_depth_m: float = -0.013
    stem_grip_depth_m: float = -0.013
    #: The TCP sits this far below the pod's top when holding it (the pads cover the
    #: top 17 mm; the rest of the pod hangs beyond the fingertips into the bore).
    pod_grip_below_top_m: float = 0.008

    def for_fingers(self, fingers: FingerGeometry) -> "Layout":
        """The grips with fingertips ``fingers.extra_length_m`` longer: the farmer keeps
        the tips where they were (the pads on the pod's top, the tips out of the
        collar), so the hand, and its TCP, stays that much further back. With shorter
        tips the hand stays where it was (lower, the finger's base would touch the
        neighbouring pods in the tray): the pads hold less of the pod. With thicker
        tips the farmer opens the hand that much less, so that the tips' outer faces
        pass between the tray's pods where the standard ones do."""
        dl = max(fingers.extra_length_m, 0.0)
        dt = max(fingers.extra_thickness_m, 0.0)
        return replace(
            self,
            open_width_m=self.open_width_m - 2.0 * dt,
            insertion_depth_m=self.insertion_depth_m - dl,
            stem_grip_depth_m=self.stem_grip_depth_m - dl,
            pod_grip_below_top_m=self.pod_grip_below_top_m - dl,
        )

    def slot_pose(self, y_m: float, z_m: float, yaw_rad: float = 0.0) -> pin.SE3:
        """``T_base_slot`` of a slot of the panel at lateral ``y_m`` and height ``z_m``."""
        a = self.slot_angle_rad
        z_axis = np.array([np.cos(a), 0.0, -np.sin(a)])  # into the tube, away from the robot
        x_axis = np.array([0.0, 1.0, 0.0])
        R = np.column_stack([x_axis, np.cross(z_axis, x_axis), z_axis])
        yaw = pin.utils.rotate("z", yaw_rad)
        return pin.SE3(yaw @ R, np.array([self.panel_x_m, y_m, z_m]))

    def pod_pose(self, dx_m: float = 0.0, dy_m: float = 0.0) -> pin.SE3:
        """``T_base_pod`` of a pod in the sapling tray, offset in the tray's grid."""
        x, y, z = self.pod_tray_position_m
        return pin.SE3(np.eye(3), np.array([x + dx_m, y + dy_m, z]))

    def tray_pose(self) -> pin.SE3:
        return pin.SE3(np.eye(3), np.array(self.collection_tray_position_m))

    # TCP poses relative to the objects -------------------------------------------------
    def T_pod_tcp_grasp(self) -> pin.SE3:
        # Hand pointing down onto the pod, TCP a little below its top.
        return pin.SE3(_rot_x(np.pi), np.array([0.0, 0.0, -self.pod_grip_below_top_m]))

    def T_slot_tcp(self, along_axis_m: float) -> pin.SE3:
        # Hand approach axis along the slot axis (positive = inside the tube), fingers
        # closing horizontally (hand y along the slot's x = the panel's width): the hand's
        # 20 cm long body then lies along the row of tubes, not across the slots above
        # and below, which are only 8 cm apart.
        return pin.SE3(pin.utils.rotate("z", np.pi / 2), np.array([0.0, 0.0, along_axis_m]))


@dataclass(frozen=True)
class FarmerStyle:
    """How the farmer moves: speeds (m/s, rad/s), pauses (s), tremble (rad), rate (Hz)."""

    speed_m_s: float = 0.15
    angular_speed_rad_s: float = 0.8
    pause_s: float = 0.4
    gripper_pause_s: float = 1.0
    gripper_motion_s: float = 0.6
    tremble_rad: float = 0.0012
    tremble_hz: float = 4.0
    bulge_m: float = 0.06
    rate_hz: float = 100.0


#: Sines summed per joint for the tremor, and the fade at each stroke's ends (s).
TREMOR_COMPONENTS = 3
TREMOR_FADE_S = 0.3
#: Fastest finger speed of the Franka Hand (m/s).
FINGER_MAX_SPEED_M_S = 0.1


@dataclass(frozen=True)
class Stroke:
    """One stroke of the farmer's hand: ``kind`` "free" (curved, through a raised via
    point) or "straight" (one screw); to TCP pose ``T_to``; then optionally the gripper:
    ``("close", width_m)`` or ``("open", width_m)``."""

    kind: str
    T_to: pin.SE3
    gripper: tuple[str, float] | None = None


def _minimum_jerk(u: np.ndarray) -> np.ndarray:
    return 10 * u**3 - 15 * u**4 + 6 * u**5


class Farmer:
    """Gives demonstrations on the kinematic Panda model."""

    def __init__(
        self,
        model: PandaModel | None = None,
        layout: Layout = Layout(),
        style: FarmerStyle = FarmerStyle(),
        seed: int = 0,
    ):
        self.model = model or PandaModel()
        self.layout = layout
        self.style = style
        self.rng = np.random.default_rng(seed)
        self._follower = ScrewFollower(self.model, RmrcConfig(max_step_m=0.005, max_step_rad=0.02))

    # ---------------------------------------------------------------------------------
    def transplant_strokes(self, T_base_pod: pin.SE3, T_base_slot: pin.SE3) -> list[Stroke]:
        """Pick the pod, carry it, align with the slot axis, insert, let go, retract."""
        L = self.layout
        above_pod = T_base_pod * _translate(0, 0, L.approach_height_m) * L.T_pod_tcp_grasp()
        grasp = T_base_pod * L.T_pod_tcp_grasp()
        pre = T_base_slot * L.T_slot_tcp(-L.pre_insertion_m)
        inserted = T_base_slot * L.T_slot_tcp(L.insertion_depth_m)
        return [
            Stroke("free", above_pod),
            Stroke("straight", grasp, ("close", L.pod_width_m)),
            Stroke("straight", above_pod),
            Stroke("free", pre),
            Stroke("straight", inserted, ("open", L.open_width_m)),
            Stroke("straight", pre),
        ]

    def harvest_strokes(self, T_base_slot: pin.SE3, T_base_tray: pin.SE3) -> list[Stroke]:
        """Reach the stem at the slot, grip it, pull out along the axis, drop in the tray."""
        L = self.layout
        pre = T_base_slot * L.T_slot_tcp(-L.pre_insertion_m)
        at_stem = T_base_slot * L.T_slot_tcp(L.stem_grip_depth_m)
        above_tray = T_base_tray * _translate(0, 0, L.approach_height_m) * L.T_pod_tcp_grasp()
        return [
            Stroke("free", pre),
            Stroke("straight", at_stem, ("close", L.stem_width_m)),
            Stroke("straight", pre),
            Stroke("free", above_tray, ("open", L.open_width_m)),
        ]

    def transplant(self, T_base_pod: pin.SE3, T_base_slot: pin.SE3, q_start: np.ndarray = Q_READY) -> Demonstration:
        """A kinematic transplant demonstration at the farmer's rate (no world, no HAL)."""
        task = TaskInstance({"pod": T_base_pod, "slot": T_base_slot})
        return self._kinematic(q_start, self.transplant_strokes(T_base_pod, T_base_slot), task, TaskKind.TRANSPLANT)

    def harvest(self, T_base_slot: pin.SE3, T_base_tray: pin.SE3, q_start: np.ndarray = Q_READY) -> Demonstration:
        """A kinematic harvest demonstration (no world, no HAL)."""
        task = TaskInstance({"slot": T_base_slot, "tray": T_base_tray})
        return self._kinematic(q_start, self.harvest_strokes(T_base_slot, T_base_tray), task, TaskKind.HARVEST)

    def guide(self, robot, gripper, strokes: list[Stroke]) -> GuidingRecording:
        """Teach mode through the HAL: the farmer switches the (simulated) robot into
        guiding, pulls the arm through the strokes at 1 kHz, presses the hand's buttons
        to close and open the fingers, and switches guiding off; the robot's own
        recording is returned, exactly as a real teach session records it."""
        robot.start_guiding()
        try:
            self.move_arm(robot, gripper, strokes)
        finally:
            recording = robot.stop_guiding()
        return recording

    def move_arm(self, robot, gripper, strokes: list[Stroke]) -> None:
        """The farmer's hands on a robot already in guiding mode (whoever switched it
        on records the stream): pull the arm through the strokes, press the hand's
        buttons. Raises RuntimeError if the robot stops the farmer (e.g. an e-stop)."""
        for step in self._script(robot.state().q, strokes, 1.0 / CONTROL_PERIOD_S):
            if step[0] == "arm":
                result = robot.guide_along(step[1])
                if not result.completed:
                    raise RuntimeError(f"the simulated farmer was stopped: {result.fault}")
            elif step[0] == "rest":
                robot.hold(step[1])
            elif step[1] == "close":
                gripper.grasp(step[2], speed_m_s=self._finger_speed_m_s())
            else:
                gripper.move(step[2], speed_m_s=self._finger_speed_m_s())

    # ---------------------------------------------------------------------------------
    def _stroke_joints(self, q: np.ndarray, T_from: pin.SE3, T_to: pin.SE3, kind: str) -> np.ndarray:
        """Joint samples (M, 7) of one stroke, geometric (no timing yet)."""
        if kind == "straight":
            return self._follower.follow(q, T_from, T_to).q
        mid = pin.SE3.Interpolate(T_from, T_to, 0.5)
        via = pin.SE3(mid.rotation, mid.translation + np.array([0.0, 0.0, self.style.bulge_m]))
        first = self._follower.follow(q, T_from, via).q
        second = self._follower.follow(first[-1], via, T_to).q
        return np.vstack([first, second[1:]])

    def _timed(self, q_path: np.ndarray, T_from: pin.SE3, T_to: pin.SE3, dt: float) -> np.ndarray:
        """Joint samples (n, 7) at period ``dt`` along ``q_path`` with a minimum-jerk time
        law at a human pace (peak speed = 1.875 x mean for minimum jerk)."""
        st = self.style
        d = float(np.linalg.norm(T_to.translation - T_from.translation))
        a = float(np.linalg.norm(pin.log3(T_from.rotation.T @ T_to.rotation)))
        speed = self.rng.uniform(0.8, 1.2)
        duration = max(d / (st.speed_m_s * speed), a / (st.angular_speed_rad_s * speed), 0.3) * 1.875
        n = max(2, int(round(duration / dt)))
        u = _minimum_jerk(np.linspace(0.0, 1.0, n))
        if len(q_path) < 3:
            return q_path[0] + np.outer(u, q_path[-1] - q_path[0])
        # A C2 curve through the waypoints: a hand moves smoothly, a polyline would put
        # jerk spikes at its corners.
        return CubicSpline(np.linspace(0.0, 1.0, len(q_path)), q_path, axis=0)(u)

    def _tremble(self, n: int, dt: float) -> np.ndarray:
        """Physiological tremor (n, 7), rad: a few sines per joint around ``tremble_hz``
        with random phases, faded in and out over each stroke so that the stream stays
        smooth where strokes meet (a hand does not jump: its acceleration and jerk stay
        far below the robot's limits)."""
        st = self.style
        t = np.arange(n)[:, None, None] * dt
        f = st.tremble_hz * self.rng.uniform(0.7, 1.5, (1, 7, TREMOR_COMPONENTS))
        phase = self.rng.uniform(0.0, 2 * np.pi, (1, 7, TREMOR_COMPONENTS))
        wave = np.sin(2 * np.pi * f * t + phase).sum(axis=2) * st.tremble_rad / np.sqrt(TREMOR_COMPONENTS / 2)
        ramp = max(1, int(round(TREMOR_FADE_S / dt)))
        k = np.arange(n)
        fade = np.sin(0.5 * np.pi * np.clip(np.minimum(k, n - 1 - k) / ramp, 0.0, 1.0)) ** 2
        return wave * fade[:, None]

    def _finger_speed_m_s(self) -> float:
        # The Franka Hand moves its fingers at 0.1 m/s at most.
        return min(FINGER_MAX_SPEED_M_S, self.layout.open_width_m / self.style.gripper_motion_s)

    def _script(self, q_start, strokes: list[Stroke], rate_hz: float) -> list[tuple]:
        """What the farmer does, in order: ``("arm", q (n, 7) at rate_hz)``,
        ``("rest", seconds)`` and ``("gripper", "close" | "open", width_m)``. Tremble is
        in the arm samples."""
        st = self.style
        dt = 1.0 / rate_hz
        q = np.asarray(q_start, dtype=float)
        T = self.model.fk(q)
        script: list[tuple] = []
        for stroke in strokes:
            q_path = self._stroke_joints(q, T, stroke.T_to, stroke.kind)
            qs = self._timed(q_path, T, stroke.T_to, dt)
            q, T = qs[-1], stroke.T_to
            lim = self.model.limits
            script.append(("arm", np.clip(qs + self._tremble(len(qs), dt), lim.q_min, lim.q_max)))
            if stroke.gripper is None:
                script.append(("rest", st.pause_s * self.rng.uniform(0.5, 1.5)))
                continue
            rest = st.gripper_pause_s * self.rng.uniform(0.7, 1.3)
            script += [("rest", rest / 2), ("gripper", *stroke.gripper), ("rest", rest / 2)]
        return script

    def _kinematic(self, q_start, strokes: list[Stroke], task: TaskInstance, kind: TaskKind) -> Demonstration:
        st, L = self.style, self.layout
        dt = 1.0 / st.rate_hz
        q = np.asarray(q_start, dtype=float)
        width = L.open_width_m
        q_rows, w_rows = [q[None, :]], [np.array([width])]
        for step in self._script(q, strokes, st.rate_hz):
            if step[0] == "arm":
                q_rows.append(step[1])
                w_rows.append(np.full(len(step[1]), width))
            elif step[0] == "rest":
                n = int(round(step[1] / dt))
                q_rows.append(np.repeat(q_rows[-1][-1:], n, axis=0))
                w_rows.append(np.full(n, width))
            else:
                n = int(round(st.gripper_motion_s / dt))
                target = step[2]
                w_rows.append(width + (target - width) * _minimum_jerk(np.linspace(0.0, 1.0, n)))
                q_rows.append(np.repeat(q_rows[-1][-1:], n, axis=0))
                width = target
        q_all = np.vstack(q_rows)
        t = np.arange(len(q_all)) * dt
        return Demonstration(
            t=t,
            T_base_tcp=tuple(self.model.fk(qk) for qk in q_all),
            task=task,
            kind=kind,
            q=q_all,
            gripper_width=np.concatenate(w_rows),
            metadata={"source": "sim_backend.farmer"},
        )
