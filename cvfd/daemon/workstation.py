"""The workstation daemon: state machine, bus, store, devices and the pipeline, wired.

Threads and who does what::

    zenoh callbacks ──► handle_command()   validate, fire the machine's trigger, queue work, reply
    worker          ──► jobs and teaching  the only thread that moves the robot or writes tasks
    watchdog        ──► devices, alerts    robot answering? in fault / e-stop too long? status, systemd

The robot moves only on the worker thread, and only after the task's intent is
committed to the store. E-stop is the exception that proves the rule: it is handled on
the thread that receives it — the machine's e-stop hook stops the robot at once, and
keeps stopping it until the running execution has returned (a stop that lands in the
instant before an execution starts would otherwise be lost).

A panel job's steps, slot by slot, are :class:`~cvfd.daemon.job_runner.JobRunner`'s;
this class is their host (:class:`~cvfd.daemon.job_runner.JobHost`): the store, the
events, faults, the way to the ready pose.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from cvfd.calibration.drift import MountCheckConfig
from cvfd.daemon.bus import Bus, BusConfig
from cvfd.daemon.job_runner import JobRunner
from cvfd.daemon.task_planning import TaughtSkill, taught_skill
from cvfd.daemon.machine import StateError, WorkstationMachine
from cvfd.daemon.motion_gate import MotionGate
from cvfd.daemon.notify import SystemdNotifier
from cvfd.daemon.protocol import Command
from cvfd.daemon.settings import CellConfig, DaemonConfig
from cvfd.daemon.slot_work import TaskTimer, parse_slot_key, slot_key
from cvfd.daemon.store import SLOT_EMPTY, SLOT_PLANTED, TASK_HARVEST, TASK_TRANSPLANT, Store, StoreError
from cvfd.errors import CommunicationError, CvfdError, DataError, PerceptionError
from cvfd.hal.factory import Devices
from cvfd.hal.protocols import Robot
from cvfd.panel import PanelSpec, SlotId, load_panel_spec
from cvfd.perception.look import look_at_slot
from cvfd.perception.panel_registration import PanelRegistrationConfig
from cvfd.perception.prior import ViewConfig, slot_prior
from cvfd.perception.segmenters import PerceptionConfig
from cvfd.perception.slot_contents import ContentsConfig
from cvfd.perception.types import Segmenter
from cvfd.planning.execute import GripperSettings
from cvfd.planning.moves import move_to_ready
from cvfd.planning.robot_model import PandaModel
from cvfd.planning.sclerp_rmrc import RmrcConfig
from cvfd.planning.timescale import TimeScalingConfig
from cvfd.screw.se3 import pose_to_json
from cvfd.skill.demo_io import read_demonstration, write_demonstration
from cvfd.skill.demonstration import TaskInstance, TaskKind
from cvfd.skill.skill import SkillConfig, learn_skill
from cvfd.skill.teach import demonstration_from_recording

log = logging.getLogger(__name__)

#: Store key: the cells of the sapling tray whose pod was taken since its refill (a JSON list).
TRAY_TAKEN = "sapling_tray_taken"
#: What a store from before kept instead: the count of cells taken, in order.
TRAY_NEXT_CELL = "sapling_tray_next_cell"

#: ``teacher(kind, slot_id, pod_cell)``: moves the arm in guiding mode (the simulated
#: farmer); None on a real cell, where a person guides the arm by hand.
Teacher = Callable[[str, SlotId, "int | None"], None]


@dataclass(frozen=True)
class WorkstationSettings:
    """Everything the daemon is configured with (the sections of the TOML file)."""

    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    cell: CellConfig = field(default_factory=CellConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    skill: SkillConfig = field(default_factory=SkillConfig)
    planning: RmrcConfig = field(default_factory=RmrcConfig)
    time_scaling: TimeScalingConfig = field(default_factory=TimeScalingConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    gripper: GripperSettings = field(default_factory=GripperSettings)
    observe: ContentsConfig = field(default_factory=ContentsConfig)
    mount_check: MountCheckConfig = field(default_factory=MountCheckConfig)
    panel_registration: PanelRegistrationConfig = field(default_factory=PanelRegistrationConfig)


@dataclass
class _Teach:
    kind: str
    panel_id: str
    spec_name: str
    slot_id: SlotId
    phase: str = "starting"
    stop: threading.Event = field(default_factory=threading.Event)


class Workstation:
    """The daemon. ``start()`` opens the store (recovering interrupted tasks), the bus
    and the threads; ``close()`` stops them. Without a bus (``bus=False``) commands go
    to :meth:`handle_command` directly (tests, tools)."""

    def __init__(self, settings: WorkstationSettings, devices: Devices, segmenter: Segmenter,
                 model: PandaModel | None = None, *, teacher: Teacher | None = None,
                 notifier: SystemdNotifier | None = None, clock: Callable[[], float] = time.time):
        self.settings = settings
        self.devices = devices
        self.model = model or PandaModel(finger_width_m=settings.gripper.approach_width_m)
        self.segmenter = segmenter
        self.teacher = teacher
        self.notifier = notifier or SystemdNotifier(environ={})
        self._clock = clock
        d = settings.daemon
        self.data_dir = Path(d.data_dir)
        self.machine = WorkstationMachine(max_retakes=d.max_retakes, grasp_retries=d.grasp_retries,
                                          push_retries=d.push_retries, on_estop=[self._stop_motion])
        self.machine.add_listener(self._on_change)
        self._estop_reason: str | None = None
        self._store: Store | None = None
        self._store_lock = threading.RLock()
        self._bus: Bus | None = None
        self._work: queue.Queue = queue.Queue()
        self.closing = threading.Event()
        self._up = threading.Event()  # start() is over: commands are served
        self._threads: list[threading.Thread] = []
        self._teach: _Teach | None = None
        self._executing = threading.Event()  # a command stream is running (or starting)
        self.estop_seen = threading.Event()  # set by the e-stop hook, cleared by reset
        #: The robot as the worker moves it: nothing starts once an e-stop is accepted.
        self.robot: Robot = MotionGate(devices.robot, self.estop_seen, self._executing)
        self._resumed = threading.Condition()
        self._skills: dict[int, TaughtSkill] = {}
        #: What a bus command causes that may wait (the store): never on zenoh's thread.
        self._side_effects = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cvfd-side-effects")
        self._specs: dict[str, PanelSpec] = {}
        self._last_error: str | None = None
        self._alerts: list[str] = []
        self._alerted_state_since: float | None = None
        self._state_since = clock()
        self._started = time.monotonic()
        self._seq = 0
        self._event_listeners: list[Callable[[dict], None]] = []
        #: The last check of the camera's mount (the event's fields), None before one.
        self.mount_check: dict | None = None
        self.panel_registration: dict | None = None
        #: Slots that need the farmer: (panel, "tube,slot") -> why (loaded at start).
        self._attention: dict[tuple[str, str], str] = {}
        #: The panel job's steps, on the worker thread.
        self.jobs = JobRunner(self)

    # ================================================================ lifecycle
    def start(self, bus: bool = True) -> "Workstation":
        """Open the store, the bus and the threads, then leave ``booting``; tell systemd.

        The bus opens first, so an e-stop is taken during start-up too; every other
        command is refused until the daemon is up. Start-up ends in ``idle``, or in
        ``estopped`` (or ``fault``) when that came meanwhile; either way the daemon is up
        and systemd is told READY. A start that fails closes what it opened and raises."""
        try:
            self._start(bus)
        except BaseException:
            self.close()
            raise
        return self

    def _start(self, bus: bool) -> None:
        d = self.settings.daemon
        Path(d.store_path).parent.mkdir(parents=True, exist_ok=True)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self._store = Store(d.store_path, clock=self._clock, check_same_thread=False)
        if bus:
            self._bus = Bus(self.settings.bus, self.handle_command, initial_status=self.status())
        with self._store_lock:
            interrupted = self.store.recover_interrupted()
            self._attention = {(r.panel_id, slot_key(r.slot_id)): r.note or "" for r in
                               self.store.slots_needing_attention()}
        for task in interrupted:
            msg = (f"task {task.id} ({task.kind} of panel {task.panel_id} slot {slot_key(task.slot_id)}) was "
                   f"interrupted by a restart: slot state unknown, not retried; check the slot by hand")
            log.warning(msg)
            self._last_error = msg
            self.publish_event({"event": "task_interrupted", "task_id": task.id, "panel_id": task.panel_id,
                                 "slot": list(task.slot_id), "kind": task.kind, "reason": task.outcome_reason})
        for target, name in ((self._worker, "cvfd-worker"), (self._watchdog, "cvfd-watchdog")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        try:
            self.machine.booted()
        except StateError:
            if self.machine.state not in ("estopped", "fault"):
                raise
            log.warning("start-up ended in %s (commanded while starting)", self.machine.state)
        self._up.set()
        self.notifier.ready(self._status_line())

    def wait_until_settled(self, timeout_s: float = 30.0) -> bool:
        """Wait until the worker has nothing queued and the robot is not moving (e.g.
        the return to ready after a panel) or ``timeout_s`` passed; True if settled."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._work.unfinished_tasks == 0 and not self._executing.is_set():
                return True
            time.sleep(0.02)
        return False

    def close(self) -> None:
        """Stop the threads (a running motion is stopped), close the bus and the store."""
        if self.closing.is_set():
            return
        self.closing.set()
        self.notifier.stopping()
        if self._executing.is_set() or self.jobs.task_running.is_set():
            self.devices.robot.stop()
        if self._teach is not None:
            self._teach.stop.set()
        with self._resumed:
            self._resumed.notify_all()
        for t in self._threads:
            t.join(timeout=30)
        self.jobs.close()
        if self._bus is not None:
            self._bus.close()
        self._side_effects.shutdown(wait=True)  # after the bus: no e-stop comes in any more
        with self._store_lock:
            if self._store is not None:
                self._store.close()
        self.notifier.close()

    def __enter__(self) -> "Workstation":
        return self

    def __exit__(self, *_exc: Any) -> None:
        self.close()

    @contextmanager
    def locked_store(self) -> Iterator[Store]:
        """The store, held for the block (the worker, the bus and the watchdog share it)."""
        with self._store_lock:
            yield self.store

    def clock(self) -> float:
        """Wall-clock time (Unix s) the daemon stamps its records with."""
        return self._clock()

    @property
    def store(self) -> Store:
        if self._store is None:
            raise StoreError("the workstation is not started")
        return self._store

    def add_event_listener(self, listener: Callable[[dict], None]) -> None:
        """Call ``listener(event)`` for every event the daemon publishes (in-process tools)."""
        self._event_listeners.append(listener)

    # ================================================================ commands
    def handle_command(self, command: Command) -> dict:
        """Answer one validated command (from the bus or a caller): a dict for the
        ``ok`` reply, or a typed error (:class:`CvfdError`) for the error reply. Quick:
        anything that moves the robot is queued for the worker."""
        name, args = command.name, command.args
        if name == "estop":
            return self._estop(args.get("reason"), args.get("payload_problem"))
        if not self._up.is_set() and name != "status":
            # Nothing else while the store is being recovered: a command that waited for
            # the store here would hold up zenoh's dispatch thread, and an e-stop behind it.
            raise StateError(f"{name!r}: the daemon is starting up (opening the store, recovering interrupted "
                             f"tasks); send it again once it is up", self.machine.state, name, ["estop", "status"])
        if name == "status":
            return {"status": self.status()}
        if name == "health":
            return self.health()
        if name == "slot_registry":
            return self._slot_registry(args["panel_id"])
        if name == "panel_arrival":
            return self._accept_panel(args)
        if name == "pause":
            out = self.machine.pause()
            return {"state": out.dest, "note": out.note or "paused"}
        if name == "resume":
            out = self.machine.resume()
            with self._resumed:
                self._resumed.notify_all()
            return {"state": out.dest, "note": out.note}
        if name == "abort":
            return self._abort()
        if name == "reset":
            return self._reset()
        if name == "recover":
            if self.machine.state != "fault":
                raise StateError(f"'recover' is for the fault state; the workstation is {self.machine.state!r}",
                                 self.machine.state, "recover")
            self._work.put(("recover",))
            return {"state": "fault", "note": "recovery queued: the robot's errors are cleared and it goes to ready"}
        if name == "tray_refilled":
            if self.machine.state != "idle":
                raise StateError(f"refill the sapling tray while idle, between panels; the workstation is "
                                 f"{self.machine.state!r}", self.machine.state, "tray_refilled")
            with self._store_lock:
                self.store.set_value(TRAY_TAKEN, [])
                self.store.log_event("tray_refilled", {"cells": self.settings.cell.n_pod_cells})
            return {"pods": self.settings.cell.n_pod_cells}
        if name == "teach_start":
            return self._accept_teach(args)
        if name == "slot_clear":
            return self._clear_slot(args)
        if name == "teach_stop":
            teach = self._teach
            if teach is None or self.machine.state != "teaching":
                raise StateError(f"no teach session is running (state {self.machine.state!r})",
                                 self.machine.state, "teach_stop")
            teach.stop.set()
            return {"note": "teach session stopping: the demonstration is saved and activated "
                            "(event demonstration_saved)"}
        raise DataError(f"command {name!r} is not handled by this daemon")

    def _spec(self, name: str) -> PanelSpec:
        if name not in self._specs:
            self._specs[name] = load_panel_spec(self.settings.daemon.panel_spec_path(name))
        return self._specs[name]

    def _taught(self, kind: str) -> tuple[TaughtSkill, ...]:
        """The kind's active demonstrations, the newest first, each learned once."""
        with self._store_lock:
            records = self.store.active_demonstrations(kind)
        if not records:
            raise DataError(f"no active {kind} demonstration: teach one (cvfd teach {kind}) or activate a "
                            f"registered one (cvfd demo activate ID)")
        for record in records:
            if record.id not in self._skills:
                self._skills[record.id] = taught_skill(record.id, read_demonstration(record.path),
                                                       self.settings.skill)
        return tuple(self._skills[r.id] for r in records)

    def _accept_panel(self, args: dict) -> dict:
        panel_id, kind = args["panel_id"], args["job"]
        if self.machine.state != "idle":
            raise StateError(f"a panel can only arrive while idle; the workstation is {self.machine.state!r}",
                             self.machine.state, "panel_arrived", self.machine.allowed_triggers())
        spec = self._spec(args["spec"])
        known = set(spec.slot_ids())
        asked = spec.slot_ids() if args["slots"] == "all" else [tuple(s) for s in args["slots"]]
        unknown = [list(s) for s in asked if s not in known]
        if unknown:
            raise DataError(f"panel_arrival: spec {spec.name!r} has no slot(s) {unknown[:10]}")
        if kind == TASK_HARVEST and args["slots"] == "all":
            asked = self._bottom_up(panel_id, asked)
        taught = self._taught(kind)
        with self._store_lock:
            self.store.panel_arrived(panel_id, args["spec"])
            states = {r.slot_id: r.state for r in self.store.slots(panel_id)}
            for sid in spec.slot_ids():
                if sid not in states:
                    self.store.set_slot(panel_id, sid, SLOT_EMPTY)
                    states[sid] = SLOT_EMPTY
            needed = SLOT_EMPTY if kind == TASK_TRANSPLANT else SLOT_PLANTED
            slots, excluded = [], {}
            for sid in asked:
                ok = self.store.can_transplant(panel_id, sid) if kind == TASK_TRANSPLANT else \
                    self.store.can_harvest(panel_id, sid)
                if ok:
                    slots.append(sid)
                elif states.get(sid) == needed:
                    excluded[slot_key(sid)] = "slot has a task that is not finished"
                else:
                    excluded[slot_key(sid)] = f"slot is {states.get(sid)!r}; a {kind} needs {needed!r}"
        with self.jobs.job_lock:
            self.jobs.new_job(panel_id, spec, kind, taught)
            try:
                out = self.machine.panel_arrived(panel_id, [slot_key(s) for s in slots])
            except CvfdError:
                self.jobs.job = None
                raise
        self._work.put(("job",))
        return {"state": out.dest, "panel_id": panel_id, "job": kind, "slots": [list(s) for s in slots],
                "excluded": excluded, "demonstration_id": taught[0].demonstration_id,
                "demonstration_ids": [t.demonstration_id for t in taught]}

    def _bottom_up(self, panel_id: str, slots: list[SlotId]) -> list[SlotId]:
        """Harvest order: lowest registered slot first, so that no plant is pulled out
        through the foliage of one below it."""
        with self._store_lock:
            z = {r.slot_id: (r.pose.translation[2] if r.pose is not None else np.inf)
                 for r in self.store.slots(panel_id)}
        return sorted(slots, key=lambda s: z.get(s, np.inf))

    def _accept_teach(self, args: dict) -> dict:
        kind = args["task"]
        missing = [k for k in ("slot", "panel_id", "spec") if k not in args]
        if missing:
            raise DataError(f"teach_start: give {missing}: the farmer teaches on a slot of the panel at the "
                            "workstation, and cvfd records that slot")
        spec = self._spec(args["spec"])
        sid = tuple(args["slot"])
        if sid not in set(spec.slot_ids()):
            raise DataError(f"teach_start: spec {spec.name!r} has no slot {list(sid)}")
        with self._store_lock:
            record = self.store.slot(args["panel_id"], sid) if self.store.panel(args["panel_id"]) else None
        state = record.state if record else SLOT_EMPTY
        if kind == TASK_TRANSPLANT and state != SLOT_EMPTY:
            raise DataError(f"teach_start: slot {list(sid)} of panel {args['panel_id']!r} is {state!r}; "
                            "a transplant is taught on an empty slot")
        if kind == TASK_HARVEST and (state != SLOT_PLANTED or record is None or record.pose is None):
            raise DataError(f"teach_start: slot {list(sid)} of panel {args['panel_id']!r} is {state!r}; a harvest "
                            "is taught on a planted slot whose pose cvfd registered")
        out = self.machine.teach_start()
        self._teach = _Teach(kind, args["panel_id"], args["spec"], sid)  # type: ignore[arg-type]
        self._work.put(("teach",))
        return {"state": out.dest, "note": f"teaching a {kind} on slot {list(sid)}: cvfd looks first, then "
                                           "guiding mode; send teach_stop when done"}

    def _abort(self) -> dict:
        if self.jobs.task_running.is_set() and self.machine.state == "job_executing":
            self.jobs.abort_requested = True
            return {"state": self.machine.state, "note": "abort queued: the panel is released when this motion ends"}
        out = self.machine.abort()
        with self._resumed:
            self._resumed.notify_all()
        return {"state": out.dest, "note": out.note}

    def _estop(self, reason: str | None, payload_problem: str | None) -> dict:
        """Stop first (the machine's hook), then record who asked and why."""
        out = self.machine.estop()
        self._estop_reason = reason
        text = f"e-stop ({reason})" if reason else "e-stop"
        log.warning("%s: every motion stopped (was %s)%s", text, out.source,
                    f"; payload: {payload_problem}" if payload_problem else "")
        self._last_error = text
        # Stored and published off this thread: the store may be busy (a long recovery at
        # start-up), and the bus's dispatch thread must never wait for it.
        event = {"event": "estop", "reason": reason, "payload_problem": payload_problem, "from_state": out.source}
        try:
            self._side_effects.submit(self.publish_event, event)
        except RuntimeError:  # closed: the e-stop stands, its record is only logged
            log.warning("e-stop event not stored: the daemon is closing (%s)", event)
        reply = {"state": out.dest, "note": "e-stopped: every motion stopped; send reset to continue",
                 "reason": reason}
        if payload_problem:
            reply["payload_problem"] = payload_problem
        return reply

    def _reset(self) -> dict:
        if self.machine.state != "estopped":
            raise StateError(f"'reset' leaves the e-stop; the workstation is {self.machine.state!r}",
                             self.machine.state, "reset", self.machine.allowed_triggers())
        self.devices.robot.recover()  # raises (typed) while a user stop is still engaged
        out = self.machine.reset()
        self.estop_seen.clear()
        self._work.put(("to_ready",))
        return {"state": out.dest, "note": "e-stop reset; the arm returns to ready"}

    def _clear_slot(self, args: dict) -> dict:
        """The farmer mended a slot that needed attention (or whose state was unknown)."""
        panel_id, sid, state = args["panel_id"], tuple(args["slot"]), args["state"]
        progress = self.machine.job
        if progress is not None and progress.panel == panel_id and progress.current == slot_key(sid):
            raise StateError(f"slot {list(sid)} of panel {panel_id!r} is being worked on; clear it after the job",
                             self.machine.state, "slot_clear")
        note = f"cleared by the farmer: {args.get('note') or 'no note'}"
        with self._store_lock:
            record = self.store.clear_slot(panel_id, sid, state, note)  # typed StoreError if not clearable
        self._attention.pop((panel_id, slot_key(sid)), None)
        self.publish_event({"event": "slot_cleared", "panel_id": panel_id, "slot": list(sid), "state": state,
                            "note": note})
        self.publish_status()
        return {"panel_id": panel_id, "slot": list(sid), "state": record.state, "note": record.note}

    def mount_checked(self, reading: dict) -> None:
        """The check of the camera's mount at a job's start (``level`` ok, alert, refuse
        or unchecked): kept in the status, published; past ``ok`` an alert."""
        self.mount_check = {**reading, "time": self._clock()}
        self.publish_event({"event": "mount_check", **reading})
        if reading["level"] != "ok":
            log.warning("mount check: %s", reading["message"])
            self.publish_event({"event": "alert", "kind": "mount_check", "state": self.machine.state,
                                "message": reading["message"]})
        self.publish_status()

    def panel_registered(self, panel_id: str, doc: dict) -> None:
        """The arriving panel's registration (``registered`` true with its shift, yaw and
        fit; false with ``check`` and ``message``): kept in the status, published; a
        panel refused or left unregistered raises an alert."""
        self.panel_registration = {"panel_id": panel_id, **doc, "time": self._clock()}
        self.publish_event({"event": "panel_registered", "panel_id": panel_id, **doc})
        if not doc["registered"]:
            if doc["check"] == "unregistered":  # a refusal is logged as the job's error
                log.warning("panel registration: %s", doc["message"])
            self.publish_event({"event": "alert", "kind": "panel_registration", "state": self.machine.state,
                                "message": doc["message"]})
        else:
            log.info("panel %s registered: %s", panel_id, doc)
        self.publish_status()

    def slot_needs_attention(self, panel_id: str, slot_id: SlotId, kind: str, reason: str, task_id: int) -> None:
        """A task's outcome was seen to fail (the job goes on): tell the farmer."""
        self._attention[(panel_id, slot_key(slot_id))] = reason
        log.warning("slot %s of panel %s needs attention after a %s: %s", slot_key(slot_id), panel_id, kind, reason)
        self.publish_event({"event": "slot_needs_attention", "panel_id": panel_id, "slot": list(slot_id),
                            "kind": kind, "task_id": task_id, "reason": reason,
                            "note": "look at the slot, mend it, then clear it (cvfd slot clear)"})

    def _slot_registry(self, panel_id: str) -> dict:
        with self._store_lock:
            panel = self.store.panel(panel_id)
            if panel is None:
                raise DataError(f"unknown panel {panel_id!r}")
            slots = self.store.slots(panel_id)
        return {"panel_id": panel_id, "spec": panel.spec_name, "slots": [
            {"slot": list(r.slot_id), "state": r.state, "quality": r.quality, "updated_at": r.updated_at,
             "note": r.note, "pose": None if r.pose is None else pose_to_json(r.pose)} for r in slots]}

    def health(self) -> dict:
        robot_ok, robot_msg = True, "answering"
        try:
            mode = self.devices.robot.state().mode.value
            robot_msg = f"mode {mode}"
        except CvfdError as e:
            robot_ok, robot_msg = False, str(e)
        with self._store_lock:
            integrity = self.store.integrity_check()
        return {"robot": {"ok": robot_ok, "detail": robot_msg},
                "camera": {"ok": self.jobs.camera_timeouts < self.settings.daemon.camera_timeouts_to_fault,
                           "consecutive_timeouts": self.jobs.camera_timeouts},
                "store": {"ok": integrity == ["ok"], "path": str(self.store.path), "detail": integrity[:3]},
                "worker_alive": all(t.is_alive() for t in self._threads), "state": self.machine.state}

    # ================================================================ status and events
    def status(self) -> dict:
        m = self.machine
        job = m.job
        self._seq += 1
        teach = self._teach
        return {
            "workstation": self.settings.bus.prefix, "state": m.state, "since": self._state_since,
            "panel": job.panel if job else None, "job": self.jobs.job.kind if (job and self.jobs.job) else None,
            "slot": list(parse_slot_key(job.current)) if job and job.current else None,
            "progress": {"done": len(job.done), "skipped": len(job.skipped), "total": len(job.slots)} if job else None,
            "pause_pending": m.pause_pending, "last_error": self._last_error, "alerts": list(self._alerts),
            "estop_reason": self._estop_reason if m.state == "estopped" else None,
            "needs_attention": len(self._attention), "mount_check": self.mount_check,
            "panel_registration": self.panel_registration,
            "counts": {**m.counters, "tasks_finished": self.jobs.tasks_finished},
            "teach": {"task": teach.kind, "slot": list(teach.slot_id), "phase": teach.phase} if teach else None,
            "time": self._clock(), "uptime_s": round(time.monotonic() - self._started, 3), "seq": self._seq,
        }

    def _status_line(self) -> str:
        s = self.status()
        line = f"{s['state']}"
        if s["panel"]:
            p = s["progress"]
            line += f" panel {s['panel']} ({s['job']}) {p['done']}/{p['total']} done, {p['skipped']} skipped"
        if s["last_error"]:
            line += f"; last error: {s['last_error'][:120]}"
        return line

    def publish_status(self) -> None:
        if self._bus is not None and not self.closing.is_set():
            try:
                self._bus.publish_status(self.status())
            except CvfdError:
                log.warning("status not published (bus closed)")
        self.notifier.status(self._status_line())

    def publish_event(self, event: dict) -> None:
        event = {"time": self._clock(), **event}
        if self._store is not None:
            with self._store_lock:
                try:
                    self.store.log_event(event.get("event", "event"), event)
                except CvfdError:
                    log.exception("event not stored")
        if self._bus is not None and not self.closing.is_set():
            try:
                self._bus.publish_event(event)
            except CvfdError:
                log.warning("event not published (bus closed)")
        for listener in list(self._event_listeners):
            try:
                listener(event)
            except Exception:  # noqa: BLE001
                log.exception("event listener failed")

    def _on_change(self, old: str, new: str, trigger: str) -> None:
        self._state_since = self._clock()
        if new not in ("fault", "estopped"):
            self._alerts.clear()
            self._alerted_state_since = None
        log.info("state %s -> %s (%s)", old, new, trigger)
        report = self.machine.last_report
        job_over = (old.startswith("job_") or old == "paused") and not (new.startswith("job_") or new == "paused")
        job = self.jobs.job
        if job_over and report is not None and job is not None and report.panel == job.panel_id:
            self._panel_done(report)
        self.publish_status()

    def _panel_done(self, report) -> None:
        with self.jobs.job_lock:
            job, self.jobs.job = self.jobs.job, None
        with self._store_lock:
            try:
                self.store.release_panel(report.panel)
            except CvfdError:
                log.exception("panel %s not released in the store", report.panel)
        self.publish_event({
            "event": "panel_done", "panel_id": report.panel, "job": job.kind if job else None,
            "ended_by": report.ended_by, "completed": report.completed, "done": list(report.done),
            "skipped": dict(report.skipped), "not_started": list(report.remaining),
            "interrupted": report.interrupted, "interrupted_step": report.interrupted_step,
            "needs_attention": sorted(k for (panel, k) in self._attention if panel == report.panel),
            "reason": None if report.completed else self._last_error})

    def error(self, message: str) -> None:
        self._last_error = message
        log.warning(message)

    # ================================================================ e-stop
    def _stop_motion(self) -> None:
        """The machine's e-stop hook (any thread): stop the robot now, and again until
        the execution that may be starting right now has returned."""
        robot = self.devices.robot
        self.estop_seen.set()  # before the machine's state changes: the worker reads this
        robot.stop()

        def keep_stopping() -> None:
            deadline = time.monotonic() + 2.0
            while self._executing.is_set() and time.monotonic() < deadline:
                robot.stop()
                time.sleep(0.0005)

        threading.Thread(target=keep_stopping, name="cvfd-estop", daemon=True).start()

    # ================================================================ watchdog
    def _watchdog(self) -> None:
        d = self.settings.daemon
        while not self.closing.wait(d.watchdog_period_s):
            try:
                self._check_devices()
                self._check_alerts()
                self.publish_status()
                if all(t.is_alive() for t in self._threads if t is not threading.current_thread()):
                    self.notifier.watchdog()
            except Exception:  # noqa: BLE001 - the watchdog must outlive any bug it meets
                log.exception("watchdog check failed")

    def _check_devices(self) -> None:
        if self.machine.state in ("fault", "estopped", "booting"):
            return
        try:
            self.devices.robot.state()
        except CommunicationError as e:
            self.device_fault(f"robot not answering: {e}")

    def device_fault(self, message: str) -> None:
        self.error(message)
        try:
            self.machine.robot_fault(message)
        except StateError:
            pass  # already in fault or e-stop
        self.publish_event({"event": "fault", "reason": message})

    def _check_alerts(self) -> None:
        state = self.machine.state
        if state not in ("fault", "estopped"):
            return
        since = self._state_since
        waited = self._clock() - since
        if waited >= self.settings.daemon.alert_after_s and self._alerted_state_since != since:
            self._alerted_state_since = since
            text = (f"in {state} for {waited:.0f} s (alert after {self.settings.daemon.alert_after_s:.0f} s): "
                    f"{self._last_error or 'no error recorded'}")
            self._alerts.append(text)
            log.error("ALERT %s", text)
            self.publish_event({"event": "alert", "state": state, "seconds": waited, "message": text})

    # ================================================================ worker
    def _worker(self) -> None:
        while not self.closing.is_set():
            try:
                item = self._work.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                {"job": self.jobs.run_job, "teach": self._run_teach, "recover": self._run_recover,
                 "to_ready": self.run_to_ready}[item[0]]()
            except Exception as e:  # noqa: BLE001 - a bug must not kill the daemon
                self._worker_failed(item[0], e)
            finally:
                self._work.task_done()

    def _worker_failed(self, what: str, e: Exception) -> None:
        log.error("worker: %s failed", what, exc_info=e)
        self.error(f"internal error in {what} ({type(e).__name__}: {e}); see the log")
        if self.machine.state not in ("fault", "estopped", "idle"):
            try:
                self.machine.robot_fault(self._last_error or "internal error")
            except StateError:
                pass

    def fire(self, trigger: Callable[..., Any], *args: Any) -> Any:
        """Fire a trigger from the worker; None if the machine moved on meanwhile
        (e-stop, abort, a fault from the watchdog)."""
        try:
            return trigger(*args)
        except StateError as e:
            log.info("worker: %s", e)
            return None

    def wait_runnable(self) -> str:
        """The machine's state once it is not paused (or the daemon closes)."""
        with self._resumed:
            while self.machine.state == "paused" and not self.closing.is_set():
                self._resumed.wait(0.2)
        return self.machine.state

    def to_ready(self) -> float:
        """Back out of the panel and move to the ready pose (through the e-stop gate);
        raises PlanningError or the robot's fault."""
        job = self.jobs.job or self.jobs.last_job  # after a job, its panel is still there
        return move_to_ready(self.robot, self.model, self.settings.time_scaling, self.settings.planning,
                             cell=job.cell if job is not None else None)

    def run_to_ready(self) -> None:
        try:
            self.to_ready()
        except CvfdError as e:
            self.error(f"could not return to the ready pose: {e}")

    def _run_recover(self) -> None:
        robot = self.robot
        try:
            robot.recover()
            self.to_ready()
            self.devices.gripper.move(self.devices.gripper.max_width_m)
        except CvfdError as e:
            self.error(f"recovery failed, operator needed: {e}")
            return
        self.jobs.camera_timeouts = 0
        self.fire(self.machine.recovered)

    # ---------------------------------------------------------------- the panel job
    def _taken_pod_cells(self) -> set[int]:
        """The sapling tray's cells whose pod was taken since the last refill (store
        lock held). A store from before the pods were chosen kept a count instead."""
        n = self.settings.cell.n_pod_cells
        taken = self.store.value(TRAY_TAKEN)
        if taken is None:
            return set(range(min(int(self.store.value(TRAY_NEXT_CELL, 0)), n)))
        return {int(c) for c in taken if isinstance(c, int) and 0 <= c < n}

    def pod_cells_left(self) -> list[int]:
        """The sapling tray's cells that still hold a pod, in the tray's order."""
        with self._store_lock:
            taken = self._taken_pod_cells()
        return [c for c in range(self.settings.cell.n_pod_cells) if c not in taken]

    def take_pod_cell(self, cell: int) -> None:
        """Book cell ``cell``'s pod as taken (before the grasp: after a crash a cell is
        skipped, never grasped twice)."""
        with self._store_lock:
            taken = self._taken_pod_cells()
            if cell in taken:
                raise DataError(f"the pod of sapling-tray cell {cell} was already taken")
            self.store.set_value(TRAY_TAKEN, sorted(taken | {int(cell)}))

    def next_pod_cell(self) -> int | None:
        """Take the first pod left in the tray (None when it is empty)."""
        left = self.pod_cells_left()
        if not left:
            return None
        self.take_pod_cell(left[0])
        return left[0]

    def robot_fault(self, fault: Exception, holding: bool) -> None:
        """A reflex or a lost link stops the job; recover where it is safe (nothing in
        the hand, the robot clears its error, the way to ready is free), else wait for
        the operator (``recover`` once the arm is clear)."""
        message = f"robot fault: {fault}"
        self.error(message)
        if self.fire(self.machine.robot_fault, message) is None:
            return
        self.publish_event({"event": "fault", "reason": message, "holding": holding})
        if self.estop_seen.is_set():
            return  # e-stopped meanwhile: nothing moves until reset
        if holding:
            self.error(f"{message.rstrip('.')}. Operator needed: the hand may hold a pod or a plant next to the panel; "
                        "free the arm by hand, then send recover")
            return
        try:
            self.devices.robot.recover()
            self.to_ready()
        except CvfdError as e:
            self.error(f"{message.rstrip('.')}. Automatic recovery failed ({e}); operator needed: free the arm, then "
                        "send recover")
            return
        self.fire(self.machine.recovered)

    # ---------------------------------------------------------------- teaching
    def _run_teach(self) -> None:
        teach = self._teach
        assert teach is not None
        event = None
        try:
            event = self._teach_session(teach)
        except CvfdError as e:
            self.error(f"teaching failed: {e}")
            event = {"event": "teach_failed", "task": teach.kind, "reason": str(e)}
            try:
                self.devices.robot.stop_guiding()
            except CvfdError:
                pass
        finally:
            self._teach = None
            self.fire(self.machine.teach_stop)
        # Published once the daemon is idle again: whoever waits for it may send the next command.
        if event is not None:
            self.publish_event(event)

    def _teach_session(self, teach: _Teach) -> dict:
        robot, cell = self.robot, self.settings.cell
        spec = self._spec(teach.spec_name)
        with self._store_lock:
            self.store.panel_arrived(teach.panel_id, teach.spec_name)
            for sid in spec.slot_ids():
                if self.store.slot(teach.panel_id, sid) is None:
                    self.store.set_slot(teach.panel_id, sid, SLOT_EMPTY)
        timer = TaskTimer(robot)
        pod_cell = None
        self.to_ready()
        if teach.kind == TASK_TRANSPLANT:
            teach.phase = "looking"
            self.publish_status()
            seen = look_at_slot(robot, self.devices.camera, self.model, slot_prior(spec, teach.slot_id),
                                self.segmenter, ViewConfig(distance_m=self.settings.perception.view_distance_m),
                                self.settings.planning, self.settings.time_scaling)
            if seen.estimate is None:
                raise PerceptionError(f"slot {list(teach.slot_id)} could not be seen: "
                                      f"{seen.refusals[-1] if seen.refusals else 'no view'}")
            T_slot = seen.estimate.T_base_slot
            with self._store_lock:
                self.store.set_slot(teach.panel_id, teach.slot_id, SLOT_EMPTY, T_slot, seen.estimate.quality)
            self.to_ready()
            pod_cell = self.next_pod_cell()
            if pod_cell is None:
                raise DataError("the sapling tray is empty: refill it, then send tray_refilled")
            objects = {"pod": cell.T_base_pod(pod_cell), "slot": T_slot}
        else:
            with self._store_lock:
                record = self.store.slot(teach.panel_id, teach.slot_id)
            assert record is not None, "the session's start recorded every slot of the spec"
            T_slot = record.pose
            objects = {"slot": T_slot, "tray": cell.T_base_collection_tray}
        teach.phase = "guiding"
        self.publish_status()
        robot.start_guiding()
        if self.teacher is not None:
            self.teacher(teach.kind, teach.slot_id, pod_cell)
            teach.phase = "guided"
            self.publish_status()
        while not teach.stop.wait(0.05):
            if self.machine.state != "teaching" or self.closing.is_set():
                break
        teach.phase = "saving"
        recording = robot.stop_guiding()
        if self.machine.state != "teaching" or self.closing.is_set():
            raise DataError(f"teaching ended in state {self.machine.state!r}: the demonstration is discarded")
        demo = demonstration_from_recording(
            recording.t, recording.q, recording.gripper_width_m, self.model, TaskInstance(objects),
            TaskKind(teach.kind), metadata={"source": "teach mode", "panel_id": teach.panel_id,
                                            "slot": list(teach.slot_id)})
        skill = learn_skill(demo, self.settings.skill)  # refuses a demonstration it cannot use
        folder = self.data_dir / "demonstrations"
        folder.mkdir(parents=True, exist_ok=True)
        path = write_demonstration(demo, folder / f"{teach.kind}_{time.strftime('%Y%m%dT%H%M%S')}_{os.getpid()}.mcap")
        with self._store_lock:
            demo_id = self.store.register_demonstration(teach.kind, path, activate=True)
            # The farmer's own task is a task on that slot like any other.
            task_id = self.store.begin_task(teach.panel_id, teach.slot_id, teach.kind, demo_id)
            self.store.finish_task(task_id, True, "taught by the farmer", timer.metrics(), [str(path)],
                                   pose=T_slot)
        self._skills[demo_id] = TaughtSkill(demo_id, skill, objects.get("slot"))
        return ({"event": "demonstration_saved", "demonstration_id": demo_id, "task": teach.kind,
                             "path": str(path), "duration_s": float(demo.duration),
                             "segments": skill.segmentation.n_segments, "panel_id": teach.panel_id,
                             "slot": list(teach.slot_id), "pod_cell": pod_cell})
