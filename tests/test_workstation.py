"""The workstation daemon on the simulated cell: injected faults, malformed commands over
the real Zenoh bus, e-stop during a motion, pause / resume / abort, the watchdog.

One real teach session (the simulated farmer in guiding mode) runs once per module; every
other test gets a fresh :class:`SimSession` (faults are per session) and a fresh store in
which that demonstration file is registered (see ``workstation_fixtures``). Every wait
has a deadline and says what it waited for.
"""

from __future__ import annotations

import json
import os
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from cvfd.daemon.store import OPEN_STATUSES
from cvfd.errors import CommunicationError
from cvfd.hal.types import RobotMode
from sim_backend.camera import CameraFaults
from sim_backend.faults import FaultInjection
from workstation_fixtures import GOOD_SLOTS, PANEL, SPEC, TEACH_SLOT, Cell, wait_until

pytestmark = pytest.mark.timeout(120)

S1, S2, S3 = GOOD_SLOTS  # (1, 1), (1, 3), (0, 2)


def key(sid) -> str:
    return f"{sid[0]},{sid[1]}"


# =================================================================== fixtures
def store_tasks(cell: Cell, sid) -> list:
    return [t for t in cell.ws.store.tasks(PANEL) if t.slot_id == tuple(sid)]


def slot_state(cell: Cell, sid) -> str:
    rec = cell.ws.store.slot(PANEL, tuple(sid))
    return rec.state if rec else None


# =================================================================== teaching
def test_teach_saves_and_activates_the_demonstration(taught):
    saved = taught["saved"]
    assert taught["state"] == "idle"
    assert saved["task"] == "transplant" and saved["slot"] == list(TEACH_SLOT) and saved["pod_cell"] == 0
    assert saved["segments"] >= 3 and saved["duration_s"] > 5.0
    assert os.path.isfile(saved["path"])
    # on the wall clock of its teaching: the file's timeline is today, not 1970
    from cvfd.skill.demo_io import read_demonstration

    demo = read_demonstration(saved["path"])
    assert abs(demo.metadata["recorded_at_unix_s"] - time.time()) < 3600.0
    # its key poses as cvfd segmented it, for Foxglove's 3D view: one more than the segments
    keys = demo.metadata["key_pose_indices"]
    assert len(keys) == saved["segments"] + 1 and keys[0] == 0 and keys[-1] == demo.n_samples - 1
    assert taught["active"].id == saved["demonstration_id"]
    # the farmer's own task is a task on that slot like any other; the pod is taken from the tray
    assert [(t.status, t.outcome_reason) for t in taught["tasks"]] == [("succeeded", "taught by the farmer")]
    assert taught["slot"].state == "planted" and taught["slot"].pose is not None
    assert taught["tray_taken"] == [0]
    assert TEACH_SLOT in taught["seated"].values()
    # the farmer's grasp goes through the gripper (grasp call 0 of the teach session), so
    # in a fresh session the first job grasp is call 0
    assert taught["grasp_calls"] == 1


# =================================================================== injected faults
def test_dropped_frames_camera_silent_faults_then_recover_returns_to_idle(make_cell):
    """Dropped frames and a silent camera are the same thing to the daemon: after
    ``camera_timeouts_to_fault`` frames in a row never came, it faults naming the camera."""
    c = make_cell()
    assert c.settings.daemon.camera_timeouts_to_fault == 3
    c.session.camera.set_faults(CameraFaults(drop_probability=1.0))
    n_exec = len(c.session.robot.executions)
    _, done = c.run_panel([S1, S2])
    assert c.ws.machine.state == "fault"
    status = c.ws.status()
    assert "camera not answering" in status["last_error"] and "3 frames in a row" in status["last_error"]
    fault = c.wait_event("fault", 5)
    assert "camera" in fault["reason"] and len(c.of("fault")) == 1
    assert done["ended_by"] == "robot_fault" and not done["completed"]
    assert done["interrupted"] == key(S1) and done["interrupted_step"] == "capturing"
    assert done["not_started"] == [key(S2)] and done["done"] == []
    health = c.ws.health()
    assert health["camera"]["ok"] is False and health["camera"]["consecutive_timeouts"] == 3
    # nothing planted, no task begun, no pod taken for the interrupted slot
    assert slot_state(c, S1) == "empty" and store_tasks(c, S1) == []
    assert c.ws.tray.cells_left()[0] == 0  # the first pod still there
    assert not c.of("task_result")
    assert all(r.kind == "execute" for r in c.session.robot.executions[n_exec:])  # only view moves
    # still faulted until the operator clears it
    time.sleep(0.3)
    assert c.ws.machine.state == "fault"
    c.session.camera.set_faults(CameraFaults())
    reply = c.cmd("recover")
    assert reply["state"] == "fault" and "queued" in reply["note"]
    c.wait_state("idle", timeout_s=10)
    assert c.ws.health()["camera"] == {"ok": True, "consecutive_timeouts": 0}
    # and it works again
    _, done = c.run_panel([S2])
    assert done["ended_by"] == "job_done" and done["done"] == [key(S2)]
    assert slot_state(c, S2) == "planted"


