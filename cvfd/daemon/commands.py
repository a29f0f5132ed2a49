"""The workstation's commands: what each bus command (``cvfd.bus.protocol``) does.

:class:`WorkstationCommands` is the part of :class:`~cvfd.daemon.workstation.Workstation`
that answers commands: :meth:`handle_command` validates against the machine's state and
the store, fires the trigger, queues whatever moves the robot for the worker thread, and
replies at once. It runs on the bus's thread: it never waits for the robot, and an
e-stop is taken first, whatever the state (start-up included).
"""

from __future__ import annotations

import logging
import queue
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

import numpy as np

from cvfd.bus.protocol import Command
from cvfd.cell.panel import PanelSpec, SlotId
import cvfd.daemon.queries as queries
from cvfd.daemon.machine import StateError, WorkstationMachine
from cvfd.daemon.sapling_tray import SaplingTray
from cvfd.daemon.settings import CvfdConfig
from cvfd.daemon.slot_work import slot_key
from cvfd.daemon.store import SLOT_EMPTY, SLOT_PLANTED, Store
from cvfd.daemon.task_planning import TaughtSkill, taught_skill
from cvfd.daemon.teaching import TeachSession, check_teach_start
from cvfd.errors import CvfdError, DataError
from cvfd.hal.factory import Devices
from cvfd.screw.se3 import pose_to_json
from cvfd.skill.demo_io import read_demonstration
from cvfd.skill.demonstration import TaskKind

if TYPE_CHECKING:
    from cvfd.daemon.job_runner import JobRunner

log = logging.getLogger("cvfd.daemon.workstation")

#: Tasks a ``tasks`` command lists when it names no ``limit``.
DEFAULT_TASKS_LISTED = 50


