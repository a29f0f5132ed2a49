"""Helpers for tests/test_workstation.py: a simulated cell around one Workstation.

:class:`Cell` holds a fresh :class:`SimSession`, the daemon built on it, the events it
published (in-process listener) and waits with deadlines. :func:`teach_demonstration`
runs one real teach session (the simulated farmer in guiding mode) and returns the
demonstration file, so that other cells can register it in their own store instead of
teaching again (a fresh session's sapling tray is full, and a fresh store has
taken no pod: the first job takes pod 0).
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Iterable

from cvfd.config import load_config
from cvfd.bus.transport import BusClient, BusConfig, BusError
from cvfd.bus.protocol import Command
from cvfd.daemon.workstation import Workstation
from cvfd.hal.factory import Devices
from cvfd.hal.sim_conditions import SimConditions
from cvfd.perception.segmenters import build_segmenter
from cvfd.wiring.conveyor import SimTeacher
from sim_backend.faults import FaultInjection
from sim_backend.session import SimSession

SPEC = "default"
PANEL = "P1"
#: Slots that transplant fine on seed 0 (the teach uses (1, 2)).
GOOD_SLOTS = ((1, 1), (1, 3), (0, 2))
TEACH_SLOT = (1, 2)

_CFG = load_config()


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(pred: Callable[[], Any], timeout_s: float, what: str, period_s: float = 0.005) -> Any:
    """``pred()``'s first truthy value within ``timeout_s``; AssertionError naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = pred()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout_s:.1f} s waiting for {what}")
        time.sleep(period_s)