def test_depth_hole_at_slot_retakes_then_skips_and_job_continues(make_cell):
    c = make_cell()
    centre = tuple(float(v) for v in c.session.workcell.slot_pose(S1).translation)
    other = c.session.workcell.slot_pose(S2).translation
    assert np.linalg.norm(other - np.array(centre)) > 0.1  # the hole does not reach the next slot
    c.session.camera.set_faults(CameraFaults(depth_holes=((centre, 0.03),)))
    max_retakes = c.settings.daemon.max_retakes
    seen_retakes: list[int] = []
    c.on_state(
        lambda o, n, t: (
            seen_retakes.append(c.ws.machine.counters["retakes"])
            if (n == "job_ready" and o.startswith("job_"))
            else None
        )
    )
    _, done = c.run_panel([S1, S2])
    assert done["ended_by"] == "job_done" and done["completed"]
    assert list(done["skipped"]) == [key(S1)]
    reason = done["skipped"][key(S1)]
    assert reason.startswith(f"perception refused after {max_retakes} retake(s)"), reason
    assert done["done"] == [key(S2)]
    # the retakes of the holed slot: every view (1 + max_retakes) was refused
    assert seen_retakes and seen_retakes[0] == max_retakes
    assert c.ws.status()["counts"]["retakes"] >= max_retakes
    assert c.ws.status()["counts"]["slots_skipped"] == 1
    # nothing attempted on the skipped slot; the next one planted with the first pod
    assert store_tasks(c, S1) == [] and slot_state(c, S1) == "empty"
    assert [t.status for t in store_tasks(c, S2)] == ["succeeded"] and slot_state(c, S2) == "planted"
    assert c.ws.store.value("sapling_tray_taken") == [0]
    assert c.ws.machine.state == "idle"


def _block_pod_cell(c: Cell, blocked: int) -> None:
    """cvfd's tray model gets a stray object right where the fingers close on the pod of
    cell ``blocked`` (a pocket edge broken off, say): that pod cannot be picked."""
    from cvfd.planning.cell_model import CellModel, box

    cell_cfg = replace(c.ws.settings.cell)  # this cell's own copy: the settings are shared
    tray_model = cell_cfg.tray_model

    def with_stray(model, taking, left=None):
        m = tray_model(model, taking, left)
        if taking != blocked:
            return m
        stray = box("stray object", cell_cfg.T_base_pod(blocked).translation + [0.0, 0.016, -0.01], [0.01, 0.006, 0.02])
        return CellModel(m.model, [*m.obstacles, stray], m.config, held_may_touch=m.held_may_touch)

    object.__setattr__(cell_cfg, "tray_model", with_stray)  # the settings are frozen
    object.__setattr__(c.ws.settings, "cell", cell_cfg)
    assert c.ws.jobs.settings.cell is cell_cfg


def test_a_pod_the_fingers_cannot_reach_is_left_and_the_next_one_planted(make_cell):
    c = make_cell()
    _block_pod_cell(c, 0)
    _, done = c.run_panel([S1])
    assert done["ended_by"] == "job_done" and done["done"] == [key(S1)], done
    tasks = store_tasks(c, S1)
    assert [t.status for t in tasks] == ["succeeded"] and tasks[0].metrics["pod_cell"] == 1
    assert c.ws.store.value("sapling_tray_taken") == [1]
    assert c.ws.tray.cells_left()[:2] == [0, 2]  # the pod left behind stays booked as there


def test_with_no_other_pod_to_try_the_slot_is_refused_with_the_reason(make_cell):
    c = make_cell(pod_alternatives=0)
    _block_pod_cell(c, 0)
    _, done = c.run_panel([S1])
    assert done["done"] == [] and "sapling tray" in done["skipped"][key(S1)], done
    # Said in the farmer's terms first: which slot, with what.
    assert done["skipped"][key(S1)].startswith(
        f"not planned: slot ({S1[0]}, {S1[1]}) cannot be done with the active demonstration: "
    ), done
    assert store_tasks(c, S1) == [] and c.ws.tray.cells_left()[0] == 0  # no task begun, no pod taken


