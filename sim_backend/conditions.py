"""The simulated cell's imperfections at run time: :class:`cvfd.hal.sim_conditions.SimConditions`
(``[hal.sim]``) turned into what the world does.

- :func:`panel_arrival`: the conveyor's stopping error and the panels' manufacturing
  scatter, as :class:`~sim_backend.panel_world.PanelArrival` (deg -> rad).
- :func:`mount_error_pose`: the camera's true pose on the hand against its calibration,
  ``T_hand_cam_true = T_hand_cam * mount_error_pose(c)``.
- :class:`CellConditions`: listens to the gripper and the robot; knocks the camera's
  mount after the N-th held grasp, shifts a grasped pod along the fingers (slip), and
  lets a grasped pod fall out of the fingers during the next execution (drop).

Every draw comes from its own generator seeded by the run's seed and the draw's name
(:func:`stream`): switching one condition on does not change when another fires, and
a run is reproducible. The pods' scatter in their tray pockets is drawn when the tray
is filled (:meth:`sim_backend.objects.SaplingTray.scatter_pods`, from the workcell's
generator). cvfd is never told: it meets these as images, joint states and widths.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from cvfd.hal.sim_conditions import SimConditions
from cvfd.hal.types import CONTROL_PERIOD_S
from sim_backend.camera import SimCamera
from sim_backend.gripper import SimGripper
from sim_backend.hand import FINGER_JOINT_Z_M
from sim_backend.panel_world import PanelArrival
from sim_backend.robot import ExecutionRecord, SimRobot

#: A slipped pod still bears on the pads over at least this much of its length (m), or
#: over what it bore on before the slip if that was less: the fingers do not lose it.
MIN_PAD_CONTACT_M = 0.005
#: A slip is clipped at this many sigmas.
SLIP_CLIP_SIGMAS = 2.0


def stream(seed: int, name: str) -> np.random.Generator:
    """The generator of one kind of draw: independent streams from one seed (the name's
    CRC-32 is the second seed word, as :meth:`sim_backend.faults.FaultInjection.generator`)."""
    return np.random.default_rng([int(seed), zlib.crc32(name.encode())])


def panel_arrival(c: SimConditions) -> PanelArrival:
    """How panels arrive under ``c``: the same numbers, angles in rad."""
    return PanelArrival(
        position_error_m=c.conveyor_position_error_m,
        yaw_error_rad=math.radians(c.conveyor_yaw_error_deg),
        tube_spacing_sigma_m=c.tube_spacing_sigma_m,
        slot_height_sigma_m=c.slot_height_sigma_m,
        slot_angle_sigma_rad=math.radians(c.slot_angle_sigma_deg),
        slot_azimuth_sigma_rad=math.radians(c.slot_azimuth_sigma_deg),
    )


def mount_error_pose(c: SimConditions) -> pin.SE3:
    """``T_error``: the camera's true frame in its calibrated one (translation m and
    rotation vector deg of ``c``, both in the calibrated camera frame)."""
    return pin.SE3(
        pin.exp3(np.radians(np.asarray(c.camera_mount_error_deg, dtype=float))),
        np.asarray(c.camera_mount_error_m, dtype=float),
    )


@dataclass
class CellConditions:
    """The run-time side of a :class:`SimConditions` on one simulated cell. Build it
    after :class:`~sim_backend.physics.CellPhysics` (it listens after the physics).

    Attributes
    ----------
    held_grasps : int
        Grasps so far that held something (teaching included).
    mount_knocked_at_s : float or None
        Simulated time at which the camera's mount was knocked (None: not yet, or the
        error was there from the start).
    slips_m : dict pod name -> float
        The slip along the hand's z (m) applied at each pod's last grasp.
    drops : list of (t_s, pod name)
        Pods that fell out of the fingers, and when (simulated s).
    """

    conditions: SimConditions
    seed: int
    robot: SimRobot
    gripper: SimGripper
    camera: SimCamera
    held_grasps: int = 0
    mount_knocked_at_s: float | None = None
    slips_m: dict[str, float] = field(default_factory=dict)
    drops: list[tuple[float, str]] = field(default_factory=list)
    _doomed: set[str] = field(default_factory=set)  # grasped pods that will fall in the next execution

    def __post_init__(self) -> None:
        c = self.conditions
        self._slip_rng = stream(self.seed, "grasp_slip")
        self._drop_rng = stream(self.seed, "pod_drop")
        if c.has_mount_error and c.camera_mount_error_after_grasps == 0:
            self.camera.set_mount_error(mount_error_pose(c))
        self.gripper.grasp_listeners.append(self._on_grasp)
        self.gripper.release_listeners.append(self._on_release)
        self.robot.execution_listeners.append(self._on_execution)

    def _is_pod(self, name: str) -> bool:
        obj = self.robot.world.objects.get(name)
        return obj is not None and obj.kind == "pod"

    # -- listeners ------------------------------------------------------------------------
    def _on_grasp(self, names: tuple[str, ...]) -> None:
        c = self.conditions
        self.held_grasps += 1
        if c.has_mount_error and self.held_grasps == c.camera_mount_error_after_grasps:
            self.camera.set_mount_error(mount_error_pose(c))
            self.mount_knocked_at_s = self.robot.clock.now_s
        for name in names:
            if not self._is_pod(name):
                continue
            if c.grasp_slip_sigma_m > 0.0:
                self._slip(name)
            # One draw per grasped pod when drops are on (none otherwise: the stream is
            # only consumed by what is configured).
            if c.pod_drop_probability > 0.0 and self._drop_rng.random() < c.pod_drop_probability:
                self._doomed.add(name)

    def _on_release(self, names: tuple[str, ...]) -> None:
        self._doomed.difference_update(names)

    def _on_execution(self, record: ExecutionRecord, commanded_s: float) -> None:
        held = self.robot.attached_objects()
        doomed = [n for n in self.gripper.held_objects() if n in self._doomed and n in held]
        if not doomed:
            self._doomed.clear()  # only the first execution after the grasp may lose the pod
            return
        # A uniformly drawn instant of the commanded motion; an execution stopped before
        # it loses the pod where the arm stopped (the stop shakes it out as well).
        t_s = float(self._drop_rng.uniform(0.0, commanded_s)) if commanded_s > 0.0 else 0.0
        k = min(int(round(t_s / CONTROL_PERIOD_S)), len(record.q) - 1)
        t_drop = record.t_start_s + k * CONTROL_PERIOD_S
        T_base_hand = self.robot.hand_pose_at(record.q[k])
        for name in doomed:
            self.gripper.lose(name, T_base_hand * held[name])
            # It was not in the hand after t_drop: it touched nothing as a held object.
            record.held_contacts[:] = [
                h for h in record.held_contacts if not (h.held_object == name and h.t_s > t_drop + 1e-9)
            ]
            self.drops.append((t_drop, name))
        self._doomed.clear()

    # -- slip ------------------------------------------------------------------------------
    def _slip(self, pod: str) -> None:
        """Shift the just-grasped ``pod`` along the hand's z by a clipped Gaussian draw,
        within what the pads allow (module constants)."""
        sigma = self.conditions.grasp_slip_sigma_m
        s = float(np.clip(self._slip_rng.normal(0.0, sigma), -SLIP_CLIP_SIGMAS * sigma, SLIP_CLIP_SIGMAS * sigma))
        T_hand_pod = self.robot.attached_objects()[pod]
        obj = self.robot.world.objects[pod]
        z = np.asarray(obj.mesh.vertices) @ T_hand_pod.rotation[2] + T_hand_pod.translation[2]
        z_lo, z_hi = float(z.min()), float(z.max())
        pad_lo, pad_hi = self.robot.config.fingers.pad_z_range_m
        contact = min(z_hi, pad_hi) - max(z_lo, pad_lo)
        need = min(MIN_PAD_CONTACT_M, max(contact, 0.0))
        # Towards the fingertips (+z) until it bears on the pads over `need` only; towards
        # the palm (-z) as far as that, and never into the hand between the fingers' roots.
        s_max = pad_hi - need - z_lo
        s_min = max(pad_lo + need - z_hi, FINGER_JOINT_Z_M - z_lo)
        s = float(np.clip(s, min(s_min, 0.0), max(s_max, 0.0)))
        self.robot.attach(pod, pin.SE3(np.eye(3), np.array([0.0, 0.0, s])) * T_hand_pod)
        self.slips_m[pod] = s