class Cell:
    """A fresh simulated session with a started Workstation (close it!)."""

    def __init__(
        self,
        tmp: Path,
        *,
        faults: FaultInjection | None = None,
        demo_path: str | None = None,
        conditions: SimConditions = SimConditions(),
        seed: int = 0,
        mount_check: bool = True,
        bus: bool = False,
        teacher: bool = False,
        real_time_factor: float | None = None,
        prefix: str = "cvf/test/ws",
        router: str | None = None,
        registration: dict | None = None,
        **daemon: Any,
    ):
        tmp = Path(tmp)
        tmp.mkdir(parents=True, exist_ok=True)
        st = _CFG
        daemon = {"watchdog_period_s": 0.1, "save_captures": False, **daemon}
        st = replace(st, daemon=replace(st.daemon, store_path=str(tmp / "store.sqlite"), data_dir=str(tmp), **daemon))
        if not mount_check:  # a cell without the fixed board
            st = replace(st, mount_check=replace(st.mount_check, enabled=False))
        if registration:  # [panel_registration] options
            st = replace(st, panel_registration=replace(st.panel_registration, **registration))
        self.endpoint: str | None = None
        if bus and router is not None:  # a client of the farm's router
            self.endpoint = router
            st = replace(st, zenoh=BusConfig(prefix=prefix, mode="client", router_endpoints=[router], heartbeat_s=0.1))
        elif bus:
            self.endpoint = f"tcp/127.0.0.1:{free_port()}"
            st = replace(st, zenoh=BusConfig(prefix=prefix, listen=[self.endpoint], heartbeat_s=0.1))
        self.settings = st
        self.session = SimSession.build(
            seed=seed, faults=faults, real_time_factor=real_time_factor, conditions=conditions
        )
        s = self.session
        self.devices = Devices(s.robot, s.gripper, s.camera, s)
        self.events: list[dict] = []
        self._cond = threading.Condition()
        self.ws = Workstation(
            st, self.devices, build_segmenter(_CFG.perception), s.model, teacher=SimTeacher(s) if teacher else None
        )
        self.ws.add_event_listener(self._on_event)
        self._clients: list[BusClient] = []
        self.ws.start(bus=bus)
        if demo_path is not None:
            self.ws.store.register_demonstration("transplant", demo_path)

    # -- commands and waits ------------------------------------------------------
    def cmd(self, name: str, **args: Any) -> dict:
        return self.ws.handle_command(Command(name, args))

    def arrive(self, slots: Iterable, panel_id: str = PANEL) -> dict:
        return self.cmd(
            "panel_arrival", panel_id=panel_id, spec=SPEC, job="transplant", slots=[tuple(s) for s in slots]
        )

    def _on_event(self, event: dict) -> None:
        with self._cond:
            self.events.append(event)
            self._cond.notify_all()

    def of(self, kind: str) -> list[dict]:
        with self._cond:
            return [e for e in self.events if e.get("event") == kind]

    def mark(self) -> int:
        """The number of events so far: pass it as ``since`` to wait for a later one."""
        with self._cond:
            return len(self.events)

    def wait_event(
        self, kind: str, timeout_s: float = 20.0, match: Callable[[dict], bool] = lambda e: True, since: int = 0
    ) -> dict:
        """The first event ``kind`` (from the ``since``-th on) that ``match``es."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for e in self.events[since:]:
                    if e.get("event") == kind and match(e):
                        return e
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(
                        f"no {kind!r} event within {timeout_s:.0f} s; state {self.ws.machine.state!r}, "
                        f"events {[e.get('event') for e in self.events]}, last_error {self.ws.status()['last_error']!r}"
                    )
                self._cond.wait(min(left, 0.1))

    def wait_state(self, *states: str, timeout_s: float = 20.0) -> str:
        return wait_until(
            lambda: self.ws.machine.state if self.ws.machine.state in states else None,
            timeout_s,
            f"state in {states} (now {self.ws.machine.state!r}, last_error {self.ws.status()['last_error']!r})",
        )

    def run_panel(self, slots: Iterable, panel_id: str = PANEL, timeout_s: float = 30.0) -> tuple[dict, dict]:
        since = self.mark()
        reply = self.arrive(slots, panel_id)
        done = self.wait_event("panel_done", timeout_s, lambda e: e["panel_id"] == panel_id, since=since)
        self.wait_state("idle", "fault", "estopped", timeout_s=10.0)
        return reply, done

    def on_state(self, callback: Callable[[str, str, str], None]) -> None:
        """A machine listener: runs on the thread that fired (the worker, for job steps),
        before that thread goes on: e.g. on entering ``job_executing``, before the motion."""
        self.ws.machine.add_listener(callback)

    def pace_task_motions(self, factor: float) -> None:
        """Pace the arm to the wall clock (``factor`` times real speed) only while the
        machine is in ``job_executing`` (the task motion), as fast as possible otherwise."""
        robot = self.session.robot

        def listener(old: str, new: str, trigger: str) -> None:
            if new == "job_executing":
                robot.config = replace(robot.config, real_time_factor=factor)
            elif old == "job_executing":
                robot.config = replace(robot.config, real_time_factor=None)

        self.on_state(listener)

    # -- bus -----------------------------------------------------------------------
    def client(self) -> BusClient:
        assert self.endpoint is not None, "the cell has no bus"
        c = BusClient(BusConfig(prefix=self.settings.zenoh.prefix, listen=[], connect=[self.endpoint]))
        self._clients.append(c)

        def reached() -> bool:
            try:
                return c.request("status", {}, timeout_s=0.5).get("ok") is True
            except BusError:
                return False

        wait_until(reached, 10.0, "the bus client reaching the daemon", period_s=0.05)
        return c

    def close(self) -> None:
        for c in self._clients:
            c.close()
        self._clients.clear()
        self.ws.close()


def teach_demonstration(tmp: Path, timeout_s: float = 60.0) -> tuple[str, dict, Cell]:
    """Teach a transplant on :data:`TEACH_SLOT` with the simulated farmer; returns the
    demonstration file, the ``demonstration_saved`` event and the (open) cell."""
    cell = Cell(tmp, teacher=True)
    try:
        cell.cmd("teach_start", task="transplant", panel_id=PANEL, spec=SPEC, slot=TEACH_SLOT)
        wait_until(
            lambda: (cell.ws.status()["teach"] or {}).get("phase") == "guided" or cell.ws.machine.state != "teaching",
            timeout_s,
            "the farmer's guiding to end",
        )
        assert cell.ws.machine.state == "teaching", (
            f"teaching ended early: {cell.of('teach_failed')} {cell.ws.status()['last_error']}"
        )
        cell.cmd("teach_stop")
        saved = cell.wait_event("demonstration_saved", timeout_s)
        cell.wait_state("idle", timeout_s=10.0)
    except BaseException:
        cell.close()
        raise
    return saved["path"], saved, cell