def test_failed_grasp_retries_with_next_pod_and_plants(make_cell):
    # fresh session: the first job grasp is grasp call 0 (the teach happened elsewhere)
    c = make_cell(faults=FaultInjection(failed_grasp_calls=(0,)))
    _, done = c.run_panel([S1])
    assert done["ended_by"] == "job_done" and done["done"] == [key(S1)] and done["skipped"] == {}
    assert c.ws.status()["counts"]["grasp_retries"] == 1
    tasks = store_tasks(c, S1)
    assert [t.status for t in tasks] == ["failed", "succeeded"]
    assert tasks[0].outcome_reason.startswith("grasp failed")
    assert [t.metrics["pod_cell"] for t in tasks] == [0, 1]
    assert slot_state(c, S1) == "planted"
    assert c.ws.store.value("sapling_tray_taken") == [0, 1]  # two pods taken
    results = c.of("task_result")
    assert [(r["succeeded"], r["slot_unknown"]) for r in results] == [(False, False), (True, False)]
    assert c.session.physics.seated.get(c.session.pod_name(1)) == S1  # the second pod is in the slot
    assert c.ws.machine.state == "idle"


@pytest.mark.parametrize("after_s,holding", [(1.0, False), (4.0, True)], ids=["before_grasp", "holding_pod"])
def test_reflex_mid_motion_stops_job(make_cell, after_s, holding):
    """A reflex ``after_s`` into the first task motion (of simulated time). The task
    motion goes to the pod, grasps, carries it to the slot, releases and retreats: 1 s in,
    the hand is empty; 4 s in, it holds the pod (it does from 3 s to past 5 s)."""
    c = make_cell()
    armed: list[float] = []

    def arm(old: str, new: str, trigger: str) -> None:  # on the worker, before the motion starts
        if new == "job_executing" and not armed:
            armed.append(c.session.clock.now_s + after_s)
            c.session.robot.faults.config = FaultInjection(reflex_at_s=armed[0])

    c.on_state(arm)
    _, done = c.run_panel([S1, S2])
    assert armed, "the job never reached executing"
    assert done["ended_by"] == "robot_fault" and done["interrupted"] == key(S1)
    assert done["interrupted_step"] == "executing" and done["not_started"] == [key(S2)]
    (result,) = c.of("task_result")
    assert not result["succeeded"] and result["reason"].startswith("robot fault:")
    fault = c.wait_event("fault", 5)
    assert fault["holding"] is holding and len(c.of("fault")) == 1
    assert result["slot_unknown"] is holding
    (task,) = store_tasks(c, S1)
    assert task.status == "failed" and "reflex" in task.outcome_reason
    assert slot_state(c, S1) == ("unknown" if result["slot_unknown"] else "empty")
    assert store_tasks(c, S2) == []
    stopped = [r for r in c.session.robot.executions if r.fault is not None]
    assert len(stopped) == 1 and abs(stopped[0].t_end_s - armed[0]) < 2e-3
    if holding:
        time.sleep(0.3)  # no automatic recovery: the operator frees the arm
        assert c.ws.machine.state == "fault"
        assert "Operator needed" in c.ws.status()["last_error"]
        assert c.session.robot.mode is RobotMode.REFLEX
        assert not c.ws.store.can_transplant(PANEL, S1)  # never retried blindly
    else:
        c.wait_state("idle", timeout_s=10)  # recovered by itself
        assert c.session.robot.mode is RobotMode.IDLE
        assert c.ws.store.can_transplant(PANEL, S1)


# =================================================================== the bus
def _ok_false(reply: dict, code: str, text: str | None = None) -> None:
    assert reply["ok"] is False, reply
    assert reply["error"]["code"] == code, reply
    assert reply["error"]["message"], reply
    if text is not None:
        assert text in reply["error"]["message"], reply


MALFORMED = [
    ("random bytes", "panel_arrival", os.urandom(512) + b"\xff\xfe", "not_json", None),
    ("wrong json", "panel_arrival", b'{"panel_id": "P1", "spec": ', "not_json", None),
    ("json array", "panel_arrival", b'[{"panel_id": "P1"}]', "not_object", None),
    (
        "unknown spec",
        "panel_arrival",
        {"panel_id": "P1", "spec": "nope", "job": "transplant", "slots": "all"},
        "DataError",
        "unknown panel spec",
    ),
    (
        "unknown slot",
        "panel_arrival",
        {"panel_id": "P1", "spec": SPEC, "job": "transplant", "slots": [[9, 9]]},
        "DataError",
        "has no slot",
    ),
    (
        "huge payload",
        "panel_arrival",
        json.dumps({"panel_id": "P1", "spec": SPEC, "job": "transplant", "slots": "all", "x": "y" * 70_000}).encode(),
        "too_large",
        None,
    ),
    (
        "panel_id not a string",
        "panel_arrival",
        {"panel_id": 12, "spec": SPEC, "job": "transplant", "slots": "all"},
        "bad_value",
        None,
    ),
    (
        "slot not integers",
        "panel_arrival",
        {"panel_id": "P1", "spec": SPEC, "job": "transplant", "slots": [[1, "1"]]},
        "bad_value",
        None,
    ),
    (
        "slots not a list",
        "panel_arrival",
        {"panel_id": "P1", "spec": SPEC, "job": "transplant", "slots": 3},
        "bad_value",
        None,
    ),
    (
        "unknown job",
        "panel_arrival",
        {"panel_id": "P1", "spec": SPEC, "job": "dance", "slots": "all"},
        "bad_value",
        None,
    ),
    ("unknown field", "pause", {"force": True}, "unknown_field", None),
    ("missing field", "slot_registry", {}, "missing_field", None),
    ("unknown panel", "slot_registry", {"panel_id": "NOPE"}, "DataError", "unknown panel"),
    ("unknown command", "launch", {}, "unknown_command", None),
    ("nested json", "pause", b"[" * 10_000 + b"]" * 10_000, "not_json", None),
]


