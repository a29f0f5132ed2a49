"""Start-up is atomic with respect to commands (issue 14.2).

The bus opens before the store's interrupted tasks are recovered, so an e-stop is taken
during start-up too; every other command is refused until the daemon is up. An e-stop
while booting ends in a consistent daemon: up, e-stopped, ready for systemd, stopping on
SIGTERM. Tested in-process with a start held open deliberately, and as a real
``cvfd run`` process whose start is widened by 1,500 interrupted tasks in its store.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from cvfd.config import load_config
from cvfd.bus.transport import BusClient, BusConfig, BusError
from cvfd.daemon.notify import SystemdNotifier
from cvfd.daemon.store import Store
from cvfd.daemon.workstation import Workstation
from cvfd.hal.factory import Devices
from cvfd.perception.segmenters import build_segmenter
from dataclasses import replace
from sim_backend.session import SimSession
from workstation_fixtures import free_port, wait_until

pytestmark = pytest.mark.timeout(120)


class NotifySocket:
    """A Unix datagram socket standing in for systemd's $NOTIFY_SOCKET."""

    def __init__(self, path: Path):
        self.path = str(path)
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind(self.path)
        self._sock.settimeout(0.05)
        self.messages: list[str] = []

    def poll(self) -> list[str]:
        while True:
            try:
                self.messages.append(self._sock.recv(65536).decode())
            except (socket.timeout, BlockingIOError):
                return self.messages

    def ready(self) -> bool:
        return any("READY=1" in m.split("\n") for m in self.poll())

    def close(self) -> None:
        self._sock.close()


def _status(client: BusClient) -> dict:
    try:
        return client.latest_status(timeout_s=0.5) or {}
    except BusError:
        return {}


@pytest.fixture
def held_start(tmp_path, monkeypatch):
    """A Workstation whose start is held inside the store's recovery until released:
    ``(ws, client, notify, release, started)``; ``started`` holds the start's outcome."""
    entered, release = threading.Event(), threading.Event()
    recover = Store.recover_interrupted

    def slow_recovery(self):
        entered.set()
        assert release.wait(30), "the test never released the start"
        return recover(self)

    monkeypatch.setattr(Store, "recover_interrupted", slow_recovery)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    st = load_config()
    st = replace(
        st,
        daemon=replace(
            st.daemon,
            store_path=str(tmp_path / "store.sqlite"),
            data_dir=str(tmp_path),
            watchdog_period_s=0.1,
            save_captures=False,
        ),
        zenoh=BusConfig(prefix=f"cvf/test/boot{os.getpid()}", listen=[endpoint], heartbeat_s=0.1),
    )
    session = SimSession.build(seed=0)
    notify = NotifySocket(tmp_path / "notify")
    ws = Workstation(
        st,
        Devices(session.robot, session.gripper, session.camera, session),
        build_segmenter(load_config().perception),
        session.model,
        notifier=SystemdNotifier({"NOTIFY_SOCKET": notify.path}),
    )
    started: dict = {}

    def start() -> None:
        try:
            ws.start()
            started["ok"] = True
        except BaseException as e:  # noqa: BLE001 - reported by the test
            started["error"] = e

    thread = threading.Thread(target=start, daemon=True)
    thread.start()
    assert entered.wait(30), "the start never reached the store's recovery"
    client = BusClient(BusConfig(prefix=st.zenoh.prefix, listen=[], connect=[endpoint]))
    try:
        wait_until(lambda: _status(client).get("state") == "booting", 10, "the booting daemon's status")
        yield ws, client, notify, release, started, thread, session
    finally:
        release.set()
        thread.join(30)
        client.close()
        ws.close()
        notify.close()


def test_estop_while_booting_ends_up_estopped_and_ready(held_start):
    ws, client, notify, release, started, thread, session = held_start
    assert not notify.ready()
    reply = client.request("estop", {"reason": "boot test"}, timeout_s=5)
    assert reply["ok"] is True and reply["state"] == "estopped" and reply["reason"] == "boot test", reply
    # nothing else is taken while the daemon starts, and the refusal says why
    for name, payload in [
        ("panel_arrival", {"panel_id": "P1", "spec": "default", "job": "transplant", "slots": "all"}),
        ("reset", {}),
        ("health", {}),
        ("teach_start", {"task": "transplant"}),
        ("slot_registry", {"panel_id": "P1"}),
    ]:
        r = client.request(name, payload, timeout_s=5)
        assert r["ok"] is False and r["error"]["code"] == "StateError" and "starting up" in r["error"]["message"], (
            name,
            r,
        )
    release.set()
    thread.join(30)
    assert started.get("ok") is True, started.get("error")
    assert ws.machine.state == "estopped"
    wait_until(notify.ready, 5, "READY=1 on the notify socket")
    status = client.request("status", {}, timeout_s=5)["status"]
    assert status["state"] == "estopped" and status["estop_reason"] == "boot test"
    assert [e for e in ws.store.events() if e.kind == "estop"][0].payload["reason"] == "boot test"
    assert all(t.is_alive() for t in ws._threads)
    reply = client.request("reset", {}, timeout_s=5)
    assert reply["ok"] is True and reply["state"] == "idle", reply
    wait_until(lambda: ws.machine.state == "idle" and ws.wait_until_settled(0.1), 20, "idle after the reset")


