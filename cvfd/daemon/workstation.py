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
this class is their host (:class:`~cvfd.daemon.job_host.JobHost`): the store, the
events, faults, the way to the ready pose.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator


from cvfd.bus.transport import Bus
from cvfd.daemon.commands import WorkstationCommands
from cvfd.daemon.job_runner import JobRunner
from cvfd.daemon.task_planning import TaughtSkill
from cvfd.daemon.teaching import Teacher, TeachSession, run_teach_session
from cvfd.daemon.machine import StateError, WorkstationMachine
from cvfd.daemon.motion_gate import MotionGate
from cvfd.daemon.task_log import MotionRecorder
from cvfd.daemon.notify import SystemdNotifier
from cvfd.daemon.sapling_tray import SaplingTray
from cvfd.daemon.settings import CvfdConfig
from cvfd.daemon.slot_work import parse_slot_key, slot_key
from cvfd.daemon.store import Store, StoreError
from cvfd.errors import CommunicationError, CvfdError
from cvfd.hal.factory import Devices
from cvfd.hal.protocols import Robot
from cvfd.cell.panel import PanelSpec, SlotId, load_panel_spec
from cvfd.perception.types import Segmenter
from cvfd.planning.moves import move_to_ready
from cvfd.planning.robot_model import PandaModel

log = logging.getLogger(__name__)