@pytest.fixture
def bus_cell(make_cell):
    c = make_cell(bus=True, prefix=f"cvf/test/ws{os.getpid()}x{time.monotonic_ns() % 100000}")
    return c, c.client()


def test_malformed_commands_over_bus_get_error_replies_and_change_nothing(bus_cell):
    c, client = bus_cell
    n_exec = len(c.session.robot.executions)
    for what, name, payload, code, text in MALFORMED:
        reply = client.request(name, payload, timeout_s=5)
        try:
            _ok_false(reply, code, text)
        except AssertionError as e:
            raise AssertionError(f"{what}: {e}") from None
        assert c.ws.machine.state == "idle", what
    assert len(c.session.robot.executions) == n_exec
    assert c.ws.store.panel("P1") is None  # nothing refused left a trace in the store
    assert client.request("status", {}, timeout_s=5)["status"]["state"] == "idle"


def test_flood_of_requests_over_bus_all_answered_status_keeps_flowing(bus_cell):
    c, client = bus_cell
    n_exec = len(c.session.robot.executions)
    heard: list[float] = []
    client.subscribe_status(lambda s: heard.append(time.monotonic()))
    wait_until(lambda: len(heard) >= 2, 5.0, "status heartbeats before the flood")
    mixed = [
        ("status", {}),
        ("status", b"\x00garbage"),
        ("nope", {}),
        ("panel_arrival", b"null"),
        ("status", {}),
        ("pause", {"x": 1}),
        ("panel_arrival", {"panel_id": "P1"}),
        ("health", b"[]"),
    ]
    bad: list = []
    lock = threading.Lock()
    counted = [0]

    def worker(k: int) -> None:
        for i in range(250):
            name, payload = mixed[(i + k) % len(mixed)]
            valid = name == "status" and payload == {}
            try:
                r = client.request(name, payload, timeout_s=10)
                good = (
                    (r.get("ok") is True and r["status"]["state"] == "idle")
                    if valid
                    else (r.get("ok") is False and bool(r["error"]["code"]))
                )
            except Exception as e:  # noqa: BLE001
                r, good = repr(e), False
            with lock:
                counted[0] += 1
                if not good:
                    bad.append((name, payload, r))

    threads = [threading.Thread(target=worker, args=(k,), daemon=True) for k in range(4)]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    t1 = time.monotonic()
    assert not any(t.is_alive() for t in threads), "the flood did not finish within 60 s"
    assert counted[0] == 1000 and not bad, bad[:5]
    during = [t for t in heard if t0 <= t <= t1]
    # A heartbeat every 0.1 s: at least one in every 0.5 s of the flood (a flood over in
    # less than a heartbeat period need hold none; the check after the flood still runs).
    assert len(during) >= int((t1 - t0) / 0.5), (len(during), t1 - t0)
    n_after = len(heard)
    wait_until(lambda: len(heard) >= n_after + 3, 3.0, "status heartbeats after the flood")
    assert c.ws.machine.state == "idle" and c.ws.health()["worker_alive"]
    assert len(c.session.robot.executions) == n_exec


def test_state_errors_and_planted_slot_excluded_over_bus(bus_cell):
    c, client = bus_cell
    c.pace_task_motions(5.0)  # the job lasts seconds: long enough for the requests sent during it
    arrival = {"panel_id": PANEL, "spec": SPEC, "job": "transplant", "slots": [list(S1)]}
    _ok_false(client.request("teach_stop", {}, timeout_s=5), "StateError", "no teach session")
    _ok_false(client.request("recover", {}, timeout_s=5), "StateError")
    _ok_false(client.request("reset", {}, timeout_s=5), "StateError")
    _ok_false(client.request("resume", {}, timeout_s=5), "StateError")
    reply = client.request("panel_arrival", arrival, timeout_s=5)
    assert reply["ok"] is True and reply["slots"] == [list(S1)] and reply["excluded"] == {}
    again = client.request("panel_arrival", {**arrival, "panel_id": "P2"}, timeout_s=5)
    _ok_false(again, "StateError", "only arrive while idle")
    _ok_false(client.request("teach_stop", {}, timeout_s=5), "StateError")
    _ok_false(client.request("tray_refilled", {}, timeout_s=5), "StateError", "between panels")
    done = c.wait_event("panel_done", 30)
    assert done["ended_by"] == "job_done" and done["done"] == [key(S1)]
    c.wait_state("idle")
    assert c.ws.store.panel("P2") is None
    n_exec = len(c.session.robot.executions)
    reply = client.request("panel_arrival", {**arrival, "slots": [list(S1), list(S2)]}, timeout_s=5)
    assert reply["ok"] is True
    assert reply["slots"] == [list(S2)]
    assert list(reply["excluded"]) == [key(S1)] and "planted" in reply["excluded"][key(S1)]
    done = c.wait_event("panel_done", 30, lambda e: e["done"] == [key(S2)])
    assert done["ended_by"] == "job_done"
    assert [t.status for t in store_tasks(c, S1)] == ["succeeded"]  # never planted twice
    assert len(c.session.robot.executions) > n_exec
    registry = client.request("slot_registry", {"panel_id": PANEL}, timeout_s=5)
    states = {tuple(s["slot"]): s["state"] for s in registry["slots"]}
    assert states[S1] == "planted" and states[S2] == "planted" and states[S3] == "empty"


