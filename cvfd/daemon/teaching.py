"""Teach mode: a farmer's demonstration of a task on one slot, recorded as cvfd saw it.

:func:`check_teach_start` refuses a ``teach_start`` that cannot be taught (no such slot,
a transplant on a slot that is not empty, a harvest on one cvfd never registered);
:func:`run_teach_session` runs the session on the daemon's worker thread: for a
transplant cvfd looks into the slot first (its pose is the demonstration's ``slot``
object), the sapling tray gives the pod; then guiding mode until ``teach_stop``, the
recording becomes a demonstration (MCAP under ``<data_dir>/demonstrations/``), is
learned (refused if cvfd cannot use it), registered, activated, and logged as the
farmer's own task on that slot.
"""

from __future__ import annotations

import dataclasses

import os
import threading
import time
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol


from cvfd.cell.panel import PanelSpec, SlotId
from cvfd.daemon.machine import WorkstationMachine
from cvfd.daemon.sapling_tray import SaplingTray
from cvfd.daemon.settings import CvfdConfig
from cvfd.daemon.slot_work import TaskTimer
from cvfd.daemon.store import SLOT_EMPTY, SLOT_PLANTED, SlotRecord, Store
from cvfd.daemon.task_planning import TaughtSkill
from cvfd.errors import DataError, PerceptionError
from cvfd.hal.factory import Devices
from cvfd.hal.protocols import Robot
from cvfd.perception.look import look_at_slot
from cvfd.perception.prior import ViewConfig, slot_prior
from cvfd.perception.types import Segmenter
from cvfd.planning.robot_model import PandaModel
from cvfd.skill.demo_io import write_demonstration
from cvfd.skill.demonstration import TaskInstance, TaskKind
from cvfd.skill.skill import learn_skill
from cvfd.skill.teach import demonstration_from_recording

#: ``teacher(kind, slot_id, pod_cell)``: moves the arm in guiding mode (the simulated
#: farmer); None on a real cell, where a person guides the arm by hand.
Teacher = Callable[[str, SlotId, "int | None"], None]


@dataclass
class TeachSession:
    """A teach session in progress: what is taught where, how far it got (``phase``:
    starting, looking, guiding, guided, saving), and its stop request."""

    kind: str
    panel_id: str
    spec_name: str
    slot_id: SlotId
    phase: str = "starting"
    stop: threading.Event = field(default_factory=threading.Event)


class TeachHost(Protocol):
    """What a teach session uses of the daemon around it."""

    settings: CvfdConfig
    devices: Devices
    model: PandaModel
    segmenter: Segmenter
    machine: WorkstationMachine
    teacher: Teacher | None
    robot: Robot
    data_dir: Path
    closing: threading.Event
    tray: SaplingTray

    def locked_store(self) -> AbstractContextManager[Store]: ...
    def spec(self, name: str) -> PanelSpec: ...
    def to_ready(self) -> float: ...
    def publish_status(self) -> None: ...


def check_teach_start(kind: str, panel_id: str, spec: PanelSpec, slot_id: SlotId, record: SlotRecord | None) -> None:
    """Refuse (:class:`~cvfd.errors.DataError`) a session of ``kind`` on slot ``slot_id``
    of ``panel_id`` whose stored record is ``record`` (None: not in the store)."""
    if slot_id not in set(spec.slot_ids()):
        raise DataError(f"teach_start: spec {spec.name!r} has no slot {list(slot_id)}")
    state = record.state if record else SLOT_EMPTY
    if kind == TaskKind.TRANSPLANT and state != SLOT_EMPTY:
        raise DataError(
            f"teach_start: slot {list(slot_id)} of panel {panel_id!r} is {state!r}; "
            "a transplant is taught on an empty slot"
        )
    if kind == TaskKind.HARVEST and (state != SLOT_PLANTED or record is None or record.pose is None):
        raise DataError(
            f"teach_start: slot {list(slot_id)} of panel {panel_id!r} is {state!r}; a harvest "
            "is taught on a planted slot whose pose cvfd registered"
        )