class Workstation(WorkstationCommands):
    """The daemon. ``start()`` opens the store (recovering interrupted tasks), the bus
    and the threads; ``close()`` stops them. Without a bus (``bus=False``) commands go
    to :meth:`handle_command` directly (tests, tools)."""

    def __init__(
        self,
        settings: CvfdConfig,
        devices: Devices,
        segmenter: Segmenter,
        model: PandaModel | None = None,
        *,
        teacher: Teacher | None = None,
        notifier: SystemdNotifier | None = None,
        clock: Callable[[], float] = time.time,
    ):
        self.settings = settings
        self.devices = devices
        self.model = model or PandaModel(finger_width_m=settings.gripper.approach_width_m)
        self.segmenter = segmenter
        self.teacher = teacher
        self.notifier = notifier or SystemdNotifier(environ={})
        self._clock = clock
        d = settings.daemon
        self.data_dir = Path(d.data_dir)
        self.machine = WorkstationMachine(
            max_retakes=d.max_retakes,
            grasp_retries=d.grasp_retries,
            push_retries=d.push_retries,
            on_estop=[self._stop_motion],
        )
        self.machine.add_listener(self._on_change)
        self._estop_reason: str | None = None
        self._store: Store | None = None
        self._store_lock = threading.RLock()
        self._bus: Bus | None = None
        self._work: queue.Queue = queue.Queue()
        self.closing = threading.Event()
        self._up = threading.Event()  # start() is over: commands are served
        self._threads: list[threading.Thread] = []
        self._teach: TeachSession | None = None
        self._executing = threading.Event()  # a command stream is running (or starting)
        self.estop_seen = threading.Event()  # set by the e-stop hook, cleared by reset
        #: The robot as the worker moves it: nothing starts once an e-stop is accepted.
        self.motions = MotionRecorder() if settings.daemon.task_logs else None
        self.robot: Robot = MotionGate(devices.robot, self.estop_seen, self._executing, self.motions)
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
        #: The sapling tray's pods, booked in the store.
        self.tray = SaplingTray(self.locked_store, settings.cell.n_pod_cells)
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
            self._bus = Bus(self.settings.zenoh, self.handle_command, initial_status=self.status())
        with self._store_lock:
            interrupted = self.store.recover_interrupted()
            self._attention = {
                (r.panel_id, slot_key(r.slot_id)): r.note or "" for r in self.store.slots_needing_attention()
            }
        for task in interrupted:
            msg = (
                f"task {task.id} ({task.kind} of panel {task.panel_id} slot {slot_key(task.slot_id)}) was "
                f"interrupted by a restart: slot state unknown, not retried; check the slot by hand"
            )
            log.warning(msg)
            self._last_error = msg
            self.publish_event(
                {
                    "event": "task_interrupted",
                    "task_id": task.id,
                    "panel_id": task.panel_id,
                    "slot": list(task.slot_id),
                    "kind": task.kind,
                    "reason": task.outcome_reason,
                }
            )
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

    def mount_checked(self, reading: dict) -> None:
        """The check of the camera's mount at a job's start (``level`` ok, alert, refuse
        or unchecked): kept in the status, published; past ``ok`` an alert."""
        self.mount_check = {**reading, "time": self._clock()}
        self.publish_event({"event": "mount_check", **reading})
        if reading["level"] != "ok":
            log.warning("mount check: %s", reading["message"])
            self.publish_event(
                {"event": "alert", "kind": "mount_check", "state": self.machine.state, "message": reading["message"]}
            )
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
            self.publish_event(
                {"event": "alert", "kind": "panel_registration", "state": self.machine.state, "message": doc["message"]}
            )
        else:
            log.info("panel %s registered: %s", panel_id, doc)
        self.publish_status()

    def slot_needs_attention(self, panel_id: str, slot_id: SlotId, kind: str, reason: str, task_id: int) -> None:
        """A task's outcome was seen to fail (the job goes on): tell the farmer."""
        self._attention[(panel_id, slot_key(slot_id))] = reason
        log.warning("slot %s of panel %s needs attention after a %s: %s", slot_key(slot_id), panel_id, kind, reason)
        self.publish_event(
            {
                "event": "slot_needs_attention",
                "panel_id": panel_id,
                "slot": list(slot_id),
                "kind": kind,
                "task_id": task_id,
                "reason": reason,
                "note": "look at the slot, mend it, then clear it (cvfd slot clear)",
            }
        )

    def spec(self, name: str) -> PanelSpec:
        """The panel spec ``name`` (from ``[daemon] panels_dir``), read once."""
        if name not in self._specs:
            self._specs[name] = load_panel_spec(self.settings.daemon.panel_spec_path(name))
        return self._specs[name]

    # ================================================================ status and events
    def status(self) -> dict:
        m = self.machine
        job = m.job
        self._seq += 1
        teach = self._teach
        return {
            "workstation": self.settings.zenoh.prefix,
            "state": m.state,
            "since": self._state_since,
            "panel": job.panel if job else None,
            "job": self.jobs.job.kind if (job and self.jobs.job) else None,
            "slot": list(parse_slot_key(job.current)) if job and job.current else None,
            "progress": {"done": len(job.done), "skipped": len(job.skipped), "total": len(job.slots)} if job else None,
            "pause_pending": m.pause_pending,
            "last_error": self._last_error,
            "alerts": list(self._alerts),
            "estop_reason": self._estop_reason if m.state == "estopped" else None,
            "needs_attention": len(self._attention),
            "mount_check": self.mount_check,
            "panel_registration": self.panel_registration,
            "counts": {**m.counters, "tasks_finished": self.jobs.tasks_finished},
            "teach": {"task": teach.kind, "slot": list(teach.slot_id), "phase": teach.phase} if teach else None,
            "time": self._clock(),
            "uptime_s": round(time.monotonic() - self._started, 3),
            "seq": self._seq,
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
        self.publish_event(
            {
                "event": "panel_done",
                "panel_id": report.panel,
                "job": job.kind if job else None,
                "ended_by": report.ended_by,
                "completed": report.completed,
                "done": list(report.done),
                "skipped": dict(report.skipped),
                "not_started": list(report.remaining),
                "interrupted": report.interrupted,
                "interrupted_step": report.interrupted_step,
                "needs_attention": sorted(k for (panel, k) in self._attention if panel == report.panel),
                "reason": None if report.completed else self._last_error,
            }
        )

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
            text = (
                f"in {state} for {waited:.0f} s (alert after {self.settings.daemon.alert_after_s:.0f} s): "
                f"{self._last_error or 'no error recorded'}"
            )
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
                {
                    "job": self.jobs.run_job,
                    "teach": self._run_teach,
                    "recover": self._run_recover,
                    "to_ready": self.run_to_ready,
                }[item[0]]()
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
        return move_to_ready(
            self.robot,
            self.model,
            self.settings.time_scaling,
            self.settings.planning,
            cell=job.cell if job is not None else None,
        )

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
            self.error(
                f"{message.rstrip('.')}. Operator needed: the hand may hold a pod or a plant next to the panel; "
                "free the arm by hand, then send recover"
            )
            return
        try:
            self.devices.robot.recover()
            self.to_ready()
        except CvfdError as e:
            self.error(
                f"{message.rstrip('.')}. Automatic recovery failed ({e}); operator needed: free the arm, then "
                "send recover"
            )
            return
        self.fire(self.machine.recovered)

    # ---------------------------------------------------------------- teaching
    def _run_teach(self) -> None:
        teach = self._teach
        assert teach is not None
        event = None
        try:
            taught, event = run_teach_session(self, teach)
            self._skills[taught.demonstration_id] = taught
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