def test_teach_over_bus_saves_demonstration(make_cell):
    c = make_cell(demo_path=None, teacher=True, bus=True, prefix=f"cvf/test/te{os.getpid()}")
    client = c.client()
    # the daemon needs the slot, the panel and its spec, and says which are missing
    _ok_false(
        client.request("teach_start", {"task": "transplant", "slot": [1, 4]}, timeout_s=5), "DataError", "panel_id"
    )
    _ok_false(
        client.request(
            "panel_arrival", {"panel_id": PANEL, "spec": SPEC, "job": "transplant", "slots": [list(S1)]}, timeout_s=5
        ),
        "DataError",
        "no active transplant demonstration",
    )
    reply = client.request(
        "teach_start", {"task": "transplant", "panel_id": PANEL, "spec": SPEC, "slot": list(TEACH_SLOT)}, timeout_s=5
    )
    assert reply["ok"] is True and reply["state"] == "teaching", reply
    _ok_false(
        client.request(
            "panel_arrival", {"panel_id": PANEL, "spec": SPEC, "job": "transplant", "slots": [list(S1)]}, timeout_s=5
        ),
        "StateError",
    )
    wait_until(
        lambda: (
            (client.latest_status(timeout_s=1) or {}).get("teach", {})
            and client.latest_status(timeout_s=1)["teach"]["phase"] == "guided"
        ),
        30,
        "the farmer's guiding",
    )
    assert client.request("teach_stop", {}, timeout_s=5)["ok"] is True
    saved = c.wait_event("demonstration_saved", 30)
    assert saved["slot"] == list(TEACH_SLOT) and saved["pod_cell"] == 0
    c.wait_state("idle")
    assert c.ws.store.active_demonstration("transplant").id == saved["demonstration_id"]
    _ok_false(client.request("teach_stop", {}, timeout_s=5), "StateError")


# =================================================================== e-stop
def test_estop_over_bus_stops_motion_within_one_cycle(make_cell):
    c = make_cell(bus=True, prefix=f"cvf/test/es{os.getpid()}")
    client = c.client()
    c.pace_task_motions(1.0)  # the task motion at real speed; the rest as fast as possible
    c.arrive([S1, S2])
    wait_until(
        lambda: c.ws.machine.state == "job_executing" and c.session.robot.mode is RobotMode.MOVING,
        30,
        "the task motion to start",
    )
    n_before = len(c.session.robot.executions)
    time.sleep(0.5)
    assert c.session.robot.mode is RobotMode.MOVING
    reply = client.request("estop", {}, timeout_s=5)
    assert reply["ok"] is True and reply["state"] == "estopped", reply
    assert c.ws.machine.state == "estopped"
    wait_until(lambda: len(c.session.robot.executions) > n_before, 5, "the stopped execution's record")
    rec = c.session.robot.executions[n_before]
    assert not rec.completed and rec.stop_requested_at is not None and rec.stopped_at is not None
    assert 0 <= rec.stopped_at - rec.stop_requested_at <= 1
    assert rec.stop_requested_at >= 400  # 0.5 s into a 1 kHz stream at real speed
    done = c.wait_event("panel_done", 10)
    assert done["ended_by"] == "estop" and done["interrupted"] == key(S1) and done["not_started"] == [key(S2)]
    (result,) = wait_until(lambda: c.of("task_result"), 5, "the task's result")
    assert not result["succeeded"] and "e-stop" in result["reason"], result["reason"]
    (task,) = store_tasks(c, S1)
    assert task.status == "failed" and "e-stop" in task.outcome_reason
    assert not c.of("fault")  # an e-stop, not a robot fault
    assert slot_state(c, S1) == "empty"
    time.sleep(0.5)
    n_after = len(c.session.robot.executions)
    assert n_after == n_before + 1, "the robot moved again after the e-stop"
    assert c.ws.machine.state == "estopped"
    # only reset (and estop, status, health) while e-stopped
    arrival = {"panel_id": "P2", "spec": SPEC, "job": "transplant", "slots": [list(S3)]}
    for name, payload in [
        ("panel_arrival", arrival),
        ("pause", {}),
        ("resume", {}),
        ("abort", {}),
        ("recover", {}),
        ("teach_stop", {}),
        ("teach_start", {"task": "transplant"}),
    ]:
        r = client.request(name, payload, timeout_s=5)
        assert r["ok"] is False and r["error"]["code"] in ("StateError", "DataError"), (name, r)
        if name != "teach_start":
            assert r["error"]["code"] == "StateError", (name, r)
        assert c.ws.machine.state == "estopped", name
    assert client.request("status", {}, timeout_s=5)["status"]["state"] == "estopped"
    assert client.request("health", {}, timeout_s=5)["state"] == "estopped"
    assert client.request("estop", {}, timeout_s=5)["state"] == "estopped"
    assert len(c.session.robot.executions) == n_after
    reply = client.request("reset", {}, timeout_s=5)
    assert reply["ok"] is True and reply["state"] == "idle", reply
    c.wait_state("idle")
    assert c.ws.status()["counts"]["estops"] == 2