class WorkstationCommands:
    """The commands of the workstation (a mixin of
    :class:`~cvfd.daemon.workstation.Workstation`, which owns the state declared here)."""

    settings: CvfdConfig
    devices: Devices
    machine: WorkstationMachine
    jobs: JobRunner
    tray: SaplingTray
    estop_seen: threading.Event
    _store_lock: threading.RLock
    _work: queue.Queue
    _resumed: threading.Condition
    _skills: dict[int, TaughtSkill]
    _teach: TeachSession | None
    _up: threading.Event
    _side_effects: ThreadPoolExecutor
    _estop_reason: str | None
    _last_error: str | None
    _attention: dict[tuple[str, str], str]
    _threads: list[threading.Thread]

    if TYPE_CHECKING:  # the workstation's own, used here

        @property
        def store(self) -> Store: ...
        def spec(self, name: str) -> PanelSpec: ...
        def status(self) -> dict: ...
        def publish_event(self, event: dict) -> None: ...
        def publish_status(self) -> None: ...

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
            raise StateError(
                f"{name!r}: the daemon is starting up (opening the store, recovering interrupted "
                f"tasks); send it again once it is up",
                self.machine.state,
                name,
                ["estop", "status"],
            )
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
                raise StateError(
                    f"'recover' is for the fault state; the workstation is {self.machine.state!r}",
                    self.machine.state,
                    "recover",
                )
            self._work.put(("recover",))
            return {"state": "fault", "note": "recovery queued: the robot's errors are cleared and it goes to ready"}
        if name == "tray_refilled":
            if self.machine.state != "idle":
                raise StateError(
                    f"refill the sapling tray while idle, between panels; the workstation is {self.machine.state!r}",
                    self.machine.state,
                    "tray_refilled",
                )
            self.tray.refill()
            return {"pods": self.settings.cell.n_pod_cells}
        if name == "teach_start":
            return self._accept_teach(args)
        if name == "slot_clear":
            return self._clear_slot(args)
        if name == "teach_stop":
            teach = self._teach
            if teach is None or self.machine.state != "teaching":
                raise StateError(
                    f"no teach session is running (state {self.machine.state!r})", self.machine.state, "teach_stop"
                )
            teach.stop.set()
            return {
                "note": "teach session stopping: the demonstration is saved and activated (event demonstration_saved)"
            }
        if name in ("demonstrations", "tasks", "task_evidence"):
            with self._store_lock:
                if name == "demonstrations":
                    return queries.demonstrations(self.store)
                if name == "tasks":
                    return queries.tasks(self.store, args.get("limit", DEFAULT_TASKS_LISTED), args.get("panel_id"))
                return queries.task_evidence(self.store, args["task_id"])
        if name == "demonstration_activate":
            return self._activate(args["demonstration_id"], args.get("alongside", False))
        raise DataError(f"command {name!r} is not handled by this daemon")

    def _taught(self, kind: str) -> tuple[TaughtSkill, ...]:
        """The kind's active demonstrations, the newest first, each learned once."""
        with self._store_lock:
            records = self.store.active_demonstrations(kind)
        if not records:
            raise DataError(
                f"no active {kind} demonstration: teach one (cvfd teach {kind}) or activate a "
                f"registered one (cvfd demo activate ID)"
            )
        for record in records:
            if record.id not in self._skills:
                self._skills[record.id] = taught_skill(record.id, read_demonstration(record.path), self.settings.skill)
        return tuple(self._skills[r.id] for r in records)

    def health(self) -> dict:
        """The ``health`` reply: the robot, the camera, the store, the worker threads."""
        robot_ok, robot_msg = True, "answering"
        try:
            mode = self.devices.robot.state().mode.value
            robot_msg = f"mode {mode}"
        except CvfdError as e:
            robot_ok, robot_msg = False, str(e)
        with self._store_lock:
            integrity = self.store.integrity_check()
        return {
            "robot": {"ok": robot_ok, "detail": robot_msg},
            "camera": {
                "ok": self.jobs.camera_timeouts < self.settings.daemon.camera_timeouts_to_fault,
                "consecutive_timeouts": self.jobs.camera_timeouts,
            },
            "store": {"ok": integrity == ["ok"], "path": str(self.store.path), "detail": integrity[:3]},
            "worker_alive": all(t.is_alive() for t in self._threads),
            "state": self.machine.state,
        }

    def _activate(self, demonstration_id: int, alongside: bool) -> dict:
        """Make a registered demonstration the active one of its kind (or one more, with
        ``alongside``); between panels only, so that a job plans with what it started with."""
        if self.machine.state != "idle":
            raise StateError(
                f"activate a demonstration while idle, between panels; the workstation is {self.machine.state!r}",
                self.machine.state,
                "demonstration_activate",
            )
        with self._store_lock:
            self.store.activate_demonstration(demonstration_id, alongside=alongside)  # StoreError if unknown
            record = next(r for r in self.store.demonstrations() if r.id == demonstration_id)
            active = [r.id for r in self.store.active_demonstrations(record.kind)]
        event = {"event": "demonstration_activated", "demonstration_id": demonstration_id, "kind": record.kind}
        self.publish_event({**event, "active_ids": active})
        return {**queries.demonstration_row(record), "active": True, "active_ids": active}

    def _accept_panel(self, args: dict) -> dict:
        panel_id, kind = args["panel_id"], args["job"]
        if self.machine.state != "idle":
            raise StateError(
                f"a panel can only arrive while idle; the workstation is {self.machine.state!r}",
                self.machine.state,
                "panel_arrived",
                self.machine.allowed_triggers(),
            )
        spec = self.spec(args["spec"])
        known = set(spec.slot_ids())
        asked = spec.slot_ids() if args["slots"] == "all" else [tuple(s) for s in args["slots"]]
        unknown = [list(s) for s in asked if s not in known]
        if unknown:
            raise DataError(f"panel_arrival: spec {spec.name!r} has no slot(s) {unknown[:10]}")
        if kind == TaskKind.HARVEST and args["slots"] == "all":
            asked = self._bottom_up(panel_id, asked)
        taught = self._taught(kind)
        with self._store_lock:
            self.store.panel_arrived(panel_id, args["spec"])
            states = {r.slot_id: r.state for r in self.store.slots(panel_id)}
            for sid in spec.slot_ids():
                if sid not in states:
                    self.store.set_slot(panel_id, sid, SLOT_EMPTY)
                    states[sid] = SLOT_EMPTY
            needed = SLOT_EMPTY if kind == TaskKind.TRANSPLANT else SLOT_PLANTED
            slots, excluded = [], {}
            for sid in asked:
                ok = (
                    self.store.can_transplant(panel_id, sid)
                    if kind == TaskKind.TRANSPLANT
                    else self.store.can_harvest(panel_id, sid)
                )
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
        return {
            "state": out.dest,
            "panel_id": panel_id,
            "job": kind,
            "slots": [list(s) for s in slots],
            "excluded": excluded,
            "demonstration_id": taught[0].demonstration_id,
            "demonstration_ids": [t.demonstration_id for t in taught],
        }

    def _bottom_up(self, panel_id: str, slots: list[SlotId]) -> list[SlotId]:
        """Harvest order: lowest registered slot first, so that no plant is pulled out
        through the foliage of one below it."""
        with self._store_lock:
            z = {
                r.slot_id: (r.pose.translation[2] if r.pose is not None else np.inf) for r in self.store.slots(panel_id)
            }
        return sorted(slots, key=lambda s: z.get(s, np.inf))

    def _accept_teach(self, args: dict) -> dict:
        kind = args["task"]
        missing = [k for k in ("slot", "panel_id", "spec") if k not in args]
        if missing:
            raise DataError(
                f"teach_start: give {missing}: the farmer teaches on a slot of the panel at the "
                "workstation, and cvfd records that slot"
            )
        spec = self.spec(args["spec"])
        tube, slot = args["slot"]  # a pair the protocol checked (a list from an in-process caller)
        sid: SlotId = (tube, slot)
        with self._store_lock:
            record = self.store.slot(args["panel_id"], sid) if self.store.panel(args["panel_id"]) else None
        check_teach_start(kind, args["panel_id"], spec, sid, record)
        out = self.machine.teach_start()
        self._teach = TeachSession(kind, args["panel_id"], args["spec"], sid)
        self._work.put(("teach",))
        return {
            "state": out.dest,
            "note": f"teaching a {kind} on slot {list(sid)}: cvfd looks first, then "
            "guiding mode; send teach_stop when done",
        }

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
        log.warning(
            "%s: every motion stopped (was %s)%s",
            text,
            out.source,
            f"; payload: {payload_problem}" if payload_problem else "",
        )
        self._last_error = text
        # Stored and published off this thread: the store may be busy (a long recovery at
        # start-up), and the bus's dispatch thread must never wait for it.
        event = {"event": "estop", "reason": reason, "payload_problem": payload_problem, "from_state": out.source}
        try:
            self._side_effects.submit(self.publish_event, event)
        except RuntimeError:  # closed: the e-stop stands, its record is only logged
            log.warning("e-stop event not stored: the daemon is closing (%s)", event)
        reply = {"state": out.dest, "note": "e-stopped: every motion stopped; send reset to continue", "reason": reason}
        if payload_problem:
            reply["payload_problem"] = payload_problem
        return reply

    def _reset(self) -> dict:
        if self.machine.state != "estopped":
            raise StateError(
                f"'reset' leaves the e-stop; the workstation is {self.machine.state!r}",
                self.machine.state,
                "reset",
                self.machine.allowed_triggers(),
            )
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
            raise StateError(
                f"slot {list(sid)} of panel {panel_id!r} is being worked on; clear it after the job",
                self.machine.state,
                "slot_clear",
            )
        note = f"cleared by the farmer: {args.get('note') or 'no note'}"
        with self._store_lock:
            record = self.store.clear_slot(panel_id, sid, state, note)  # typed StoreError if not clearable
        self._attention.pop((panel_id, slot_key(sid)), None)
        self.publish_event(
            {"event": "slot_cleared", "panel_id": panel_id, "slot": list(sid), "state": state, "note": note}
        )
        self.publish_status()
        return {"panel_id": panel_id, "slot": list(sid), "state": record.state, "note": record.note}

    def _slot_registry(self, panel_id: str) -> dict:
        with self._store_lock:
            panel = self.store.panel(panel_id)
            if panel is None:
                raise DataError(f"unknown panel {panel_id!r}")
            slots = self.store.slots(panel_id)
        return {
            "panel_id": panel_id,
            "spec": panel.spec_name,
            "slots": [
                {
                    "slot": list(r.slot_id),
                    "state": r.state,
                    "quality": r.quality,
                    "updated_at": r.updated_at,
                    "note": r.note,
                    "pose": None if r.pose is None else pose_to_json(r.pose),
                }
                for r in slots
            ],
        }
