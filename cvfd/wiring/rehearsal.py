"""The rehearsal before a real cell: the daemon in a process of its own, through the real driver stack.

``cvfd sim --franka`` runs the simulated cell (world, conveyor, farmer, judge) and the emulated Franka controller
(:mod:`sim_backend.franka_emulator`) in its own process, and the daemon in a child process whose ``[hal]`` is the
rehearsal cell: ``robot = gripper = "franka"`` through panda-python and libfranka to the emulator on loopback, the
camera and the farmer over the emulator's cell link (:mod:`cvfd.hal.sim_link`). Two processes because libfranka
holds Python's GIL while it waits on its controller: an emulator in the same interpreter would never answer.

:class:`DaemonProcess` has what ``cvfd sim`` uses of an in-process :class:`~cvfd.daemon.workstation.Workstation`:
event listeners (fed from the bus), the store (the same file, opened here for reading), settling and closing.
"""

from __future__ import annotations

import multiprocessing
import threading
import time
from collections.abc import Callable
from dataclasses import replace

from cvfd.bus.transport import BusClient, BusConfig
from cvfd.daemon.settings import CvfdConfig
from cvfd.daemon.store import Store
from cvfd.errors import CommunicationError

#: How long (s) the child may take to build its devices and start.
START_TIMEOUT_S = 120.0
#: How long (s) a close waits for the child to stop by itself.
STOP_TIMEOUT_S = 30.0


def rehearsal_config(config: CvfdConfig, host: str, cell_port: int) -> CvfdConfig:
    """``config`` with the rehearsal's devices: the arm and the hand at ``host`` (the emulated controller), the
    camera and the farmer at ``host:cell_port``."""
    hal = replace(
        config.hal,
        robot="franka",
        gripper="franka",
        camera="sim-link",
        sim_link_address=f"{host}:{cell_port}",
        franka=replace(config.hal.franka, robot_ip=host),
    )
    return replace(config, hal=hal)


def _run_daemon(config: CvfdConfig, started, stop, failed) -> None:
    """The child: build the daemon of ``config``, start it, run until ``stop`` is set."""
    from cvfd.wiring.workstation import build_workstation

    try:
        ws = build_workstation(config)
        ws.start()
    except Exception as e:  # noqa: BLE001 - reported to the parent, which raises it
        failed.put(f"{type(e).__name__}: {e}")
        return
    started.set()
    try:
        stop.wait()
        ws.wait_until_settled()
    finally:
        ws.close()


class DaemonProcess:
    """The daemon of ``config`` in a child process (module doc). ``start()`` returns once it is up."""

    def __init__(self, config: CvfdConfig):
        self.config = config
        context = multiprocessing.get_context("spawn")  # a fresh interpreter: no threads or sockets inherited
        self._started, self._stop, self._failed = context.Event(), context.Event(), context.Queue()
        self._process = context.Process(
            target=_run_daemon, args=(config, self._started, self._stop, self._failed), name="cvfd-daemon", daemon=True
        )
        self._listeners: list[Callable[[dict], None]] = []
        self._bus: BusClient | None = None
        self._store: Store | None = None
        self._lock = threading.Lock()

    def add_event_listener(self, listener: Callable[[dict], None]) -> None:
        self._listeners.append(listener)

    def _on_event(self, event: dict) -> None:
        with self._lock:  # one event at a time, in order, as the in-process daemon calls its listeners
            for listener in self._listeners:
                listener(event)

    def start(self) -> DaemonProcess:
        bus = self.config.zenoh
        reach = list(bus.listen if bus.mode == "peer" else []) + list(bus.router_endpoints) + list(bus.connect)
        self._process.start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self._started.wait(0.2):
            if not self._failed.empty():
                raise CommunicationError(f"the daemon process did not start: {self._failed.get()}")
            if not self._process.is_alive() or time.monotonic() > deadline:
                raise CommunicationError(f"the daemon process did not start (exit code {self._process.exitcode})")
        self._bus = BusClient(BusConfig(prefix=bus.prefix, listen=[], connect=reach))
        self._bus.subscribe_events(self._on_event)
        return self

    @property
    def store(self) -> Store:
        """The daemon's store, opened here (the daemon writes it; SQLite's WAL lets this process read)."""
        if self._store is None:
            self._store = Store(self.config.daemon.store_path)
        return self._store

    def wait_until_settled(self, timeout_s: float = 30.0) -> bool:
        """Until the daemon reports a state that is not busy with a motion (idle, or stopped), or ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self._bus is not None:
            status = self._bus.latest_status(timeout_s=1.0) or {}
            if status.get("state") in ("idle", "estopped", "fault"):
                return True
            time.sleep(0.1)
        return False

    def close(self) -> None:
        self._stop.set()
        self._process.join(STOP_TIMEOUT_S)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(5.0)
        if self._bus is not None:
            self._bus.close()
        if self._store is not None:
            self._store.close()