def test_estop_with_a_bad_payload_still_stops_the_motion(make_cell):
    """Issue 14.1: the payloads that used to be refused while the arm moved on."""
    c = make_cell(bus=True, prefix=f"cvf/test/eb{os.getpid()}")
    client = c.client()
    c.pace_task_motions(1.0)
    rounds = [
        (S1, {"reason": "operator"}, "operator", None),
        (S2, b"\xff\xfe not utf-8", None, "not_json"),
        (S3, b'{"reason": ' + b"9" * 5000 + b"}", None, "bad_value"),
    ]
    for slot, payload, reason, problem in rounds:
        since = c.mark()
        c.arrive([slot])
        wait_until(
            lambda: c.ws.machine.state == "job_executing" and c.session.robot.mode is RobotMode.MOVING,
            30,
            f"the task motion at {slot}",
        )
        n_before = len(c.session.robot.executions)
        time.sleep(0.3)
        reply = client.request("estop", payload, timeout_s=5)
        assert reply["ok"] is True and reply["state"] == "estopped" and reply["reason"] == reason, reply
        assert (reply.get("payload_problem") is None) if problem is None else problem in reply["payload_problem"]
        wait_until(lambda: len(c.session.robot.executions) > n_before, 5, "the stopped execution's record")
        rec = c.session.robot.executions[n_before]
        assert not rec.completed and 0 <= rec.stopped_at - rec.stop_requested_at <= 1, slot
        stored = c.wait_event("estop", 5, since=since)
        assert stored["reason"] == reason and stored["from_state"] == "job_executing"
        assert (client.request("status", {}, timeout_s=5)["status"]["estop_reason"]) == reason
        c.wait_event("panel_done", 10, since=since)
        assert client.request("reset", {}, timeout_s=5)["ok"] is True
        c.wait_state("idle")
        assert c.ws.wait_until_settled(20)
    assert [e.payload["reason"] for e in c.ws.store.events() if e.kind == "estop"] == [r[2] for r in rounds]


@pytest.fixture
def estopped_during_slow_stop(make_cell):
    """E-stop during the task motion, with a second e-stop hook that takes 0.3 s (another
    device's stop over the network, say): the daemon's hook has stopped the robot, the
    machine is not e-stopped yet."""
    c = make_cell()
    c.ws.machine.add_estop_hook(lambda: time.sleep(0.3))  # runs after the daemon's own hook
    c.pace_task_motions(1.0)
    c.arrive([S1, S2])
    wait_until(
        lambda: c.ws.machine.state == "job_executing" and c.session.robot.mode is RobotMode.MOVING,
        30,
        "the task motion to start",
    )
    time.sleep(0.3)
    n_before = len(c.session.robot.executions)
    reply = c.cmd("estop")
    assert reply["state"] == "estopped"
    c.wait_event("panel_done", 10)
    (result,) = wait_until(lambda: c.of("task_result"), 5, "the task's result")
    time.sleep(0.5)
    assert c.ws.machine.state == "estopped"
    return c, n_before, result


def test_estop_task_reason_names_the_estop(estopped_during_slow_stop):
    c, _, result = estopped_during_slow_stop
    assert "e-stop" in result["reason"], result["reason"]


def test_estop_no_motion_after_the_estop_even_with_slow_hooks(estopped_during_slow_stop):
    c, n_before, _ = estopped_during_slow_stop
    after = c.session.robot.executions[n_before:]
    assert len(after) == 1 and not after[0].completed, (
        f"{len(after) - 1} motion(s) after the e-stop: {[(r.t_start_s, r.t_end_s, r.completed) for r in after]}"
    )
    assert not c.of("fault")
    assert c.of("panel_done")[0]["ended_by"] == "estop"


