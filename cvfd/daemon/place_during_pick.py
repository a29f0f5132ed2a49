"""A transplant's place planned while its pick runs: the arm does not wait for the CPU.

A transplant's pick (from the view to the pod, up to the grasp) does not depend on the
slot; only its grasp tilt carries on into the place. During the transplant before, the
plan-ahead thread plans the camera's move to the next slot's view and, from that view,
the next task from the slot's prior (the registered panel): where the arm then starts
there, that task's pick is the one run, at its (turn, tilt). Otherwise, once a slot of
the tube has planned, its (turn, tilt) serves the next slot first (``Job.grasp_by_tube``,
seeded for a tube's first slot by the prior's): the pick is planned at that tilt on the
worker thread (a few tens of ms). The place is planned at the same tilt (every turn) on
the plan-ahead thread from the slot's own estimate, and the arm goes for the pod meanwhile.
The fingers close only once the place is planned and the whole task checked
(:func:`cvfd.planning.execute.execute_pick_then_place`). Where the place does not plan
at that tilt, the arm goes back along the pick, the hand still open, and the whole task
is planned there afresh with the same demonstration (every turn and tilt) and run, or,
where nothing plans, refused as planning refuses it.

:class:`PlaceDuringPick` is a mixin of :class:`~cvfd.daemon.job_runner.JobRunner`.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

from cvfd.daemon.job_host import JobHost
from cvfd.daemon.machine import JobProgress, WorkstationMachine
from cvfd.daemon.plan_ahead import RESULT_TIMEOUT_S, NextTransplant, PlanAhead
from cvfd.daemon.settings import CvfdConfig
from cvfd.daemon.slot_work import Job, SlotWork, parse_slot_key
from cvfd.daemon.task_planning import by_fit, plan_slot_task
from cvfd.errors import CvfdError, PlanningError
from cvfd.hal.factory import Devices
from cvfd.hal.protocols import Robot
from cvfd.perception.look import ViewMove, plan_view_move
from cvfd.perception.prior import ViewConfig, slot_prior, view_candidates
from cvfd.planning.execute import ExecutionReport, execute_motion, execute_pick_then_place
from cvfd.planning.planner import MotionPlan
from cvfd.planning.robot_model import PandaModel
from cvfd.planning.task_parts import joined, pick_of
from cvfd.skill.demonstration import TaskKind
from cvfd.skill.skill import TaskPart

if TYPE_CHECKING:
    from cvfd.cell.panel import PanelSpec, SlotId
    from cvfd.planning.cell_model import CellModel


class PlaceDuringPick:
    """The planning and executing of a transplant whose place is planned during its pick."""

    host: JobHost
    settings: CvfdConfig
    devices: Devices
    model: PandaModel
    robot: Robot
    machine: WorkstationMachine
    ahead: PlanAhead

    if TYPE_CHECKING:  # the job runner's own, used here

        def _panel_model(
            self, spec: PanelSpec, slot_id: SlotId, T_base_slot, kind: str, model: PandaModel | None = None
        ) -> CellModel | None: ...
        def _plan_next_view_ahead(self, work: SlotWork) -> None: ...
        @property
        def _progress(self) -> JobProgress: ...

    def _plan_pick(self, work: SlotWork, job: Job, panel, pod_cell: int | None, cells_left: list[int]) -> bool:
        """Plan only the pick of ``work``'s transplant (the pod of tray cell ``pod_cell``)
        (the one planned ahead from the slot's prior where the arm starts at it, else
        planned here at the tube's last grasp) and start its place on the plan-ahead
        thread; False (nothing planned) where ``daemon.place_during_pick`` is off, nothing
        is planned ahead, there is neither a pick planned ahead nor a grasp of the tube,
        or the pick does not plan."""
        model = self.ahead.model
        if (
            not self.settings.daemon.place_during_pick
            or model is None
            or job.cell_ahead is None
            or work.kind != TaskKind.TRANSPLANT
            or pod_cell is None
        ):
            return False
        taught = by_fit(job.demonstrations, work.T_base_slot)[0]
        q = self.robot.state().q
        ahead = self.ahead.take_pick(work.slot_id, pod_cell, taught.demonstration_id, q)
        first = job.grasp_by_tube.get((work.slot_id[0], taught.demonstration_id))
        if ahead is None and first is None:  # the tube's first slot: its grasp tilt is not known yet
            return False
        settings, T_base_slot, collar = self.settings, work.T_base_slot, job.spec.tube_of(work.slot_id).collar_length_m
        try:
            with work.timer.wall("planning"):
                if ahead is not None:
                    pick, first = ahead.pick, ahead.grasp
                else:
                    pick = plan_slot_task(
                        self.model, q, taught.skill, settings, T_base_slot, job.cell, panel, pod_cell, cells_left,
                        first=first, collar_length_m=collar, part=TaskPart.PICK,
                    )  # fmt: skip
                panel_ahead = self._panel_model(job.spec, work.slot_id, T_base_slot, work.kind, model)
        except CvfdError:
            return False
        assert first is not None, "a pick planned ahead has its grasp"
        work.pick_planned_ahead = ahead is not None
        cell_ahead = job.cell_ahead

        def whole() -> MotionPlan:
            place = plan_slot_task(
                model,
                pick.q_end,
                taught.skill,
                settings,
                T_base_slot,
                cell_ahead,
                panel_ahead,
                pod_cell,
                cells_left,
                first=(first[0], pick.tilt_rad),
                part=TaskPart.PLACE,
                tilts_rad=(pick.tilt_rad,),
            )
            return joined(model, pick, place, settings.time_scaling)

        work.place = self.ahead.submit_call(whole)
        if work.place is None:
            return False
        work.motion, work.demonstration_id = pick, taught.demonstration_id
        return True

    def _plan_next_transplant_ahead(self, work: SlotWork, job: Job) -> None:
        """While ``work``'s transplant runs, on the plan-ahead thread: the camera's move to
        the next slot's view from where the look at this one will leave the arm (the
        joint angles this slot's image was taken at), and from that view's end the next
        slot's task from its prior (the registered panel): its (turn, tilt) seeds the
        tube's grasp where the tube has none, and its pick is the one the next task runs
        if the arm starts there (:meth:`_plan_pick`; the place is planned from the slot's
        own estimate during the pick)."""
        remaining, model, cell_ahead = self._progress.remaining, self.ahead.model, job.cell_ahead
        left = self.host.tray.cells_left()
        capture = work.capture
        if not (self.settings.daemon.place_during_pick and remaining and model and cell_ahead and left and capture):
            return
        sid = parse_slot_key(remaining[0])
        prior = slot_prior(job.spec, sid)
        taught = by_fit(job.demonstrations, prior.T_base_slot)[0]
        key = (sid[0], taught.demonstration_id)
        panel = self._panel_model(job.spec, sid, prior.T_base_slot, TaskKind.TRANSPLANT, model)
        settings, collar, q_from = self.settings, job.spec.tube_of(sid).collar_length_m, capture.q
        view = view_candidates(ViewConfig(distance_m=settings.perception.view_distance_m))[0]
        T_hand_cam, first = self.devices.camera.T_hand_cam, job.grasp_by_tube.get(key)

        def view_move() -> ViewMove:
            return plan_view_move(
                model, q_from, prior, T_hand_cam, view, settings.planning, settings.time_scaling,
                cell_ahead, True, settings.daemon.view_retreat_m,
            )  # fmt: skip

        def from_prior(move: ViewMove) -> NextTransplant:
            whole = plan_slot_task(
                model, move.stream.q[-1], taught.skill, settings, prior.T_base_slot, cell_ahead, panel,
                left[0], left, first=first, collar_length_m=collar,
            )  # fmt: skip
            grasp = (whole.turn_rad, whole.tilt_rad)
            job.grasp_by_tube.setdefault(key, grasp)
            return NextTransplant(sid, left[0], taught.demonstration_id, grasp, pick_of(model, whole))

        self.ahead.submit_next(sid, view_move, from_prior)

    def _execute_pick_then_place(self, work: SlotWork, job: Job) -> ExecutionReport:
        """Run the pick while the place is planned, then the task (see the module doc)."""
        future, work.place = work.place, None
        assert future is not None, "called only for a task whose place is being planned"

        def whole() -> MotionPlan:
            try:
                motion = future.result(timeout=RESULT_TIMEOUT_S)
            except CvfdError:
                raise
            except Exception as e:  # noqa: BLE001 - whatever befell the place, the hand is still open
                raise PlanningError(f"the place was not planned: {type(e).__name__}: {e}") from e
            work.motion = work.task_motion = motion
            work.place_during_pick = True
            self._plan_next_view_ahead(work)
            return motion

        done = execute_pick_then_place(
            work.motion, whole, self.robot, self.devices.gripper, self.settings.gripper, leave_opening=True
        )
        # Standing at the grasp for the plan is the CPU's time; the rest, the arm's and the hand's.
        work.timer.add("planning", done.waited_s)
        if done.place_error is None or not self._at(work.motion.steps[0].path.q[0]):
            return done.report
        work.notes.append(f"the place did not plan at the pick's grasp tilt ({done.place_error}); planned afresh")
        try:
            with work.timer.wall("planning"):
                work.motion = plan_slot_task(
                    self.model,
                    self.robot.state().q,
                    next(t for t in job.demonstrations if t.demonstration_id == work.demonstration_id).skill,
                    self.settings,
                    work.T_base_slot,
                    job.cell,
                    self._panel_model(job.spec, work.slot_id, work.T_base_slot, work.kind),
                    work.pod_cell,
                    self.host.tray.cells_left(),
                    collar_length_m=job.spec.tube_of(work.slot_id).collar_length_m,
                )
        except CvfdError as e:
            if work.pod_cell is not None:
                self.host.tray.put_back(work.pod_cell)  # the fingers never closed on it
            return ExecutionReport(False, 0, done.report.executed_s, e)
        work.task_motion = work.motion
        self._plan_next_view_ahead(work)
        again = execute_motion(work.motion, self.robot, self.devices.gripper, self.settings.gripper, leave_opening=True)
        return replace(
            again,
            executed_s=done.report.executed_s + again.executed_s,
            contacts_felt=done.report.contacts_felt + again.contacts_felt,
        )

    def _at(self, q) -> bool:
        """The arm is at joint angles ``q`` (7,) rad: the pick went back to where it began."""
        return float(abs(self.robot.state().q - q).max()) <= 1e-3
