"""Before a panel job's first slot: the camera's mount, the panel's registration, the
ready pose.

:class:`JobStart` runs once per job on the worker thread, before the first slot: the
wrist camera checks its mount against the fixed board (:mod:`cvfd.calibration.drift`),
looks at the whole panel and registers it (:mod:`cvfd.perception.panel_registration`):
the job's spec, its cell models and, at a harvest, its slots' stored poses follow
where the panel stopped; then the arm goes to the ready pose, where the demonstrations
started. Each step returns False when the job must not go on: it has already fired
the machine's trigger (an abort) or reported the robot's fault.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable

import numpy as np
import pinocchio as pin

from cvfd.skill.demonstration import TaskKind
from cvfd.calibration.drift import check_mount
from cvfd.daemon.job_host import JobHost

from cvfd.errors import CvfdError, GripperError, PlanningError, RobotFault
from cvfd.cell.panel import PanelSpec
from cvfd.perception.look import look_at_panel
from cvfd.perception.panel_registration import PanelRegistration, PanelRegistrationError
from cvfd.planning.execute import WIDTH_TOLERANCE_M

if TYPE_CHECKING:
    from cvfd.daemon.slot_work import Job


class JobStart:
    """The start of a job on ``host``; ``place_panel(job, spec)`` moves the job's panel
    (its slots' priors and cell models) to where ``spec`` stands; ``before_ready()`` runs
    just before the arm sets out for the ready pose."""

    def __init__(
        self,
        host: JobHost,
        place_panel: Callable[[Job, PanelSpec], None],
        before_ready: Callable[[], None] = lambda: None,
    ):
        self.host = host
        #: Called just before the arm sets out for the ready pose (the panel registered):
        #: the first task may be planned from there meanwhile.
        self.before_ready = before_ready
        self.settings = host.settings
        self._place_panel = place_panel

    def run(self, job: Job) -> bool:
        """Every step in order; False when the job must not go on. A hand open wider than
        its approach width narrows to it while the camera makes these moves: the first
        task then does not wait for it (0.4 s from fully open)."""
        narrowed = self._hand_to_approach_width()
        try:
            return self.check_mount(job) and self.register_panel(job) and self.start_from_ready()
        finally:
            try:
                narrowed()
            except GripperError:
                pass  # the first task's own narrowing at rest meets it again, and says so there

    def _hand_to_approach_width(self) -> Callable[[], None]:
        """Start the hand's narrowing to ``[gripper] approach_width_m`` during the arm's
        next moves where it is open wider; returns the wait."""
        gripper, width = self.host.devices.gripper, self.settings.gripper.approach_width_m
        if gripper.width() <= width + WIDTH_TOLERANCE_M:
            return lambda: None
        return gripper.close_while_moving(width, self.settings.gripper.open_speed_m_s)

    def check_mount(self, job: Job) -> bool:
        """Has the camera's mount moved since its calibration? False when the job must
        not go on (refused, or the check itself stopped the arm)."""
        h, mc = self.host, self.settings.mount_check
        if not mc.enabled:
            return True
        try:
            reading = check_mount(
                h.robot,
                h.devices.camera,
                h.model,
                mc,
                self.settings.planning,
                self.settings.time_scaling,
                cell=job.cell,
            )
        except RobotFault as e:
            self.host.robot_fault(e, holding=False)
            return False
        except CvfdError as e:
            self.host.mount_checked({"level": "unchecked", "message": f"the camera's mount could not be checked: {e}"})
            return True
        message = reading.message(mc)
        self.host.mount_checked({**reading.to_json(), "message": message})
        if reading.level == "refuse":
            self.host.error(message)
            self.host.fire(h.machine.abort)
            return False
        return True

    def register_panel(self, job: Job) -> bool:
        """Where did the panel stop? Its slots' priors and the cell model follow the
        registration. False when the job must not go on (the panel refused, or the
        look stopped the arm)."""
        h, rc = self.host, self.settings.panel_registration
        if not rc.enabled or (job.kind == TaskKind.HARVEST and not rc.at_harvest):
            return True
        planted = None
        if job.kind == TaskKind.HARVEST:  # looked for where it was planted (its plants are not the panel)
            with self.host.locked_store() as store:
                record = store.panel(job.panel_id)
            planted = record.pose if record is not None else None
        unregistered: CvfdError | None = None
        try:
            reg, _ = look_at_panel(
                h.robot,
                h.devices.camera,
                h.model,
                job.spec,
                rc,
                self.settings.planning,
                self.settings.time_scaling,
                cell=job.cell,
                T_expected_base_panel=planted,
            )
        except RobotFault as e:
            self.host.robot_fault(e, holding=False)
            return False
        except PanelRegistrationError as e:
            if job.kind == TaskKind.TRANSPLANT:
                message = f"panel {job.panel_id} refused: {e}"
                self.host.panel_registered(job.panel_id, {"registered": False, "check": e.check, "message": message})
                self.host.error(message)
                self.host.fire(h.machine.abort)
                return False
            unregistered = e  # a harvest: the slots' stored poses, as they are (the plants may hide the panel)
        except CvfdError as e:  # no view reachable, no frame: the slots' own fits remain (within 25 mm)
            unregistered = e
        if unregistered is not None:
            self.host.panel_registered(
                job.panel_id,
                {
                    "registered": False,
                    "check": "unregistered",
                    "message": f"panel {job.panel_id} could not be registered ({unregistered}); its slots' priors are "
                    f"{'the poses stored at planting' if job.kind == TaskKind.HARVEST else 'from its spec'}",
                },
            )
            return True
        self.host.panel_registered(
            job.panel_id, {"registered": True, **reg.to_json(), **self._follow_panel(job, reg, planted)}
        )
        return True

    def _follow_panel(self, job: Job, reg: PanelRegistration, T_planted: pin.SE3 | None) -> dict:
        """The job's spec, cell models and (harvest) stored slot poses moved to where
        ``reg`` found the panel (``T_planted``: where it stood when its slots were
        estimated); what was done, for the event."""
        if job.kind == TaskKind.TRANSPLANT:
            with self.host.locked_store() as store:
                store.set_panel_pose(job.panel_id, reg.T_base_panel)
        spec = job.spec
        self._place_panel(job, reg.registered_spec(spec))
        if T_planted is None:
            return {}
        T_moved = reg.T_base_panel * T_planted.inverse()
        mouths = np.array([T.translation for T in spec.placed_at(T_planted).nominal_slot_poses().values()])
        moved_m = float(np.max(np.linalg.norm(mouths @ T_moved.rotation.T + T_moved.translation - mouths, axis=1)))
        job.T_moved_since_planting = T_moved if moved_m > self.settings.panel_registration.redock_deadband_m else None
        return {
            "moved_since_planting_mm": round(moved_m * 1e3, 2),
            "slot_poses_moved": job.T_moved_since_planting is not None,
        }

    def start_from_ready(self) -> bool:
        """The job starts from the ready pose, as the demonstrations did."""
        self.before_ready()
        try:
            self.host.to_ready()
        except RobotFault as e:
            self.host.robot_fault(e, holding=False)
            return False
        except PlanningError as e:
            self.host.error(f"no way back to the ready pose before the job's first slot: {e}")
            self.host.fire(self.host.machine.abort)
            return False
        return True