def test_estop_just_before_a_view_motion_starts_stops_it(make_cell):
    c = make_cell()
    robot = c.session.robot
    execute = robot.execute
    at: list[int] = []

    def estop_then_execute(trajectory):
        # the e-stop arrives in the instant between the worker's decision to move the
        # camera to its view pose and the stream's start
        if c.ws.machine.state == "job_capturing" and not at:
            at.append(len(robot.executions))
            assert c.cmd("estop")["state"] == "estopped"
            # at a real arm's pace: unpaced, the simulator ends a short stream in less
            # time than the e-stop thread needs to be scheduled
            robot.config = replace(robot.config, real_time_factor=2.0)
        return execute(trajectory)

    robot.execute = estop_then_execute
    c.arrive([S1])
    c.wait_event("panel_done", 20)
    time.sleep(0.3)
    assert at and c.ws.machine.state == "estopped"
    after = robot.executions[at[0] :]
    moved = [(r.t_start_s, r.t_end_s) for r in after if r.completed or (r.stop_requested_at is None and len(r.q) > 1)]
    assert not moved, f"the arm moved after the e-stop was accepted: {moved}"


# =================================================================== pause, resume, abort
def test_pause_during_motion_is_queued_then_resume_completes(make_cell):
    c = make_cell()
    c.pace_task_motions(10.0)
    c.arrive([S1, S2])
    wait_until(
        lambda: c.ws.machine.state == "job_executing" and c.session.robot.mode is RobotMode.MOVING,
        30,
        "the first task motion",
    )
    reply = c.cmd("pause")
    assert reply["state"] == "job_executing" and "queued" in reply["note"], reply
    assert c.ws.status()["pause_pending"] is True
    assert c.cmd("pause")["note"] == "pause already queued"
    c.wait_state("paused", timeout_s=20)
    assert c.session.robot.executions[-1].completed  # the motion ran to its end
    n_exec = len(c.session.robot.executions)
    time.sleep(0.4)
    assert c.ws.machine.state == "paused" and len(c.session.robot.executions) == n_exec
    status = c.ws.status()
    assert status["pause_pending"] is False and status["panel"] == PANEL and status["slot"] == list(S1)
    reply = c.cmd("resume")
    assert reply["state"] == "job_observing", reply  # the outcome is looked at, then logged
    done = c.wait_event("panel_done", 30)
    assert done["ended_by"] == "job_done" and done["done"] == [key(S1), key(S2)]
    assert [r["succeeded"] for r in c.of("task_result")] == [True, True]
    assert slot_state(c, S1) == "planted" and slot_state(c, S2) == "planted"
    assert c.ws.status()["last_error"] is None


def test_abort_during_motion_releases_panel_with_not_started_slots(make_cell):
    c = make_cell()
    c.pace_task_motions(10.0)
    c.arrive([S1, S2, S3])
    wait_until(
        lambda: c.ws.machine.state == "job_executing" and c.session.robot.mode is RobotMode.MOVING,
        30,
        "the first task motion",
    )
    reply = c.cmd("abort")
    assert reply["state"] == "job_executing" and "queued" in reply["note"], reply
    done = c.wait_event("panel_done", 30)
    assert done["ended_by"] == "abort" and not done["completed"]
    assert done["done"] == [key(S1)] and done["not_started"] == [key(S2), key(S3)]
    assert done["interrupted"] is None
    c.wait_state("idle")
    assert slot_state(c, S1) == "planted" and [t.status for t in store_tasks(c, S1)] == ["succeeded"]
    assert store_tasks(c, S2) == [] and store_tasks(c, S3) == []
    assert c.ws.store.panel(PANEL).released_at is not None
    # the panel can come back for the rest
    _, done = c.run_panel([S2])
    assert done["ended_by"] == "job_done"


def test_abort_between_motions_releases_panel_at_once(make_cell):
    c = make_cell()
    sent: list[dict] = []

    def abort_when_second_slot_seen(old: str, new: str, trigger: str) -> None:
        # on the worker, right after the capture of the second slot: no motion runs
        if new == "job_segmenting" and c.of("task_result") and not sent:
            sent.append(c.cmd("abort"))

    c.on_state(abort_when_second_slot_seen)
    _, done = c.run_panel([S1, S2, S3])
    assert sent and sent[0]["state"] == "idle"
    assert done["ended_by"] == "abort" and done["done"] == [key(S1)]
    assert done["interrupted"] == key(S2) and done["interrupted_step"] == "segmenting"
    assert done["not_started"] == [key(S3)]
    assert store_tasks(c, S2) == [] and slot_state(c, S2) == "empty"