def run_teach_session(host: TeachHost, teach: TeachSession) -> tuple[TaughtSkill, dict]:
    """The session, from the ready pose to the saved, activated demonstration: the
    skill learned from it and the ``demonstration_saved`` event. Raises a
    :class:`~cvfd.errors.CvfdError` when it cannot be taught or saved (nothing is then
    registered)."""
    robot, cell = host.robot, host.settings.cell
    spec = host.spec(teach.spec_name)
    with host.locked_store() as store:
        store.panel_arrived(teach.panel_id, teach.spec_name)
        for sid in spec.slot_ids():
            if store.slot(teach.panel_id, sid) is None:
                store.set_slot(teach.panel_id, sid, SLOT_EMPTY)
    timer = TaskTimer(robot)
    pod_cell = None
    host.to_ready()
    if teach.kind == TaskKind.TRANSPLANT:
        teach.phase = "looking"
        host.publish_status()
        seen = look_at_slot(
            robot,
            host.devices.camera,
            host.model,
            slot_prior(spec, teach.slot_id),
            host.segmenter,
            ViewConfig(distance_m=host.settings.perception.view_distance_m),
            host.settings.planning,
            host.settings.time_scaling,
        )
        if seen.estimate is None:
            raise PerceptionError(
                f"slot {list(teach.slot_id)} could not be seen: {seen.refusals[-1] if seen.refusals else 'no view'}"
            )
        T_slot = seen.estimate.T_base_slot
        with host.locked_store() as store:
            store.set_slot(teach.panel_id, teach.slot_id, SLOT_EMPTY, T_slot, seen.estimate.quality)
        host.to_ready()
        pod_cell = host.tray.take_next()
        if pod_cell is None:
            raise DataError("the sapling tray is empty: refill it, then send tray_refilled")
        objects = {"pod": cell.T_base_pod(pod_cell), "slot": T_slot}
    else:
        with host.locked_store() as store:
            record = store.slot(teach.panel_id, teach.slot_id)
        assert record is not None, "the session's start recorded every slot of the spec"
        T_slot = record.pose
        objects = {"slot": T_slot, "tray": cell.T_base_collection_tray}
    teach.phase = "guiding"
    host.publish_status()
    guided_at = time.time()  # the wall clock of the recording's t = 0 (its timeline in Foxglove)
    robot.start_guiding()
    if host.teacher is not None:
        host.teacher(teach.kind, teach.slot_id, pod_cell)
        teach.phase = "guided"
        host.publish_status()
    while not teach.stop.wait(0.05):
        if host.machine.state != "teaching" or host.closing.is_set():
            break
    teach.phase = "saving"
    recording = robot.stop_guiding()
    if host.machine.state != "teaching" or host.closing.is_set():
        raise DataError(f"teaching ended in state {host.machine.state!r}: the demonstration is discarded")
    demo = demonstration_from_recording(
        recording.t,
        recording.q,
        recording.gripper_width_m,
        host.model,
        TaskInstance(objects),
        TaskKind(teach.kind),
        metadata={
            "source": "teach mode",
            "recorded_at_unix_s": guided_at,
            "panel_id": teach.panel_id,
            "slot": list(teach.slot_id),
        },
    )
    skill = learn_skill(demo, host.settings.skill)  # refuses a demonstration it cannot use
    # the key poses as cvfd segmented them, shown in Foxglove with the file
    demo = dataclasses.replace(demo, metadata={**demo.metadata, "key_pose_indices": list(skill.segmentation.indices)})
    folder = host.data_dir / "demonstrations"
    folder.mkdir(parents=True, exist_ok=True)
    path = write_demonstration(demo, folder / f"{teach.kind}_{time.strftime('%Y%m%dT%H%M%S')}_{os.getpid()}.mcap")
    with host.locked_store() as store:
        demo_id = store.register_demonstration(teach.kind, path, activate=True)
        # The farmer's own task is a task on that slot like any other.
        task_id = store.begin_task(teach.panel_id, teach.slot_id, teach.kind, demo_id)
        store.finish_task(task_id, True, "taught by the farmer", timer.metrics(), [str(path)], pose=T_slot)
    taught = TaughtSkill(demo_id, skill, objects.get("slot"))
    return taught, {
        "event": "demonstration_saved",
        "demonstration_id": demo_id,
        "task": teach.kind,
        "path": str(path),
        "duration_s": float(demo.duration),
        "segments": skill.segmentation.n_segments,
        "panel_id": teach.panel_id,
        "slot": list(teach.slot_id),
        "pod_cell": pod_cell,
    }
