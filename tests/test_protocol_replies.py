"""Every command's success reply, as a running daemon sends it over the bus, against its
schema in ``docs/protocol.schema.json`` (:mod:`cvfd.bus.replies`): what a gateway is
written against is what the daemon keeps."""

from __future__ import annotations

import pytest

from cvfd.bus.protocol import COMMANDS, json_schema
from workstation_fixtures import PANEL, SPEC, TEACH_SLOT

jsonschema = pytest.importorskip("jsonschema")


class Checked:
    """Sends commands over the bus and validates each success reply."""

    def __init__(self, cell):
        self.client = cell.client()
        self.schema = json_schema()["commands"]
        self.seen: set[str] = set()

    def __call__(self, name: str, payload: dict | None = None) -> dict:
        reply = self.client.request(name, payload or {}, timeout_s=10.0)
        assert reply.get("ok") is True, (name, reply)
        errors = list(jsonschema.Draft202012Validator(self.schema[name]["reply"]).iter_errors(reply))
        assert not errors, (name, [f"{list(e.path)}: {e.message}" for e in errors], reply)
        self.seen.add(name)
        return reply


@pytest.mark.slow
def test_every_reply_matches_its_schema(make_cell):
    cell = make_cell(bus=True, prefix="cvf/test/replies", save_captures=True, teacher=True)
    send = Checked(cell)
    for name in ("status", "health", "demonstrations", "tasks", "tray_refilled"):
        send(name)
    (demo,) = send("demonstrations")["demonstrations"]
    send("demonstration_activate", {"demonstration_id": demo["demonstration_id"]})
    # a job, paused, resumed and aborted on the way; then its registry, history, evidence
    send("panel_arrival", {"panel_id": PANEL, "spec": SPEC, "job": "transplant", "slots": [[1, 1], [2, 1], [0, 1]]})
    send("pause")
    cell.wait_state("paused", timeout_s=60.0)
    send("resume")
    cell.wait_event("task_result", timeout_s=60.0)
    send("abort")
    cell.wait_state("idle", timeout_s=60.0)
    send("slot_registry", {"panel_id": PANEL})
    task = send("tasks", {"panel_id": PANEL, "limit": 5})["tasks"][0]
    assert send("task_evidence", {"task_id": task["task_id"]})["images"]
    cell.ws.store.set_slot(PANEL, (3, 3), "unknown")
    send("slot_clear", {"panel_id": PANEL, "slot": [3, 3], "state": "empty", "note": "looked: empty"})
    # the e-stop (with a payload problem too), a fault and its recovery
    send("estop", {"reason": "door", "extra": 1})
    send("reset")
    cell.wait_state("idle", timeout_s=60.0)
    cell.ws.device_fault("test: the robot stopped answering")
    cell.wait_state("fault", timeout_s=10.0)
    send("recover")
    cell.wait_state("idle", timeout_s=60.0)
    # a teach session, stopped once the simulated farmer is done
    send("teach_start", {"task": "transplant", "panel_id": PANEL, "spec": SPEC, "slot": list(TEACH_SLOT)})
    _wait_guided(cell)
    send("teach_stop")
    cell.wait_event("demonstration_saved", timeout_s=60.0)
    assert send.seen == set(COMMANDS), sorted(set(COMMANDS) - send.seen)


def _wait_guided(cell) -> None:
    from workstation_fixtures import wait_until

    wait_until(
        lambda: (cell.ws.status()["teach"] or {}).get("phase") == "guided" or cell.ws.machine.state != "teaching",
        90.0,
        "the farmer's guiding to end",
    )