def test_commands_wait_for_the_start_then_are_served(held_start):
    ws, client, notify, release, started, thread, _ = held_start
    r = client.request("tray_refilled", {}, timeout_s=5)
    assert r["ok"] is False and "starting up" in r["error"]["message"]
    release.set()
    thread.join(30)
    assert started.get("ok") is True and ws.machine.state == "idle"
    assert client.request("tray_refilled", {}, timeout_s=5)["ok"] is True
    assert notify.ready()


def test_a_failed_start_closes_what_it_opened(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    st = load_config()
    st = replace(
        st,
        daemon=replace(st.daemon, store_path=str(tmp_path / "store.sqlite"), data_dir=str(tmp_path)),
        zenoh=BusConfig(prefix="cvf/test/failstart", listen=[endpoint]),
    )
    session = SimSession.build(seed=0)
    blocker = socket.socket(socket.AF_INET, socket.SOCK_STREAM)  # the bus's port is taken
    blocker.bind(("127.0.0.1", int(endpoint.rsplit(":", 1)[1])))
    blocker.listen(1)
    ws = Workstation(
        st,
        Devices(session.robot, session.gripper, session.camera, session),
        build_segmenter(load_config().perception),
        session.model,
    )
    try:
        with pytest.raises(BusError):
            ws.start()
    finally:
        blocker.close()
    assert ws._threads == []  # nothing was left running
    assert ws.store._conn is None  # the store it had opened is closed
    ws.close()  # idempotent


# ------------------------------------------------------------------ the real process
def _fill_store(path: Path, n: int) -> None:
    with Store(path) as store:
        store.panel_arrived("P1", "default")
        for i in range(n):
            sid = (i // 50, i % 50)
            store.set_slot("P1", sid, "empty")
            store.task_running(store.begin_task("P1", sid, "transplant", None))


@pytest.mark.slow
def test_cvfd_run_estopped_while_booting_is_up_ready_and_stops_on_sigterm(tmp_path):
    """The reported case: 1,500 tasks left ``running`` widen the start; an e-stop lands in
    it. The daemon must come up e-stopped, tell systemd READY, log "daemon up", keep
    refusing motion until reset, and stop on SIGTERM with status 0."""
    store_path = tmp_path / "cvfd.sqlite"
    _fill_store(store_path, 1500)
    listen, client_endpoint = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    prefix = f"cvf/test/bootproc{os.getpid()}"
    config = tmp_path / "cvfd.toml"
    config.write_text(f"""
[daemon]
store_path = "{store_path}"
data_dir = "{tmp_path}"
save_captures = false
[zenoh]
prefix = "{prefix}"
listen = ["{listen}"]
connect = ["{client_endpoint}"]
heartbeat_s = 0.2
""")
    notify = NotifySocket(tmp_path / "notify")
    # The client listens and the daemon connects to it: the link is up as soon as the
    # daemon's session opens, at the very start of its boot.
    client = BusClient(BusConfig(prefix=prefix, listen=[client_endpoint]))
    log = tmp_path / "daemon.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cvfd", "--config", str(config), "run"],
        stdout=subprocess.DEVNULL,
        stderr=log.open("wb"),
        env={**os.environ, "PYTHONUNBUFFERED": "1", "NOTIFY_SOCKET": notify.path},
    )
    try:

        def booting() -> bool:
            assert proc.poll() is None, log.read_text()[-2000:]
            return _status(client).get("state") == "booting"

        wait_until(booting, 90, "the daemon's status while booting", period_s=0.01)
        reply = client.request("estop", {}, timeout_s=5)
        assert reply["ok"] is True and reply["state"] == "estopped", reply
        assert not notify.ready(), "READY before the start was over"
        wait_until(notify.ready, 60, "READY=1 from the e-stopped daemon")
        wait_until(lambda: "daemon up (estopped)" in log.read_text(), 10, "the 'daemon up' log line")
        assert _status(client).get("state") == "estopped"
        r = client.request(
            "panel_arrival", {"panel_id": "P2", "spec": "default", "job": "transplant", "slots": "all"}, timeout_s=5
        )
        assert r["ok"] is False and r["error"]["code"] == "StateError"
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
    finally:
        client.close()
        notify.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, log.read_text()[-3000:]
    with Store(store_path) as store:
        assert not [t for t in store.tasks("P1") if t.status == "running"]
        assert [e for e in store.events() if e.kind == "estop"]
