"""The simulated cell's people and machines around the daemon: conveyor, farmer, judge.

- :class:`SimConveyor` talks to the daemon over Zenoh exactly as the real conveyor's
  PLC gateway does (``docs/protocol.md``): it brings a panel (the simulated world's
  panel arrives, or the same panel comes back re-docked), sends ``panel_arrival`` and
  waits for the daemon's ``panel_done`` event; between visits it lets the plants grow.
- :class:`SimTeacher` is the farmer's hands in teach mode: the daemon switches the arm
  into guiding and records; the farmer pulls it through a transplant or a harvest.
- :class:`SimJudge` listens to the daemon's task results in-process and gives each the
  simulator's verdict from ground truth (the daemon never sees it).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from cvfd.bus.transport import BusClient, BusConfig, BusError
from cvfd.errors import CvfdError
from cvfd.cell.panel import SlotId
from sim_backend.judge import Verdict, judge_harvest, judge_transplant
from sim_backend.session import SimSession


class ConveyorError(CvfdError):
    """The daemon refused a panel or did not release it in time."""


class SimTeacher:
    """``teacher(kind, slot_id, pod_cell)`` for :class:`cvfd.daemon.workstation.Workstation`."""

    def __init__(self, session: SimSession, seed: int = 0):
        self.session = session
        self.seed = seed

    def __call__(self, kind: str, slot_id: SlotId, pod_cell: int | None) -> None:
        s = self.session
        farmer = s.farmer(seed=self.seed)
        if kind == "transplant":
            assert pod_cell is not None
            strokes = farmer.transplant_strokes(s.pod_pose(pod_cell), s.workcell.slot_pose(slot_id))
        else:
            strokes = farmer.harvest_strokes(s.workcell.slot_pose(slot_id), s.workcell.T_base_collection_tray)
        farmer.move_arm(s.robot, s.gripper, strokes)


@dataclass
class JudgedTask:
    """A daemon task result with the simulator's verdict beside it."""

    event: dict
    verdict: Verdict
    slot_error_m: float | None
    slot_error_rad: float | None

    @property
    def agrees(self) -> bool:
        """The daemon's belief (succeeded or not) is the judge's."""
        return bool(self.event["succeeded"]) == self.verdict.success


@dataclass
class SimJudge:
    """Verdicts on every task the daemon reports (hook it with
    ``workstation.add_event_listener(judge)``); runs on the daemon's worker thread, before
    the next task starts, so that it sees the world as the task left it."""

    session: SimSession
    judged: list[JudgedTask] = field(default_factory=list)
    #: The simulated clock (s) at a time of the daemon's robot clock (its metrics' ``robot_t0_s``, ...): the
    #: identity where the daemon drives the simulated arm directly; the emulated controller's mapping where it
    #: drives it through libfranka (whose clock runs on while the simulated one stands still).
    sim_time_of: Callable[[float], float] = float
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, event: dict) -> None:
        if event.get("event") != "task_result":
            return
        s = self.session
        sid = tuple(event["slot"])
        m = event["metrics"]
        t0 = self.sim_time_of(m["robot_t0_s"]) if "robot_t0_s" in m else -math.inf
        t1 = self.sim_time_of(m["robot_t1_s"]) if "robot_t1_s" in m else math.inf
        records = [r for r in s.robot.executions if t0 - 1e-9 <= r.t_start_s <= t1 + 1e-9]
        if event["kind"] == "transplant":
            pod = s.pod_name(int(m["pod_cell"])) if "pod_cell" in m else ""
            verdict = (
                judge_transplant(s.physics, sid, pod, records)
                if pod
                else Verdict(False, (), {"note": "no pod was taken"})
            )
        else:
            verdict = judge_harvest(s.physics, sid, records)
        err_m = err_rad = None
        if event.get("pose"):
            from cvfd.screw.se3 import pose_from_xyz_quat

            p = event["pose"]
            T_est = pose_from_xyz_quat([*p["position"], *p["quaternion"]], "estimated slot")
            E = T_est.inverse() * s.workcell.slot_pose(sid)
            err_m = float(np.linalg.norm(E.translation))
            err_rad = float(np.linalg.norm(pin.log3(E.rotation)))
        with self._lock:
            self.judged.append(JudgedTask(event, verdict, err_m, err_rad))


