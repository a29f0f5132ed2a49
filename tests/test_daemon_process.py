"""The daemon as a real process (`cvfd run`): kill -9 in the middle of a motion, restart.

The simulated arm is paced to the wall clock (4x real speed) so that the kill lands
while a transplant is executing. After the restart the store is intact, the
interrupted task is `unknown` and so is its slot, nothing is planted twice, and the
job goes on with the other slots.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path


from cvfd.bus.transport import BusClient, BusConfig, BusError
from cvfd.daemon.store import Store

PREFIX = "cvf/test/kill9"


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(pred, timeout_s: float, what: str, proc=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the daemon exited ({proc.returncode}) while waiting for {what}")
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def _status(client):
    try:
        return client.latest_status(timeout_s=0.5) or {}
    except BusError:
        return {}


def _start(config: Path, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "cvfd", "--config", str(config), "run"],
        stdout=subprocess.DEVNULL,
        stderr=log.open("ab"),
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def _ok(reply: dict) -> dict:
    assert reply.get("ok"), reply
    return reply


def test_kill_minus_9_during_execution_then_restart_continues_safely(tmp_path):
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    store_path = tmp_path / "cvfd.sqlite"
    config = tmp_path / "cvfd.toml"
    config.write_text(f"""
[hal]
sim_real_time_factor = 4.0
[daemon]
store_path = "{store_path}"
data_dir = "{tmp_path}"
watchdog_period_s = 0.2
save_captures = false
[zenoh]
prefix = "{PREFIX}"
listen = ["{endpoint}"]
heartbeat_s = 0.2
""")
    log = tmp_path / "daemon.log"
    proc = _start(config, log)
    client = BusClient(BusConfig(prefix=PREFIX, listen=[], connect=[endpoint]))
    try:
        _wait(lambda: _status(client).get("state") == "idle", 90, "the daemon to be idle", proc)
        _ok(
            client.request(
                "teach_start", {"task": "transplant", "panel_id": "P1", "spec": "default", "slot": [1, 2]}, timeout_s=5
            )
        )
        _wait(lambda: (_status(client).get("teach") or {}).get("phase") == "guided", 90, "the farmer", proc)
        _ok(client.request("teach_stop", timeout_s=5))
        _wait(lambda: _status(client).get("state") == "idle", 30, "the demonstration to be saved", proc)

        _ok(
            client.request(
                "panel_arrival",
                {"panel_id": "P1", "spec": "default", "job": "transplant", "slots": [[0, 0], [0, 1], [0, 2]]},
                timeout_s=5,
            )
        )
        _wait(
            lambda: (lambda s: s.get("state") == "job_executing" and s.get("slot") == [0, 1])(_status(client)),
            90,
            "the second transplant's motion",
            proc,
        )
        time.sleep(0.3)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        assert proc.returncode == -signal.SIGKILL

        with Store(store_path) as store:  # what the dead daemon left: committed, consistent
            assert store.integrity_check() == ["ok"]
            tasks = {t.slot_id: t for t in store.tasks("P1") if t.outcome_reason != "taught by the farmer"}
            assert tasks[(0, 0)].status == "succeeded"
            assert tasks[(0, 1)].status == "running"  # intent committed before the motion
            assert (0, 2) not in tasks

        proc = _start(config, log)
        status = _wait(
            lambda: (lambda s: s if s.get("state") == "idle" else None)(_status(client)),
            90,
            "the restarted daemon",
            proc,
        )
        assert "interrupted" in (status.get("last_error") or "")
        with Store(store_path) as store:
            assert store.task(tasks[(0, 1)].id).status == "unknown"
            assert store.slot("P1", (0, 1)).state == "unknown"
            assert store.slot("P1", (0, 0)).state == "planted"

        reply = _ok(
            client.request(
                "panel_arrival",
                {"panel_id": "P1", "spec": "default", "job": "transplant", "slots": [[0, 0], [0, 1], [0, 2]]},
                timeout_s=5,
            )
        )
        assert reply["slots"] == [[0, 2]]
        assert "'unknown'" in reply["excluded"]["0,1"] and "'planted'" in reply["excluded"]["0,0"]
        _wait(lambda: _status(client).get("state") == "idle", 90, "the job to end", proc)
        with Store(store_path) as store:
            assert store.slot("P1", (0, 2)).state == "planted"
            for sid in ((0, 0), (0, 1), (0, 2), (1, 2)):
                planted = [h for h in store.slot_history("P1", sid) if h.state == "planted"]
                assert len(planted) <= 1, f"slot {sid} planted twice: {planted}"
            assert [e for e in store.events() if e.kind == "task_interrupted"]
    finally:
        client.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
    assert proc.returncode == 0, log.read_text()[-3000:]  # SIGTERM: a clean stop
