"""One panel job, slot by slot: the steps the worker thread runs for each slot.

:class:`JobRunner` walks the machine's job states (``job_ready`` → capturing →
segmenting → planning → executing → logging → ``job_ready`` …): each step is one
method that fires exactly one trigger, so pause, resume, abort, faults and e-stop stay
the machine's business (:mod:`cvfd.daemon.machine`). It runs on the daemon's worker
thread only (the only thread that moves the robot, and only after the task's intent is
committed to the store) and reaches the rest of the daemon through its
:class:`JobHost` (the :class:`~cvfd.daemon.workstation.Workstation`).

Before the first slot the camera's mount is checked and the whole panel registered
(:mod:`cvfd.daemon.job_start`): every slot's prior and the cell model come
from where the panel stopped. For a harvest, *capturing* and *segmenting* take the slot
pose registered when the slot was planted (a grown plant hides the slot's mouth from
the camera), moved with the panel by how far its re-registration found it moved since.

The capturing and segmenting steps are :class:`~cvfd.daemon.slot_capture.CaptureSteps`', observing and logging
:class:`~cvfd.daemon.slot_observe.ObserveSteps`' (mixins of :class:`JobRunner`, which owns the state they use);
planning and executing are here, a transplant's place planned during its pick in
:class:`~cvfd.daemon.place_during_pick.PlaceDuringPick`.
"""

from __future__ import annotations

import threading
from typing import Any, Sequence

import numpy as np

from cvfd.skill.demonstration import TaskKind
from cvfd.daemon.job_host import JobHost
from cvfd.daemon.job_start import JobStart
from cvfd.daemon.machine import JobProgress
from cvfd.daemon.place_during_pick import PlaceDuringPick
from cvfd.daemon.plan_ahead import PlanAhead
from cvfd.daemon.slot_capture import CaptureSteps
from cvfd.daemon.slot_observe import ObserveSteps
from cvfd.daemon.slot_work import Job, SlotWork, TaskTimer, parse_slot_key
from cvfd.daemon.task_planning import TaughtSkill, plan_slot_task, plan_with_demonstrations
from cvfd.daemon.store import SLOT_EMPTY, SLOT_HARVESTED, StoreError
from cvfd.errors import CvfdError, DataError, GripperError, PlanningError, RobotFault
from cvfd.cell.panel import PanelSpec, SlotId
from cvfd.perception.prior import ViewConfig, slot_prior, view_candidates
from cvfd.planning.cell_model import CellModel
from cvfd.planning.execute import execute_motion, may_be_holding
from cvfd.planning.moves import back_out
from cvfd.planning.planner import MotionPlan, refused_by_tray
from cvfd.planning.robot_model import Q_READY, PandaModel

#: Slot states in which a slot holds no plant: every other slot's stem is an obstacle.
NO_PLANT_STATES = (SLOT_EMPTY, SLOT_HARVESTED)


