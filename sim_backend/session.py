"""A simulated workstation session: the workcell and its devices, wired together.

``SimSession.build`` makes the world (panel arrival, trays, pods), the clock, the
Panda, the Franka Hand, the D415 on the hand and the cell's physics. The devices are
the HAL backends cvfd drives; the workcell, physics and judge are ground truth for the
simulation entry points and the tests only.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from cvfd.hal.sim_conditions import SimConditions
from cvfd.cell.panel import PanelSpec, SlotId
from cvfd.hal.types import GuidingRecording
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.skill.demonstration import Demonstration, TaskInstance, TaskKind
from cvfd.skill.teach import demonstration_from_recording
from sim_backend.camera import SimCamera, SimCameraConfig
from sim_backend.clock import SimClock
from sim_backend.conditions import CellConditions, panel_arrival
from sim_backend.faults import FaultInjection
from sim_backend.farmer import Farmer, FarmerStyle, Layout
from sim_backend.gripper import SimGripper
from sim_backend.hand import FingerGeometry
from sim_backend.physics import CellPhysics
from sim_backend.robot import SimRobot, SimRobotConfig
from sim_backend.workcell import Workcell

#: Default hand-eye transform: the D415 on the hand, 6 cm off the hand's axis (along
#: the hand's x, away from the fingers' closing axis) and 4 cm towards the fingers,
#: looking along the fingers (camera z = hand z).
DEFAULT_T_HAND_CAM = pin.SE3(pin.utils.rotate("z", -np.pi / 2), np.array([0.06, 0.0, 0.04]))


@dataclass
class SimSession:
    workcell: Workcell
    clock: SimClock
    robot: SimRobot
    gripper: SimGripper
    camera: SimCamera
    physics: CellPhysics
    model: PandaModel
    #: the cell's imperfections at run time (mount knock, grasp slip, pod drops)
    conditions: CellConditions | None = None
    #: the robot's own recording of the last teach session (1 kHz)
    last_recording: GuidingRecording | None = None

    @classmethod
    def build(
        cls,
        spec: PanelSpec | str | Path | None = None,
        seed: int = 0,
        faults: FaultInjection | None = None,
        camera_config: SimCameraConfig = SimCameraConfig(),
        T_hand_cam: pin.SE3 = DEFAULT_T_HAND_CAM,
        real_time_factor: float | None = None,
        fingers: FingerGeometry = FingerGeometry(),
        conditions: SimConditions = SimConditions(),
    ) -> "SimSession":
        """``real_time_factor``: None runs the arm as fast as the computer can; r paces
        it to the wall clock at r times real speed (see :class:`SimRobotConfig`);
        ``fingers``: the fingertips' size against the Franka Hand's; ``T_hand_cam``: the
        camera's calibrated hand-eye (what the camera reports); ``conditions``: what goes
        wrong in the cell (``[hal.sim]``; the defaults are a realistic cell: the
        conveyor's and the panels' errors, pods scattered in their pockets, nothing
        knocked, slipping or dropped)."""
        workcell = Workcell.build(
            spec, seed=seed, arrival=panel_arrival(conditions), pod_position_sigma_m=conditions.pod_position_sigma_m
        )
        clock = SimClock()
        robot = SimRobot(
            workcell.world,
            clock,
            faults,
            SimRobotConfig(real_time_factor=real_time_factor, fingers=fingers),
            q_start=Q_READY,
        )
        # Open as wide as the farmer opens it: wider, thicker tips would touch the tray's pods.
        gripper = SimGripper(robot, width_m=Layout().for_fingers(fingers).open_width_m)
        camera = SimCamera(
            workcell.world,
            robot.T_base_hand,
            T_hand_cam,
            camera_config,
            rng=np.random.default_rng(seed + 1),
            clock=lambda: clock.now_s,
        )
        physics = CellPhysics(workcell, robot, gripper)
        # After the physics: a grasp is recorded before the pod slips, a drop settles.
        cell = CellConditions(conditions, seed, robot, gripper, camera)
        return cls(workcell, clock, robot, gripper, camera, physics, PandaModel(), conditions=cell)

    def pod_pose(self, index: int) -> pin.SE3:
        name = self.workcell.sapling_tray.pod_name(index)
        return pin.SE3(self.workcell.world.objects[name].T_base_obj)

    def pod_name(self, index: int) -> str:
        return self.workcell.sapling_tray.pod_name(index)

    def farmer(self, seed: int = 0, style: FarmerStyle = FarmerStyle()) -> Farmer:
        """The simulated farmer of this cell, holding things as its fingertips allow."""
        return Farmer(self.model, layout=Layout().for_fingers(self.robot.config.fingers), style=style, seed=seed)

    def teach_transplant(self, pod_index: int, slot_id: SlotId, farmer: Farmer | None = None) -> Demonstration:
        """The simulated farmer transplants pod ``pod_index`` into ``slot_id`` in teach
        mode; returns the demonstration as cvfd stores it. The task instance attached is
        the true object poses: standing in for the poses cvfd's perception will give."""
        farmer = farmer or self.farmer(seed=pod_index)
        T_pod, T_slot = self.pod_pose(pod_index), self.workcell.slot_pose(slot_id)
        strokes = farmer.transplant_strokes(T_pod, T_slot)
        return self._guided(farmer, strokes, TaskInstance({"pod": T_pod, "slot": T_slot}), TaskKind.TRANSPLANT, slot_id)

    def teach_harvest(self, slot_id: SlotId, farmer: Farmer | None = None) -> Demonstration:
        """The simulated farmer harvests the plant of ``slot_id`` in teach mode."""
        farmer = farmer or self.farmer(seed=1)
        T_slot, T_tray = self.workcell.slot_pose(slot_id), self.workcell.T_base_collection_tray
        strokes = farmer.harvest_strokes(T_slot, T_tray)
        return self._guided(farmer, strokes, TaskInstance({"slot": T_slot, "tray": T_tray}), TaskKind.HARVEST, slot_id)

    def _guided(self, farmer: Farmer, strokes, task: TaskInstance, kind: TaskKind, slot_id: SlotId) -> Demonstration:
        """The farmer guides the arm through ``strokes``; the recording as a demonstration."""
        rec = farmer.guide(self.robot, self.gripper, strokes)
        self.last_recording = rec
        return demonstration_from_recording(
            rec.t,
            rec.q,
            rec.gripper_width_m,
            self.model,
            task,
            kind,
            metadata={"source": "sim teach", "slot": list(slot_id)},
        )
