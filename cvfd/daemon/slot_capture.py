"""Capturing and segmenting, the first two steps of a panel job's slot: the slot's image and its pose estimate.

:class:`CaptureSteps` is a mixin of :class:`~cvfd.daemon.job_runner.JobRunner`, which owns the state declared
here. Each step fires exactly one trigger of the machine (``captured``, ``segmented``, ``perception_refused``) or
hands a fault to the host. For a harvest both take the slot pose registered when the slot was planted, moved with
the panel by how far its re-registration found it moved since. With ``reuse_views``, a slot's image also estimates
the job's remaining slots it shows near its centre, so their own view move is saved.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cvfd.cell.panel import SlotId
from cvfd.daemon.job_host import JobHost
from cvfd.daemon.machine import JobProgress, WorkstationMachine
from cvfd.daemon.plan_ahead import PlanAhead
from cvfd.daemon.settings import CvfdConfig
from cvfd.daemon.slot_work import Job, SlotWork, parse_slot_key
from cvfd.daemon.store import SLOT_EMPTY
from cvfd.errors import CameraError, PerceptionError, PlanningError, RobotFault
from cvfd.hal.factory import Devices
from cvfd.hal.protocols import Robot
from cvfd.perception.captures import draw_overlay, save_capture, try_save_evidence
from cvfd.perception.look import capture_view
from cvfd.perception.prior import ViewConfig, slot_prior, view_candidates
from cvfd.perception.slot_fit import estimate_slot_pose
from cvfd.perception.types import Segmenter, SlotObservation
from cvfd.planning.moves import ReadyMoveConfig, back_out
from cvfd.planning.robot_model import PandaModel
from cvfd.planning.sclerp_rmrc import RmrcConfig
from cvfd.skill.demonstration import TaskKind


class CaptureSteps:
    """The capturing and segmenting steps of :class:`~cvfd.daemon.job_runner.JobRunner` (see the module docstring)."""

    host: JobHost
    settings: CvfdConfig
    devices: Devices
    model: PandaModel
    robot: Robot
    machine: WorkstationMachine
    segmenter: Segmenter
    data_dir: Path
    job: Job | None
    slot: SlotWork | None
    camera_timeouts: int
    ahead: PlanAhead
    _seen_from: dict[SlotId, tuple[Any, SlotId]]

    if TYPE_CHECKING:  # the job runner's own, used here

        @property
        def _progress(self) -> JobProgress: ...

    def _capture(self) -> None:
        work, job = self.slot, self.job
        assert work is not None and job is not None
        if work.kind == TaskKind.HARVEST:
            T_base_slot = self._harvest_slot_pose(job, work.slot_id)
            if T_base_slot is None:
                self.host.fire(self.machine.perception_refused, "no registered pose for this slot")
                return
            work.T_base_slot = T_base_slot
            self.host.fire(self.machine.captured)
            return
        reused = self._seen_from.pop(work.slot_id, None) if self._progress.view == 0 else None
        if reused is not None:  # this slot was estimated in an earlier slot's image
            work.estimate, work.seen_from = reused
            self.host.fire(self.machine.captured)
            return
        views = view_candidates(ViewConfig(distance_m=self.settings.perception.view_distance_m))
        view = views[min(self._progress.view, len(views) - 1)]
        prior = slot_prior(job.spec, work.slot_id)
        try:
            with work.timer.robot("view_motion"), work.timer.wall("view_planning"):
                work.capture = self._move_and_capture(prior, view, first_view=self._progress.view == 0)
            work.timer.recharge(work.capture.frame_wait_s, "view_planning", "capture")
        except CameraError as e:
            self.camera_timeouts += 1
            if self.camera_timeouts >= self.settings.daemon.camera_timeouts_to_fault:
                self.host.device_fault(
                    f"camera not answering: {self.camera_timeouts} frames in a row never came "
                    f"({e}); check its USB cable, then send recover"
                )
            else:
                self.host.fire(self.machine.perception_refused, f"no frame: {e}")
            return
        except PlanningError as e:
            self.host.fire(self.machine.perception_refused, f"view pose not reachable: {e}")
            return
        except RobotFault as e:
            self.host.robot_fault(e, holding=False)
            return
        self.camera_timeouts = 0
        if self.settings.daemon.save_captures:
            folder = self.data_dir / "captures" / work.panel_id
            name = f"{work.kind}_{work.slot_id[0]}_{work.slot_id[1]}_view{self._progress.view}_{int(self.host.clock())}"
            work.captures += [str(p) for p in save_capture(folder, name, work.capture.frame)]
        self.host.fire(self.machine.captured)

    def _harvest_slot_pose(self, job: Job, slot_id: SlotId):
        """A harvest's slot pose (base frame): the one registered when it was planted,
        moved with the panel since (``job.T_moved_since_planting``); None: none stored."""
        with self.host.locked_store() as store:
            record = store.slot(job.panel_id, slot_id)
        if record is None or record.pose is None:
            return None
        moved = job.T_moved_since_planting
        return record.pose if moved is None else moved * record.pose

    def _move_and_capture(self, prior, view: ViewConfig, first_view: bool, q_goal=None, planning=None):
        """The camera to ``view`` and an image. The first view of a slot comes after a
        task: with direct moves, straight there if the way is clear, else back out of
        the panel first, else through the ready pose; without, through the ready pose.
        ``q_goal``: joint angles (7,) rad the same view was taken at before (go straight
        back to them where the way is clear); ``planning``: the move's ScLERP-RMRC
        options (default ``[planning]``; :meth:`_look_planning` for a look)."""
        ts, d = self.settings.time_scaling, self.settings.daemon
        rmrc = planning if planning is not None else self.settings.planning
        cell = self.job.cell if self.job is not None else None

        def capture(**kw):
            return capture_view(self.robot, self.devices.camera, self.model, prior, view, rmrc, ts, cell=cell, **kw)

        if not first_view:
            return capture()
        if not d.direct_moves:
            self.host.to_ready()
            return capture()
        if cell is not None:
            try:
                # Straight there, or backing out of the panel on the way, in one motion;
                # refused before anything moves.
                return capture(
                    require_clear=True,
                    planned=self.ahead.take(prior.slot_id),
                    back_out_m=d.view_retreat_m,
                    q_goal=q_goal,
                )
            except PlanningError:
                pass
        back_out(self.robot, self.model, ts, rmrc, ReadyMoveConfig(retreat_m=d.view_retreat_m))
        try:
            return capture()
        except PlanningError:
            self.host.to_ready()  # from ready, the usual way
            return capture()

    def _look_planning(self, kind: str) -> RmrcConfig:
        """The ScLERP-RMRC options of the camera's move to the look after a task of
        ``kind`` (a :class:`TaskKind` value). After a harvest, the move from the
        collection tray may end anywhere on the arm's self-motion (``[daemon]
        look_self_motion_rad``); the next harvest is planned from there. Other camera
        moves end where the screw lands: a transplant's view is where its task is
        planned from, and its look where the next view's move starts."""
        planning = self.settings.planning
        if kind != TaskKind.HARVEST:  # a transplant's looks gained nothing (docs/benchmarks.md)
            return planning
        return replace(planning, goal_self_motion_rad=self.settings.daemon.look_self_motion_rad)

    def _segment(self) -> None:
        work, job = self.slot, self.job
        assert work is not None and job is not None
        if work.kind == TaskKind.HARVEST:
            self.host.fire(self.machine.segmented)
            return
        if work.estimate is None:
            try:
                with work.timer.wall("slot_fit"):
                    work.estimate = estimate_slot_pose(
                        SlotObservation(
                            work.capture.frame, work.capture.T_base_cam, slot_prior(job.spec, work.slot_id)
                        ),
                        self.segmenter,
                    )
            except PerceptionError as e:
                self.host.fire(self.machine.perception_refused, str(e))
                return
            if self.settings.daemon.reuse_views:
                with work.timer.wall("slot_fit"):
                    self._estimate_neighbours(work)
        work.T_base_slot = work.estimate.T_base_slot
        if self.settings.daemon.save_captures and work.capture is not None and work.seen_from is None:
            self._save_fit_evidence(work)
        with self.host.locked_store() as store:
            store.set_slot(work.panel_id, work.slot_id, SLOT_EMPTY, work.T_base_slot, work.estimate.quality)
        self.host.fire(self.machine.segmented)

    def _save_fit_evidence(self, work: SlotWork) -> None:
        """The view with the fitted rim, mask and slot axis, for the farmer (``fit`` JPEG)."""
        est, frame = work.estimate, work.capture.frame
        assert est is not None
        image = draw_overlay(
            frame,
            work.capture.T_base_cam,
            est.prompt_uv,
            est.mask,
            est.T_base_slot,
            f"slot {work.slot_id[0]},{work.slot_id[1]} fit quality {est.quality:.2f}",
            rim_uv=est.rim_uv,
        )
        name = f"{work.kind}_{work.slot_id[0]}_{work.slot_id[1]}_{int(self.host.clock())}"
        work.captures += try_save_evidence(self.data_dir / "captures" / work.panel_id, name, "fit", image)

    def _estimate_neighbours(self, work: SlotWork) -> None:
        """Estimate the job's remaining slots that this image shows near its centre, and
        keep the confident fits for when their turn comes (their own view move is saved)."""
        job, d = self.job, self.settings.daemon
        assert job is not None
        frame, T_base_cam = work.capture.frame, work.capture.T_base_cam
        K = frame.intrinsics
        centre, half = np.array([K.cx, K.cy]), 0.5 * K.width
        for key in self._progress.remaining:
            sid = parse_slot_key(key)
            if sid in self._seen_from:
                continue
            prior = slot_prior(job.spec, sid)
            p_cam = T_base_cam.actInv(prior.T_base_slot.translation)
            if p_cam[2] <= 0 or np.linalg.norm(K.project(p_cam)[0] - centre) > d.reuse_max_offset * half:
                continue
            try:
                est = estimate_slot_pose(SlotObservation(frame, T_base_cam, prior), self.segmenter)
            except PerceptionError:
                continue
            if (
                est.axis_sigma_rad <= d.reuse_max_axis_sigma_rad
                and est.position_sigma_m <= d.reuse_max_position_sigma_m
            ):
                self._seen_from[sid] = (est, work.slot_id)