class JobRunner(CaptureSteps, ObserveSteps, PlaceDuringPick):
    """The panel job's steps (see the module docstring). ``job`` is the accepted job
    (None between panels), ``slot`` the slot in progress."""

    def __init__(self, host: JobHost):
        self.host = host
        self.settings = host.settings
        self.devices = host.devices
        self.model = host.model
        self.robot = host.robot
        self.machine = host.machine
        self.segmenter = host.segmenter
        self.data_dir = host.data_dir
        self.job: Job | None = None
        #: The job before (its cell model serves the moves after it: the panel is still there).
        self.last_job: Job | None = None
        self.job_lock = threading.Lock()  # the accepted job vs. the release of the last one
        self.slot: SlotWork | None = None
        self.abort_requested = False
        self.task_running = threading.Event()  # a task's motion plan is being executed
        self.camera_timeouts = 0
        self.tasks_finished = 0
        #: The camera's next move, planned while the arm runs a task (daemon.plan_ahead).
        self.ahead = PlanAhead(
            self.settings.daemon, self.settings.planning, self.settings.time_scaling, self.model.finger_width_m
        )
        #: The opening a task's release still owes the hand (m): it opens during the look,
        #: else at rest before the next motion (None: none owed).
        self.opening_owed: float | None = None
        #: Slot estimates taken from another slot's image (reuse_views): slot -> (estimate, from slot).
        self._seen_from: dict[SlotId, tuple[Any, SlotId]] = {}

    def new_job(self, panel_id: str, spec: PanelSpec, kind: str, demonstrations: Sequence[TaughtSkill]) -> Job:
        """The job for a panel that arrives (call with :attr:`job_lock` held)."""
        self.abort_requested = False
        self._seen_from = {}
        self.last_job = self.job = Job(panel_id, spec, kind, tuple(demonstrations))
        self.place_job_panel(self.job, spec)
        return self.job

    def place_job_panel(self, job: Job, spec: PanelSpec) -> None:
        """``job``'s panel is ``spec`` (standing where that says: e.g. registered): its
        slots' priors and both cell models follow."""
        job.spec = spec
        job.cell = self._cell_model(spec, self.model)
        job.cell_ahead = self._cell_model(spec, self.ahead.model)

    def close(self) -> None:
        self.ahead.close()

    @property
    def _progress(self) -> JobProgress:
        """The machine's running job: the steps run only in a job's states, where there is one."""
        progress = self.machine.job
        assert progress is not None, "a job step runs only while the machine has a job"
        return progress

    def _cell_model(self, spec: PanelSpec, model: PandaModel | None) -> CellModel | None:
        cell = self.settings.cell
        if not cell.free_moves_in_joint_space or model is None:
            return None
        return cell.cell_model(model, spec)

    def _panel_model(
        self, spec: PanelSpec, slot_id: SlotId, T_base_slot, kind: str, model: PandaModel | None = None
    ) -> CellModel | None:
        """The panel's other collars, its tubes and the stems of the slots that may hold a
        plant (the store's record: all but the empty and harvested ones), where the slot's
        estimate puts them; on ``model`` (default the worker's)."""
        assert self.job is not None
        with self.host.locked_store() as store:
            planted = [r.slot_id for r in store.slots(self.job.panel_id) if r.state not in NO_PLANT_STATES]
        cell = self.settings.cell
        return cell.panel_model(model or self.model, spec, slot_id, T_base_slot, cell.stems(kind, planted))

    def _plan_next_view_ahead(self, work: SlotWork) -> None:
        """While this task's motion runs: plan the camera's way from where it will end
        to the view that looks at this slot's outcome."""
        job = self.job
        if job is None or work.motion is None:
            self.ahead.drop()
            return
        view = (
            work.capture.view
            if work.capture is not None
            else view_candidates(ViewConfig(distance_m=self.settings.perception.view_distance_m))[0]
        )
        self.ahead.submit(
            work.motion.q_end,
            slot_prior(job.spec, work.slot_id),
            self.devices.camera.T_hand_cam,
            view,
            job.cell_ahead,
            work.seen_at(view),
            self._look_planning(work.kind),
        )
        if work.kind == TaskKind.HARVEST:
            self._plan_next_harvest_ahead(job)
        else:
            self._plan_next_transplant_ahead(work, job)

    def _plan_first_harvest_ahead(self) -> None:
        """Before the arm goes to the ready pose at a harvest's start: plan the first
        slot's harvest from there, while it moves."""
        job = self.job
        if job is not None and job.kind == TaskKind.HARVEST:
            self.ahead.drop()
            self._plan_next_harvest_ahead(job, q_start=Q_READY)

    def _plan_next_harvest_ahead(self, job: Job, q_start: np.ndarray | None = None) -> None:
        """While this harvest runs: plan the next slot's harvest from where the look at
        this one will leave the arm, or from ``q_start`` (its slot pose is the store's;
        the stems of every slot still planted now, this one's too, are obstacles: at
        worst one too many)."""
        remaining = self._progress.remaining
        model = self.ahead.model
        if not remaining or model is None or job.cell_ahead is None:
            return
        sid = parse_slot_key(remaining[0])
        T_next = self._harvest_slot_pose(job, sid)
        if T_next is None:
            return
        panel = self._panel_model(job.spec, sid, T_next, TaskKind.HARVEST, model)
        firsts = {t.demonstration_id: job.grasp_by_tube.get((sid[0], t.demonstration_id)) for t in job.demonstrations}
        turns = self.settings.cell.slot_turns_rad[:1]
        collar = job.spec.tube_of(sid).collar_length_m
        settings, cell, demonstrations = self.settings, job.cell_ahead, job.demonstrations

        def plan(q_start):
            def plan_one(taught: TaughtSkill) -> MotionPlan:
                first = firsts.get(taught.demonstration_id)
                return plan_slot_task(
                    model, q_start, taught.skill, settings, T_next, cell, panel, None, (), turns, first, collar
                )

            return plan_with_demonstrations(demonstrations, T_next, plan_one)

        self.ahead.submit_task(sid, T_next, plan, q_start)

    def run_job(self) -> None:
        m = self.machine
        steps = {
            "job_capturing": self._capture,
            "job_segmenting": self._segment,
            "job_planning": self._plan,
            "job_executing": self._execute,
            "job_observing": self._observe,
            "job_logging": self._log_task,
        }
        job_checked = False
        while not self.host.closing.is_set():
            state = self.host.wait_runnable()
            job = m.job
            if job is None or not state.startswith("job_") or self.host.estop_seen.is_set():
                break
            if state == "job_ready":
                self.slot = None
                if not job_checked:
                    job_checked = True
                    if self.job is not None and not JobStart(
                        self.host, self.place_job_panel, self._plan_first_harvest_ahead
                    ).run(self.job):
                        continue
                if self.abort_requested:
                    self.host.fire(m.abort)
                elif not job.remaining:
                    self.host.fire(m.job_done)
                else:
                    self._start_slot()
                continue
            steps[state]()
        work = self.slot
        if work is not None and work.task_id is not None and work.report is not None and work.report.completed:
            # The job ended (abort, e-stop, fault) after the motion, before its outcome was logged.
            self._finish_unseen("the job ended")
        self.slot = None
        if (
            m.state not in ("fault", "estopped")
            and not self.host.closing.is_set()
            and not self.host.estop_seen.is_set()
        ):
            self.host.run_to_ready()

    def _start_slot(self) -> None:
        job = self.job
        assert job is not None
        out = self.host.fire(self.machine.slot_started)
        if out is None:
            return
        current = self._progress.current
        assert current is not None, "slot_started took the next slot"
        sid = parse_slot_key(current)
        self.slot = SlotWork(job.panel_id, sid, job.kind, TaskTimer(self.robot))
        self.host.publish_status()

    def _plan(self) -> None:
        work, job = self.slot, self.job
        assert work is not None and job is not None
        robot = self.robot
        direct = self.settings.daemon.direct_moves
        try:
            with work.timer.robot("ready_motion"):
                if not direct:
                    self.host.to_ready()
        except PlanningError as e:
            self.host.fire(self.machine.plan_failed, f"no way back to the ready pose: {e}")
            return
        except RobotFault as e:
            self.host.robot_fault(e, holding=False)
            return
        left: list[int] = []
        if work.kind == TaskKind.TRANSPLANT:
            left = self.host.tray.cells_left()
            cells: list[int | None] = [work.pod_cell] if work.pod_cell is not None else list(left)
            if not cells:
                self.host.fire(
                    self.machine.plan_failed, "the sapling tray is empty: refill it, then send tray_refilled"
                )
                return
        else:
            cells = [None]
        if work.kind == TaskKind.HARVEST:
            with work.timer.wall("planning"):
                ahead = self.ahead.take_task(work.slot_id, work.T_base_slot, robot.state().q)
            if ahead is not None:
                work.motion, work.demonstration_id = ahead.motion, ahead.demonstration.demonstration_id
                work.task_planned_ahead = True
                self._planned(work, job)
                return
        panel = self._panel_model(job.spec, work.slot_id, work.T_base_slot, work.kind)
        pod_cell = cells[0]
        if direct and pod_cell is not None and self._plan_pick(work, job, panel, pod_cell, left):
            if work.pod_cell is None:
                self.host.tray.take(pod_cell)  # taken before the grasp: never grasped twice
                work.pod_cell = pod_cell
            self._planned(work, job)
            return
        turns = self.settings.cell.slot_turns_rad
        tried: list[str] = []
        for cell in cells[: 1 + self.settings.daemon.pod_alternatives]:
            try:
                work.motion = self._plan_task(work, panel, cell, left, turns, direct)
            except (PlanningError, DataError) as e:
                # Another pod helps only where the fingers met this one's neighbours.
                if cell is None or not refused_by_tray(e) or len(cells) == 1:
                    self.host.fire(self.machine.plan_failed, self._out_of_reach(work, job, [*tried, str(e)]))
                    return
                tried.append(f"the pod of tray cell {cell}: {e}")
                continue
            except RobotFault as e:
                self.host.robot_fault(e, holding=False)
                return
            if cell is not None and work.pod_cell is None:
                self.host.tray.take(cell)  # taken before the grasp: never grasped twice
                work.pod_cell = cell
            break
        else:
            self.host.fire(self.machine.plan_failed, self._out_of_reach(work, job, tried))
            return
        self._planned(work, job)

    def _planned(self, work: SlotWork, job: Job) -> None:
        """The task's motion is planned (or its pick, the place being planned): remember
        its turn and tilt for the tube."""
        self._planned_grasp(work, job)
        work.task_motion = work.motion
        self.host.fire(self.machine.planned)

    @staticmethod
    def _planned_grasp(work: SlotWork, job: Job) -> None:
        assert work.demonstration_id is not None and work.motion is not None
        job.grasp_by_tube[(work.slot_id[0], work.demonstration_id)] = (work.motion.turn_rad, work.motion.tilt_rad)

    @staticmethod
    def _out_of_reach(work: SlotWork, job: Job, reasons: list[str]) -> str:
        """A refused slot in the farmer's terms first, then what planning met."""
        n = len(job.demonstrations)
        which = "the active demonstration" if n == 1 else f"any of the {n} active demonstrations"
        tube, slot = work.slot_id
        return f"slot ({tube}, {slot}) cannot be done with {which}: " + "; ".join(reasons)

    def _plan_task(self, work: SlotWork, panel, pod_cell: int | None, cells_left: list, turns, direct: bool):
        """The task's motion from where the arm is (with the pod of tray cell
        ``pod_cell`` for a transplant, ``cells_left`` still holding theirs); raises
        PlanningError, DataError or the robot's fault."""
        job, robot = self.job, self.robot
        assert job is not None

        def plan(turns_rad):
            def plan_one(taught: TaughtSkill) -> MotionPlan:
                return plan_slot_task(
                    self.model,
                    robot.state().q,
                    taught.skill,
                    self.settings,
                    work.T_base_slot,
                    job.cell,
                    panel,
                    pod_cell,
                    cells_left,
                    turns_rad,
                    first=job.grasp_by_tube.get((work.slot_id[0], taught.demonstration_id)),
                    collar_length_m=job.spec.tube_of(work.slot_id).collar_length_m,
                )

            with work.timer.wall("planning"):
                used, motion = plan_with_demonstrations(job.demonstrations, work.T_base_slot, plan_one)
            work.demonstration_id = used.demonstration_id
            return motion

        try:
            # From here, only at the first turn: trying every turn costs more than the
            # way to the ready pose.
            return plan(turns[:1] if direct else turns)
        except PlanningError:
            if not direct:
                raise
        if work.kind == TaskKind.HARVEST:
            # Not from here: with the hand backed out of the panel first.
            with work.timer.robot("ready_motion"):
                moved = back_out(robot, self.model, self.settings.time_scaling, self.settings.planning)
            if moved > 0.0:
                try:
                    return plan(turns[:1])
                except PlanningError:
                    pass
        # Not from there: from the ready pose, as the demonstration started.
        with work.timer.robot("ready_motion"):
            self.host.to_ready()
        return plan(turns)

    def pay_opening(self) -> None:
        """Open the hand at rest by what a release still owes it (see :attr:`opening_owed`)."""
        owed, self.opening_owed = self.opening_owed, None
        if owed is not None and owed > self.devices.gripper.width():
            self.devices.gripper.move(owed, self.settings.gripper.open_speed_m_s)

    def _execute(self) -> None:
        work, job = self.slot, self.job
        assert work is not None and job is not None
        recovering = work.task_id is not None  # a recovery motion of the open task
        if not recovering:
            with self.host.locked_store() as store:
                try:
                    work.task_id = store.begin_task(
                        work.panel_id, work.slot_id, job.kind, work.demonstration_id or job.demonstration_id
                    )
                except StoreError as e:
                    self.host.fire(self.machine.grasp_failed, f"refused by the store: {e}")
                    return
        self.task_running.set()
        try:
            if self.machine.state != "job_executing" or self.host.estop_seen.is_set():  # e-stopped: never start
                report = None
            else:
                if not recovering:
                    assert work.task_id is not None, "begin_task set it above"
                    with self.host.locked_store() as store:
                        store.task_running(work.task_id)
                t0 = work.timer.robot_now()
                self.pay_opening()
                if work.place is not None:
                    report = self._execute_pick_then_place(work, job)
                    self._planned_grasp(work, job)
                else:
                    self._plan_next_view_ahead(work)
                    report = execute_motion(
                        work.motion, self.robot, self.devices.gripper, self.settings.gripper, leave_opening=True
                    )
                self.opening_owed = report.opening_left_m
                # The arm's streams are the motion; the rest of the robot's time, the hand.
                work.timer.add("motion", report.executed_s)
                work.timer.add("gripper", max(work.timer.robot_now() - t0 - report.executed_s, 0.0))
        finally:
            self.task_running.clear()
        work.report = report
        holding = report is not None and may_be_holding(work.motion, report)
        if report is not None and report.completed:
            if self.host.fire(self.machine.executed) is None:  # e-stopped just as the motion ended
                self._finish_unseen("e-stopped as the motion ended")
            return
        if self.host.estop_seen.is_set() or self.machine.state == "estopped" or report is None:
            self._finish(
                False, "e-stop during the motion" if report else "e-stopped before the motion", slot_unknown=holding
            )
            return
        if isinstance(report.fault, PlanningError):  # the place, then the whole task, did not plan
            reason = self._out_of_reach(work, job, [str(report.fault)])
            self._finish(False, reason, slot_unknown=False)
            self.host.fire(self.machine.plan_failed, reason)
            return
        if isinstance(report.fault, GripperError) and recovering:
            # The pod was not where the look put it: nothing moved it. Look again.
            work.notes.append(f"recovery: {report.fault}")
            try:
                self.devices.gripper.move(self.devices.gripper.max_width_m)
            except CvfdError as e:
                self.host.robot_fault(e, holding=False)
                return
            self.host.fire(self.machine.executed)
            return
        if isinstance(report.fault, GripperError):
            self._finish(False, f"grasp failed: {report.fault}", slot_unknown=False)
            try:
                self.devices.gripper.move(self.devices.gripper.max_width_m)
                self.host.to_ready()
            except CvfdError as e:
                self.host.robot_fault(e, holding=False)
                return
            work.pod_cell = None  # the retry takes the next pod
            self.host.fire(self.machine.grasp_failed, str(report.fault))
            return
        fault = report.fault if report.fault is not None else RobotFault("the motion stopped before its end")
        self._finish(False, f"robot fault: {fault}", slot_unknown=holding)
        self.host.robot_fault(fault, holding=holding)