@pytest.fixture
def aborted_while_paused(make_cell):
    """Pause queued during the first task motion, so the job pauses after it; then abort."""
    c = make_cell()
    queued: list[dict] = []

    def pause_at_motion(old: str, new: str, trigger: str) -> None:
        if new == "job_executing" and not queued:
            queued.append(c.cmd("pause"))

    c.on_state(pause_at_motion)
    c.arrive([S1, S2])
    c.wait_state("paused", timeout_s=30)
    assert "queued" in queued[0]["note"]
    assert c.session.robot.executions[-1].completed
    reply = c.cmd("abort")
    done = c.wait_event("panel_done", 10)
    c.wait_state("idle")
    time.sleep(0.3)  # the worker has gone back to waiting
    return c, reply, done


def test_abort_while_paused_releases_panel(aborted_while_paused):
    c, reply, done = aborted_while_paused
    assert reply["state"] == "idle"
    assert done["ended_by"] == "abort" and done["not_started"] == [key(S2)]
    assert done["interrupted"] == key(S1)
    assert c.ws.store.panel(PANEL).released_at is not None
    assert c.session.physics.seated.get(c.session.pod_name(0)) == S1  # the motion did plant the pod


def test_abort_while_paused_after_motion_finishes_the_task(aborted_while_paused):
    c, _, done = aborted_while_paused
    (task,) = store_tasks(c, S1)
    assert task.status not in OPEN_STATUSES, f"task {task.id} left {task.status!r} after the panel was released"
    # the motion completed, but nobody looked at the slot: not a success, the farmer looks
    assert task.status == "failed" and "not observed" in task.outcome_reason
    assert slot_state(c, S1) == "needs_attention"
    (result,) = c.of("task_result")
    assert result["succeeded"] is False and result["needs_attention"] is True
    assert not c.ws.store.can_transplant(PANEL, S1)
    # released before the task's record was closed: its task_result says it, not panel_done
    assert done["needs_attention"] == [] and c.ws.status()["needs_attention"] == 1


def test_abort_while_paused_reports_the_paused_step(aborted_while_paused):
    _, _, done = aborted_while_paused
    assert done["interrupted_step"] == "observing"


# =================================================================== watchdog
def test_watchdog_robot_not_answering_faults_then_alerts(make_cell, monkeypatch):
    c = make_cell(demo_path=None, alert_after_s=0.3)
    period = c.settings.daemon.watchdog_period_s
    wait_until(lambda: c.ws.machine.state == "idle", 5, "idle after start")

    def silent() -> None:
        raise CommunicationError("no connection to the robot (test)", kind="communication")

    t0 = time.monotonic()
    monkeypatch.setattr(c.session.robot, "state", silent)
    c.wait_state("fault", timeout_s=5)
    assert time.monotonic() - t0 < 10 * period
    assert c.ws.status()["last_error"].startswith("robot not answering")
    fault = c.wait_event("fault", 5)
    assert "robot not answering" in fault["reason"]
    alert = c.wait_event("alert", 5)
    assert alert["state"] == "fault" and "robot not answering" in alert["message"]
    alerts = c.ws.status()["alerts"]
    assert len(alerts) == 1 and "robot not answering" in alerts[0]
    time.sleep(5 * period)
    assert len(c.of("alert")) == 1 and len(c.of("fault")) == 1  # once per stay in fault
    assert c.ws.health()["robot"]["ok"] is False
    monkeypatch.undo()
    c.cmd("recover")
    c.wait_state("idle", timeout_s=10)
    assert c.ws.status()["alerts"] == []
    assert c.ws.health()["robot"]["ok"] is True


# =================================================================== the way between tasks
@pytest.mark.parametrize("direct", [True, False])
def test_direct_moves_skip_the_ready_pose_and_still_transplant(make_cell, direct):
    """With direct_moves the arm goes from one task straight to the next view pose and
    plans from there; without, it passes the ready pose before every view and task."""
    c = make_cell(direct_moves=direct)
    c.arrive([S1, S2, S3])
    done = c.wait_event("panel_done", 60)
    assert done["ended_by"] == "job_done" and sorted(done["done"]) == sorted(key(s) for s in (S1, S2, S3))
    results = c.of("task_result")
    assert all(r["succeeded"] for r in results) and len(results) == 3
    for sid in (S1, S2, S3):
        assert slot_state(c, sid) == "planted"
    ready = [r["metrics"].get("ready_motion_s", 0.0) for r in results]
    if direct:
        assert max(ready) < 1e-9, ready  # planned from the view pose: no return to ready
    else:
        assert min(ready) > 0.3, ready


@pytest.mark.parametrize("ahead", [True, False])
def test_the_next_view_move_is_planned_during_the_current_motion(make_cell, ahead):
    c = make_cell(plan_ahead=ahead)
    c.arrive([S1, S2, S3])
    c.wait_event("panel_done", 60)
    results = c.of("task_result")
    assert len(results) == 3 and all(r["succeeded"] for r in results)
    # the camera's move to look at the outcome is planned while the task's motion runs
    used = [r["metrics"]["look_planned_ahead"] for r in results]
    assert any(used) if ahead else not any(used), used