class SimConveyor:
    """Brings panels to the daemon over Zenoh (``bus``: where the daemon listens)."""

    def __init__(
        self,
        session: SimSession,
        bus: BusConfig,
        redock_position_m: float = 0.0005,
        redock_yaw_rad: float = math.radians(0.05),
        seed: int = 0,
    ):
        self.session = session
        # the daemon's listen endpoints, or the router it is a client of
        reach = list(bus.listen if bus.mode == "peer" else []) + list(bus.router_endpoints) + list(bus.connect)
        self.client = BusClient(BusConfig(prefix=bus.prefix, listen=[], connect=reach))
        self.redock_position_m = redock_position_m
        self.redock_yaw_rad = redock_yaw_rad
        self._rng = np.random.default_rng(seed + 17)
        self._events: list[dict] = []
        self._cond = threading.Condition()
        self.client.subscribe_events(self._on_event)

    def close(self) -> None:
        self.client.close()

    def _on_event(self, event: dict) -> None:
        with self._cond:
            self._events.append(event)
            self._cond.notify_all()

    def wait_event(self, match, timeout_s: float) -> dict:
        """The first event (since the conveyor started) for which ``match(event)``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for e in self._events:
                    if match(e):
                        self._events.remove(e)
                        return e
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ConveyorError(f"no matching event from the daemon within {timeout_s:.0f} s")
                self._cond.wait(min(left, 0.5))

    def request(self, name: str, payload: dict | None = None, timeout_s: float = 10.0) -> dict:
        reply = self.client.request(name, payload or {}, timeout_s=timeout_s)
        if not reply.get("ok"):
            raise ConveyorError(f"{name} refused: {reply.get('error')}")
        return reply

    def wait_daemon(self, timeout_s: float = 20.0) -> dict:
        """The daemon's status, once it answers."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                status = self.client.latest_status(timeout_s=1.0)
                if status is not None and status.get("state") != "booting":
                    return status
            except BusError:
                pass
            time.sleep(0.1)
        raise ConveyorError(f"the daemon did not answer within {timeout_s:.0f} s")

    # -- the panel's journey ----------------------------------------------------------
    def redock(self) -> None:
        """The panel comes back to the workstation: it docks within the dock's
        repeatability of where it stood."""
        dx, dy = self._rng.uniform(-self.redock_position_m, self.redock_position_m, 2)
        yaw = float(self._rng.uniform(-self.redock_yaw_rad, self.redock_yaw_rad))
        c = self.session.workcell.panel.T_base_panel.translation
        about = pin.SE3(np.eye(3), c) * pin.SE3(pin.utils.rotate("z", yaw), np.zeros(3)) * pin.SE3(np.eye(3), -c)
        self.session.workcell.redock(pin.SE3(np.eye(3), np.array([dx, dy, 0.0])) * about)

    def grow(self, growth: float = 1.0) -> int:
        """Weeks in the grow room: a plant grows from every pod seated in a slot.
        Returns how many plants there are."""
        wc, physics = self.session.workcell, self.session.physics
        for pod, sid in physics.seated.items():
            if sid not in wc.plants:
                wc.plant(sid, growth, pod_name=pod)
        wc.grow(growth)
        return len(wc.plants)

    def operator_frees_arm(self) -> list[str]:
        """What the operator does when the daemon asks for one: clear the robot's error,
        take whatever the hand holds away, put the arm at the ready pose by hand, and
        send ``recover``. Returns the names of the objects taken away."""
        from cvfd.planning.robot_model import Q_READY

        s = self.session
        held = list(s.gripper.held_objects())
        s.robot.recover()
        s.gripper.move(s.gripper.max_width_m)
        taken = [n for n in held if n in s.workcell.world.objects and n not in s.physics.seated]
        for name in taken:
            s.workcell.world.remove(name)
        s.robot.teleport(Q_READY)
        self.request("recover")
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            if (self.client.latest_status(timeout_s=1.0) or {}).get("state") == "idle":
                return taken
            time.sleep(0.05)
        raise ConveyorError("the daemon did not return to idle after recover")

    def run_panel(self, panel_id: str, spec: str, job: str, slots="all", timeout_s: float = 600.0) -> tuple[dict, dict]:
        """Announce the panel, wait for the daemon to release it. Returns the
        acceptance reply and the ``panel_done`` event."""
        reply = self.request("panel_arrival", {"panel_id": panel_id, "spec": spec, "job": job, "slots": slots})
        done = self.wait_event(lambda e: e.get("event") == "panel_done" and e.get("panel_id") == panel_id, timeout_s)
        return reply, done

    def teach(self, task: str, panel_id: str, spec: str, slot: SlotId, timeout_s: float = 120.0) -> dict:
        """Teach mode from the conveyor's side: start, wait until the farmer is done,
        stop; returns the ``demonstration_saved`` event."""
        self.request("teach_start", {"task": task, "panel_id": panel_id, "spec": spec, "slot": list(slot)})
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            status = self.client.latest_status(timeout_s=1.0) or {}
            teach = status.get("teach") or {}
            if teach.get("phase") == "guided":
                break
            if status.get("state") != "teaching":
                failed = self.wait_event(lambda e: e.get("event") in ("teach_failed", "demonstration_saved"), 5.0)
                raise ConveyorError(f"teaching failed: {failed.get('reason', failed)}")
            time.sleep(0.05)
        self.request("teach_stop")
        event = self.wait_event(lambda e: e.get("event") in ("demonstration_saved", "teach_failed"), timeout_s)
        if event["event"] != "demonstration_saved":
            raise ConveyorError(f"teaching failed: {event.get('reason')}")
        return event
