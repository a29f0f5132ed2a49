"""Every task's outcome observed (issue 15), on the simulated cell: the daemon's verdict
against what the simulator knows, recovery of a pod on the rim, slots that need
attention, and the farmer clearing them over the bus.

The cells come from ``make_cell`` (tests/conftest.py): a fresh simulated session with
the one taught transplant registered. The judge's ground truth is read here, in the
test, never by cvfd.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import pytest

from cvfd.hal.sim_conditions import SimConditions
from workstation_fixtures import GOOD_SLOTS, PANEL

pytestmark = pytest.mark.timeout(180)

S1, S2, S3 = GOOD_SLOTS
#: The camera knocked by 5 mm and 1.5 deg (the issue's bound) at the job's first grasp,
#: after the mount check at the job's start passed: every pod after that is let go beside
#: the bore of a 30 mm slot and comes to rest on its rim.
KNOCK_M, KNOCK_DEG = (0.004, 0.003, 0.0), (0.0, 1.5, 0.0)
KNOCKED = SimConditions(
    camera_mount_error_m=KNOCK_M, camera_mount_error_deg=KNOCK_DEG, camera_mount_error_after_grasps=1
)


def seated_where(cell) -> dict:
    """Ground truth: slot -> pod seated there (the simulator's physics)."""
    return {sid: pod for pod, sid in cell.session.physics.seated.items()}


def judged(cell, result: dict) -> bool:
    """The simulator's judge on one transplant of the daemon (its executions between the
    task's two robot-clock readings)."""
    from sim_backend.judge import judge_transplant

    m = result["metrics"]
    records = [r for r in cell.session.robot.executions if m["robot_t0_s"] - 1e-9 <= r.t_start_s <= m["robot_t1_s"]]
    pod = cell.session.pod_name(m["pod_cell"])
    return judge_transplant(cell.session.physics, tuple(result["slot"]), pod, records).success


def test_seated_pods_are_seen_seated_with_their_evidence_stored(make_cell, tmp_path):
    c = make_cell(save_captures=True)
    reply, done = c.run_panel([S1, S2])
    results = c.of("task_result")
    assert [r["verdict"] for r in results] == ["seated", "seated"] and all(r["succeeded"] for r in results)
    assert set(seated_where(c)) == {S1, S2}
    for r in results:
        obs = r["observation"]
        assert obs["look"]["contents"] == "seated" and obs["look"]["shares"]["seat"] >= 0.6
        assert obs["hand"]["releases"][0]["width_before_m"] > 0.01  # the pod was still held at the release
        assert obs["captures"] and all(Path(p).is_file() for p in obs["captures"])
        task = c.ws.store.task(r["task_id"])
        assert task.observation["verdict"] == "seated" and task.observation["captures"] == obs["captures"]
        assert r["metrics"]["observe_motion_s"] > 0
        # The look's frame is the camera's time, apart from this computer's.
        assert r["metrics"]["observe_capture_s"] > 0 and r["metrics"]["capture_s"] > 0
    assert done["needs_attention"] == []


def test_a_knocked_camera_leaves_pods_on_the_rim_and_one_push_seats_them(make_cell):
    c = make_cell(conditions=KNOCKED)
    c.run_panel([S1, S2, S3], timeout_s=180)
    assert c.of("mount_check")[0]["level"] == "ok"  # knocked after the check
    results = c.of("task_result")
    truth = seated_where(c)
    for r in results:  # never a silent failure
        assert not r["succeeded"] or (tuple(r["slot"]) in truth and judged(c, r)), (r["slot"], r["verdict"])
    # The first slot was seen before the knock and looked at after it, through the knocked
    # camera: its look may miss its seated pod (a false alarm: the farmer looks). The slots
    # seen after the knock are estimated and looked at alike: pods on the rim, pushed in.
    knocked = results[1:]
    for r in knocked:  # what cvfd saw is what the judge says (a pod that scraped the rim is felt: "touched")
        assert r["succeeded"] == judged(c, r), (r["slot"], r["verdict"], r["reason"])
        assert r["observation"]["recoveries"] == ["on_rim"], r["observation"]
    # the push seats them; the first try scraped the rim, which the arm felt and the judge counts
    assert all(tuple(r["slot"]) in truth for r in knocked), [r["reason"] for r in knocked]
    assert all(r["verdict"] in ("seated", "touched") for r in knocked), [r["verdict"] for r in knocked]


def test_the_mount_check_refuses_a_job_with_a_knocked_camera_and_alerts_on_a_small_shift(make_cell):
    c = make_cell(conditions=SimConditions(camera_mount_error_m=KNOCK_M, camera_mount_error_deg=KNOCK_DEG))
    n_exec = len(c.session.robot.executions)
    reply, done = c.run_panel([S1, S2])
    (check,) = c.of("mount_check")
    assert check["level"] == "refuse" and check["error_deg"] > 1.0 and "cvfd calibrate hand-eye" in check["message"]
    assert done["ended_by"] == "abort" and done["not_started"] == [f"{s[0]},{s[1]}" for s in (S1, S2)]
    assert "recalibrated" in done["reason"] and not c.of("task_result")
    assert [e for e in c.of("alert") if e.get("kind") == "mount_check"]
    assert c.ws.status()["mount_check"]["level"] == "refuse"
    assert all(r.t_end_s is not None for r in c.session.robot.executions[n_exec:])  # only the look at the board
    # a slight shift: the job goes on, with an alert to recalibrate
    small = make_cell(conditions=SimConditions(camera_mount_error_deg=(0.45, 0.0, 0.0)))
    _, done = small.run_panel([S1])
    (check,) = small.of("mount_check")
    assert check["level"] == "alert" and done["ended_by"] == "job_done", check
    assert [e for e in small.of("alert") if e.get("kind") == "mount_check"]


def test_without_a_push_a_pod_on_the_rim_needs_attention_and_is_never_planted_into(make_cell):
    # knocked from the start, in a cell without the fixed board that would have caught it
    # and without the panel's registration (whose two views the knock makes disagree)
    c = make_cell(
        conditions=replace(KNOCKED, camera_mount_error_after_grasps=0),
        mount_check=False,
        push_retries=0,
        registration={"enabled": False},
        bus=True,
        prefix=f"cvf/test/na{os.getpid()}",
    )
    _, done = c.run_panel([S1], timeout_s=120)
    (result,) = c.of("task_result")
    assert result["verdict"] == "on_rim" and not result["succeeded"] and result["needs_attention"]
    assert S1 not in seated_where(c)
    record = c.ws.store.slot(PANEL, S1)
    assert record.state == "needs_attention" and "on_rim" in record.note
    (alert,) = c.of("slot_needs_attention")
    assert alert["slot"] == list(S1) and "on_rim" in alert["reason"]
    assert done["needs_attention"] == [f"{S1[0]},{S1[1]}"]
    client = c.client()
    status = client.request("status", {}, timeout_s=5)["status"]
    assert status["needs_attention"] == 1
    # the next panel job leaves it alone
    reply = c.arrive([S1, S2])
    assert reply["slots"] == [list(S2)] and "needs_attention" in reply["excluded"][f"{S1[0]},{S1[1]}"]
    c.wait_event("panel_done", 60, lambda e: e["done"] == [f"{S2[0]},{S2[1]}"])
    c.wait_state("idle")
    # the farmer pushes the pod in by hand and says so; then the slot is planted
    refused = client.request("slot_clear", {"panel_id": PANEL, "slot": list(S3), "state": "planted"}, timeout_s=5)
    assert refused["ok"] is False and "only a slot that" in refused["error"]["message"]
    waiting = client.request("status", {}, timeout_s=5)["status"]["needs_attention"]  # S2 went on the rim too
    assert waiting == len(c.ws.store.slots_needing_attention()) >= 1
    reply = client.request(
        "slot_clear",
        {"panel_id": PANEL, "slot": list(S1), "state": "planted", "note": "pushed the pod in by hand"},
        timeout_s=5,
    )
    assert reply["ok"] is True and reply["state"] == "planted", reply
    assert c.ws.store.slot(PANEL, S1).state == "planted" and "by hand" in c.ws.store.slot(PANEL, S1).note
    assert client.request("status", {}, timeout_s=5)["status"]["needs_attention"] == waiting - 1
    assert c.of("slot_cleared")


def test_a_pod_dropped_on_the_way_is_seen_missing_not_planted(make_cell):
    c = make_cell(conditions=SimConditions(pod_drop_probability=1.0))
    c.run_panel([S1], timeout_s=120)
    (result,) = c.of("task_result")
    assert result["verdict"] == "dropped" and not result["succeeded"], result["reason"]
    assert result["observation"]["hand"]["releases"][0]["width_before_m"] < 0.002  # the fingers closed on nothing
    assert c.ws.store.slot(PANEL, S1).state == "needs_attention" and not seated_where(c)


def test_slot_clear_commands_are_validated(make_cell):
    from cvfd.bus.protocol import CLEARED, ProtocolError, parse_command
    from cvfd.daemon.store import CLEARED_STATES

    assert tuple(CLEARED) == tuple(CLEARED_STATES)
    ok = parse_command("slot_clear", b'{"panel_id": "P1", "slot": [1, 2], "state": "empty", "note": "pod\\nremoved"}')
    assert ok.args == {"panel_id": "P1", "slot": (1, 2), "state": "empty", "note": "pod removed"}
    for bad in (
        b'{"panel_id": "P1", "slot": [1, 2], "state": "needs_attention"}',
        b'{"panel_id": "P1", "slot": [1, 2]}',
        b'{"panel_id": "P1", "slot": [1, 2], "state": "empty", "note": ""}',
        b'{"panel_id": "P1", "slot": [1], "state": "empty"}',
    ):
        with pytest.raises(ProtocolError):
            parse_command("slot_clear", bad)
    c = make_cell()
    from cvfd.errors import CvfdError

    with pytest.raises(CvfdError, match="unknown panel"):
        c.cmd("slot_clear", panel_id="nope", slot=(1, 1), state="empty")
