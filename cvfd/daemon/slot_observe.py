"""Observing and logging, the last steps of a panel job's slot: the task's outcome looked at, judged and recorded.

:class:`ObserveSteps` is a mixin of :class:`~cvfd.daemon.job_runner.JobRunner`, which owns the state declared
here. *Observing* looks at the slot after the task (from the view its estimate came from), reads the hand's widths
and judges the outcome (:mod:`cvfd.daemon.outcome`); a transplant's pod on the rim gets a recovery motion
(``push_planned``), else ``observed``. *Logging* writes the task's outcome to the store and the bus
(:meth:`ObserveSteps._finish`, also used for a task that ends without being looked at) and fires ``logged``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from cvfd.cell.panel import PanelSpec, SlotId
from cvfd.daemon.job_host import JobHost
from cvfd.daemon.machine import JobProgress, WorkstationMachine
from cvfd.daemon.outcome import TaskOutcome, harvest_outcome, transplant_outcome
from cvfd.daemon.settings import CvfdConfig
from cvfd.daemon.slot_work import Job, SlotWork
from cvfd.errors import CameraError, CvfdError, PlanningError, RobotFault
from cvfd.hal.factory import Devices
from cvfd.hal.protocols import Robot
from cvfd.daemon.task_log import write_task_log
from cvfd.perception.captures import draw_overlay, evidence_role, save_capture, try_save_evidence
from cvfd.perception.look import view_label
from cvfd.perception.prior import ViewConfig, slot_prior, view_candidates
from cvfd.perception.slot_contents import SlotLook, look_into_slot
from cvfd.planning.cell_model import CellModel
from cvfd.planning.planner import MotionPlan
from cvfd.planning.recovery import plan_recovery
from cvfd.planning.robot_model import PandaModel
from cvfd.planning.sclerp_rmrc import RmrcConfig
from cvfd.screw.se3 import pose_to_json
from cvfd.skill.demonstration import TaskKind


class ObserveSteps:
    """The observing and logging steps of :class:`~cvfd.daemon.job_runner.JobRunner` (see the module docstring)."""

    host: JobHost
    settings: CvfdConfig
    model: PandaModel
    robot: Robot
    machine: WorkstationMachine
    data_dir: Path
    devices: Devices
    job: Job | None
    slot: SlotWork | None
    tasks_finished: int
    opening_owed: float | None

    if TYPE_CHECKING:  # the job runner's own, used here

        @property
        def _progress(self) -> JobProgress: ...
        def _move_and_capture(self, prior, view: ViewConfig, first_view: bool, q_goal=None, planning=None): ...
        def _look_planning(self, kind: str) -> RmrcConfig: ...
        def _panel_model(self, spec: PanelSpec, slot_id: SlotId, T_base_slot, kind: str) -> CellModel | None: ...

    def _finish(
        self,
        succeeded: bool,
        reason: str,
        slot_unknown: bool = False,
        attention: str | None = None,
        observation: dict | None = None,
    ) -> None:
        """Write the task's outcome (store, ``task_result`` event). ``attention``: the
        slot needs the farmer (an outcome seen to fail, or not seen): why."""
        work = self.slot
        assert work is not None and work.task_id is not None
        metrics = work.metrics()
        with self.host.locked_store() as store:
            store.finish_task(
                work.task_id,
                succeeded,
                reason,
                metrics,
                work.captures,
                pose=work.T_base_slot if succeeded else None,
                slot_unknown=slot_unknown,
                attention=None if slot_unknown else attention,
                observation=observation,
            )
        self.tasks_finished += 1
        if self.host.motions is not None:
            self._write_task_log(work, succeeded, observation)
        self.host.publish_event(
            {
                "event": "task_result",
                "task_id": work.task_id,
                "panel_id": work.panel_id,
                "slot": list(work.slot_id),
                "kind": work.kind,
                "succeeded": succeeded,
                "reason": reason,
                "slot_unknown": slot_unknown,
                "needs_attention": attention is not None and not slot_unknown,
                "verdict": (observation or {}).get("verdict"),
                "observation": observation,
                "metrics": metrics,
                "pose": None if work.T_base_slot is None else pose_to_json(work.T_base_slot),
            }
        )
        if attention is not None and not slot_unknown:
            self.host.slot_needs_attention(work.panel_id, work.slot_id, work.kind, attention, work.task_id)
        work.task_id = None

    def _write_task_log(self, work: SlotWork, succeeded: bool, observation: dict | None) -> None:
        """The task's Foxglove log (``[daemon] task_logs``); a failure to write it is
        logged, never the task's."""
        assert self.host.motions is not None and work.task_id is not None
        info = {
            "task_id": work.task_id,
            "panel_id": work.panel_id,
            "slot": list(work.slot_id),
            "kind": str(work.kind),
            "succeeded": succeeded,
            "verdict": (observation or {}).get("verdict"),
        }
        path = self.data_dir / "task_logs" / work.panel_id / f"{work.task_id}.mcap"
        pictures = [p for p in work.captures if evidence_role(p) is not None]
        try:
            write_task_log(path, info, self.host.motions.take(), self.model.fk, pictures, work.T_base_slot)
        except (OSError, CvfdError, ValueError) as e:
            self.host.error(f"task {work.task_id}: its log {path} was not written: {e}")

    def _finish_unseen(self, why: str) -> None:
        """The task's motion ended but its outcome was never looked at: not a success."""
        self._finish(
            False,
            f"outcome not observed: {why} before the slot was looked at",
            attention=f"unobservable: {why} before the slot was looked at after the task",
            observation={"verdict": "unobservable", "reason": why},
        )

    # ---------------------------------------------------------------- observing
    def _observe(self) -> None:
        """Look at the slot (from the view its estimate came from), read the hand's
        widths, decide the outcome; a pod on the rim gets one recovery motion."""
        work, job = self.slot, self.job
        assert work is not None and job is not None and work.report is not None
        look, error = self._look_after_task(work, job)
        tolerance = self.settings.gripper.epsilon_inner_m
        judge = transplant_outcome if work.kind == TaskKind.TRANSPLANT else harvest_outcome
        # A contact felt in any of the task's motions (the first try, a recovery) counts.
        work.contacts_felt += [c for c in work.report.contacts_felt]
        outcome = judge(replace(work.report, contacts_felt=tuple(work.contacts_felt)), look, tolerance, error)
        if self.machine.state != "job_observing":
            return  # paused, aborted, e-stopped or faulted meanwhile: the machine decides
        work.outcomes.append(outcome)
        progress = self._progress
        if outcome.recoverable and work.kind == TaskKind.TRANSPLANT and progress.pushes < self.machine.push_retries:
            try:
                with work.timer.wall("planning"):
                    work.motion = self._plan_push(work, job, outcome)
            except PlanningError as e:
                work.notes.append(f"no recovery motion planned: {e}")
            else:
                self.host.fire(self.machine.push_planned, outcome.reason)
                return
        self.host.fire(self.machine.observed)

    def _look_after_task(self, work: SlotWork, job: Job) -> tuple[SlotLook | None, str | None]:
        """Look at the slot from the view its estimate came from, else from the other
        view candidates (after the first, from where the failed try left the arm)."""
        prior = slot_prior(job.spec, work.slot_id)
        views = view_candidates(ViewConfig(distance_m=self.settings.perception.view_distance_m))
        if work.capture is not None:
            views = [work.capture.view, *(v for v in views if v != work.capture.view)]
        unreachable: list[str] = []
        opening = self._open_during_the_look()
        try:
            with work.timer.robot("observe_motion"), work.timer.wall("observe"):
                for view in views:
                    try:
                        capture = self._move_and_capture(
                            prior, view, not unreachable, work.seen_at(view), self._look_planning(work.kind)
                        )
                        break
                    except PlanningError as e:
                        unreachable.append(f"{view_label(view)}: {e}")
                else:
                    raise PlanningError(
                        "; ".join(unreachable[:2])
                        + (f" (and {len(unreachable) - 2} more views)" if len(unreachable) > 2 else "")
                    )
                look = look_into_slot(
                    capture.frame,
                    capture.T_base_cam,
                    work.T_base_slot,
                    self.settings.cell.pod_seated_depth_m,
                    job.spec.tube_of(work.slot_id).collar_outer_diameter_m / 2,
                    self.settings.cell.pod_size_m,
                    self.settings.observe,
                )
        except CameraError as e:
            return None, f"no frame ({e})"
        except PlanningError as e:
            return None, f"the view pose cannot be reached ({e})"
        except RobotFault as e:
            self.host.robot_fault(e, holding=False)
            return None, f"robot fault on the way to the view ({e})"
        finally:
            opening()
        work.timer.recharge(capture.frame_wait_s, "observe", "observe_capture")
        work.look_planned_ahead = work.look_planned_ahead or capture.planned_ahead
        if self.settings.daemon.save_captures:
            folder = self.data_dir / "captures" / work.panel_id
            name = f"{work.kind}_{work.slot_id[0]}_{work.slot_id[1]}_after{len(work.outcomes)}_{int(self.host.clock())}"
            saved = [str(p) for p in save_capture(folder, name, capture.frame)]
            picture = draw_overlay(capture.frame, capture.T_base_cam, T_base_slot=work.T_base_slot, text="after")
            work.captures += [*saved, *try_save_evidence(folder, name, "after", picture)]
            work.look_captures += saved
        return look, None

    def _open_during_the_look(self) -> Callable[[], None]:
        """Start the opening a task's release still owes the hand (the runner's
        ``opening_owed``), to run while the camera moves to the look; returns the wait."""
        owed, self.opening_owed = self.opening_owed, None
        gripper = self.devices.gripper
        if owed is None or owed <= gripper.width():
            return lambda: None
        return gripper.open_while_moving(owed, self.settings.gripper.open_speed_m_s)

    def _plan_push(self, work: SlotWork, job: Job, outcome: TaskOutcome) -> MotionPlan:
        """The recovery motion of a pod on the rim (:func:`~cvfd.planning.recovery.plan_recovery`)."""
        if work.task_motion is None or work.pod_cell is None:
            raise PlanningError("no transplant motion to recover from")
        look = outcome.look
        assert look is not None and look.pod_offset_m is not None, "called only for a recoverable outcome"
        top = look.depth_m.get("standing")
        if top is None:
            top = look.depth_m["front"]
        assert top is not None, "a pod seen on the rim has the depth of what stands in the mouth"
        return plan_recovery(
            self.model,
            self.robot.state().q,
            work.task_motion,
            work.report,
            work.T_base_slot,
            self.settings.cell.T_base_pod(work.pod_cell),
            top,
            look.pod_offset_m,
            self.settings.planning,
            self.settings.time_scaling,
            cell=job.cell,
            panel_at=lambda T: self._panel_model(job.spec, work.slot_id, T, work.kind),
        )

    def _log_task(self) -> None:
        work = self.slot
        assert work is not None
        outcome, observation = (work.outcomes[-1] if work.outcomes else None), work.observation()
        if outcome is None:
            self._finish_unseen("nothing was observed")
        else:
            reason = (
                outcome.reason
                if not work.outcomes[:-1]
                else f"{outcome.reason} (after {len(work.outcomes) - 1} recovery motion(s))"
            )
            if outcome.success:
                self._finish(True, reason, observation=observation)
            else:
                self._finish(False, reason, attention=f"{outcome.verdict.value}: {reason}", observation=observation)
        self.host.fire(self.machine.logged)
