"""``cvfd web``: the dashboard's model (pure), its options, and its HTTP interface against a
simulated workstation on loopback (login, actions refused without it, bad input, the
evidence pictures, a workstation leaving the bus)."""

from __future__ import annotations

import json
import time
import urllib.error
import urllib.request

import pytest

from cvfd.errors import ConfigError
from cvfd.watch.board import StatusBoard
from cvfd.web.config import WebConfig, load_web_config
from cvfd.web.farm import FarmView
from workstation_fixtures import PANEL, SPEC, free_port

TOKEN = "a-long-enough-test-token"


# --- the model --------------------------------------------------------------------------
def _registry(states: dict[str, str]) -> dict:
    slots = [{"slot": [int(k[0]), int(k[2])], "state": s, "note": None} for k, s in states.items()]
    return {"ok": True, "panel_id": "P1", "spec": "default", "slots": slots}


def test_the_panel_picture_shows_states_skips_the_current_slot_and_last_outcomes():
    board = StatusBoard()
    view = FarmView(board, clock=lambda: 1000.0)
    ws = "cvf/a/ws0"
    board.update(ws, {"state": "job_executing", "panel": "P1", "job": "transplant", "slot": [0, 1]}, 1000.0)
    assert ("cvf/a/ws0", "registry", "slot_registry", {"panel_id": "P1"}) in view.wants()  # the status's panel
    view.on_reply(
        ws, "registry", _registry({"0,0": "planted", "0,1": "empty", "1,0": "empty", "1,1": "needs_attention"})
    )
    done = {"event": "panel_done", "panel_id": "P1", "done": ["0,0"], "skipped": {"1,0": "not planned"}, "time": 999.0}
    view.on_event(ws, {**done, "ended_by": "job_done"})
    tasks = [
        {
            "task_id": 2,
            "panel_id": "P1",
            "slot": [0, 0],
            "kind": "transplant",
            "status": "succeeded",
            "verdict": "seated",
        },
        {"task_id": 1, "panel_id": "P1", "slot": [0, 0], "kind": "transplant", "status": "failed", "verdict": "on_rim"},
    ]
    view.on_reply(ws, "tasks", {"ok": True, "tasks": tasks, "throughput": {"today_succeeded": 1}})
    (station,) = view.snapshot()["workstations"]
    tubes = {t["tube"]: {tuple(s["slot"]): s for s in t["slots"]} for t in station["panel_view"]["tubes"]}
    assert tubes[0][(0, 0)]["state"] == "planted" and tubes[0][(0, 0)]["last"]["task_id"] == 2
    assert tubes[0][(0, 1)]["current"] and not tubes[0][(0, 0)]["current"]
    assert tubes[1][(1, 0)]["state"] == "skipped" and tubes[1][(1, 0)]["note"] == "not planned"
    assert tubes[1][(1, 1)]["state"] == "needs_attention"
    assert (
        station["throughput"] == {"today_succeeded": 1}
        and station["events"][0]["text"] == "panel P1 released: 1 done, 1 skipped (job_done)"
    )


def test_events_and_liveliness_say_what_to_ask_again():
    board = StatusBoard()
    view = FarmView(board)
    ws = "cvf/a/ws0"
    board.update(ws, {"state": "idle", "panel": None}, time.time())
    first = {w[2] for w in view.wants()}
    assert first == {"tasks", "demonstrations"} and view.wants() == []  # asked once
    view.on_event(
        ws, {"event": "task_result", "panel_id": "P7", "slot": [0, 0], "succeeded": True, "verdict": "seated"}
    )
    assert {(w[2], json.dumps(w[3])) for w in view.wants()} == {
        ("slot_registry", '{"panel_id": "P7"}'),
        ("tasks", '{"limit": 100}'),
    }
    view.on_event(ws, {"event": "demonstration_activated", "demonstration_id": 3})
    assert [w[2] for w in view.wants()] == ["demonstrations"]
    view.on_alive(ws, True)  # back on the bus: everything again
    assert {w[2] for w in view.wants()} == {"slot_registry", "tasks", "demonstrations"}
    view.on_action(ws, "pause", {"ok": False, "error": {"code": "StateError", "message": "not now"}})
    assert view.snapshot()["workstations"][0]["events"][0]["text"] == "farmer: pause refused: not now"


# --- options ------------------------------------------------------------------------------
def test_web_options_are_checked_at_start_up(tmp_path):
    with pytest.raises(ConfigError, match="at least 12 characters"):
        WebConfig(token="short")
    with pytest.raises(ConfigError, match="not both"):
        WebConfig(token=TOKEN, token_file=str(tmp_path / "t"))
    with pytest.raises(ConfigError, match="cannot read a token"):
        WebConfig(token_file=str(tmp_path / "missing"))
    (tmp_path / "token").write_text(TOKEN + "\n")
    assert WebConfig(token_file=str(tmp_path / "token")).login_token() == TOKEN
    assert WebConfig().login_token() is None
    bad = tmp_path / "web.toml"
    bad.write_text("[web]\nport = 8080\ncolour = 'green'\n")
    with pytest.raises(ConfigError, match=r"unknown option\(s\) \['colour'\]"):
        load_web_config(bad)
    bad.write_text("[web]\nport = 'eighty'\n")
    with pytest.raises(ConfigError, match="port"):
        load_web_config(bad)
    good = tmp_path / "ok.toml"
    good.write_text(f"[web]\nport = 9000\nkey = ['cvf/site1/*']\ntoken = '{TOKEN}'\n")
    cfg = load_web_config(good, port=None, host="0.0.0.0")
    assert (cfg.port, cfg.host, cfg.key, cfg.login_token()) == (9000, "0.0.0.0", ["cvf/site1/*"], TOKEN)


def test_the_shipped_web_config_loads():
    from pathlib import Path

    cfg = load_web_config(Path(__file__).resolve().parents[1] / "config" / "web.toml")
    assert cfg.port == 8080 and cfg.login_token() is None


# --- over HTTP, against a simulated workstation -------------------------------------------
def _http(url: str, body: dict | None = None, headers: dict | None = None) -> tuple[int, dict]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json", **(headers or {})})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def _wait(what, timeout_s: float = 20.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = what()
        if got:
            return got
        time.sleep(0.1)
    raise AssertionError("timed out")


@pytest.fixture
def dashboard(make_cell):
    """A workstation and the dashboard, both clients of one router (the farm's layout)."""
    from cvfd.bus.transport import open_router
    from cvfd.web import Dashboard

    router_endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([router_endpoint])
    try:
        cell = make_cell(bus=True, prefix="cvf/test/web", save_captures=True, router=router_endpoint)
        cell.client()
        config = WebConfig(port=0, connect=[router_endpoint], key=["cvf/test/**"], token=TOKEN, stale_after_s=30.0)
        with Dashboard(config) as d:
            yield cell, d, (make_cell, router_endpoint)
    finally:
        router.close()


def _station(d) -> dict | None:
    status, farm = _http(d.url + "api/farm")
    assert status == 200
    return next((w for w in farm["workstations"] if w["prefix"] == "cvf/test/web"), None)


def test_the_dashboard_shows_a_job_refuses_actions_without_the_token_and_leaves_when_the_cell_does(dashboard):
    cell, d, (make_cell, router_endpoint) = dashboard
    ws = _wait(lambda: (s := _station(d)) and s["state"] == "idle" and s["demonstrations"] and s)
    assert ws["health"] == "OK" and any(x["active"] for x in ws["demonstrations"])
    # an action without login: refused, nothing sent; bad token refused; a bad payload refused here
    action = {"workstation": "cvf/test/web", "command": "pause", "payload": {}}
    assert _http(d.url + "api/action", action)[0] == 401
    assert _http(d.url + "api/login", {"token": "wrong-token-xxxx"})[0] == 401
    bearer = {"Authorization": f"Bearer {TOKEN}"}
    status, reply = _http(d.url + "api/action", {**action, "command": "estop"}, bearer)
    assert status == 400 and "expected one of" in reply["error"]["message"]  # no e-stop button here
    status, reply = _http(
        d.url + "api/action", {**action, "command": "slot_clear", "payload": {"panel_id": "P 1"}}, bearer
    )
    assert status == 400 and reply["error"]["code"] in ("missing_field", "bad_value")
    status, reply = _http(d.url + "api/action", {**action, "workstation": "cvf/nobody"}, bearer)
    assert status == 404
    status, reply = _http(d.url + "api/action", action, bearer)  # idle: the daemon refuses a pause
    assert status == 502 and reply["error"]["code"] == "StateError"
    # a job: the registry, the history and the evidence reach the page
    cell.cmd("panel_arrival", panel_id=PANEL, spec=SPEC, job="transplant", slots=[[1, 1]])
    cell.wait_state("idle", timeout_s=90.0)

    def planted():
        s = _station(d)
        slots = {tuple(x["slot"]): x for t in (s["panel_view"] or {}).get("tubes", []) for x in t["slots"]}
        return s if slots.get((1, 1), {}).get("state") == "planted" and s["history"] else None

    ws = _wait(planted, 30.0)
    task = ws["history"][0]
    assert task["slot"] == [1, 1] and task["status"] == "succeeded" and ws["throughput"]["today_succeeded"] == 1
    status, evidence = _http(f"{d.url}api/evidence?ws=cvf/test/web&task={task['task_id']}")
    assert status == 200 and [i["role"] for i in evidence["images"]][:1] == ["fit"]
    assert _http(f"{d.url}api/evidence?ws=cvf/test/web&task=x1")[0] == 400
    too_big = "9" * 16  # past JSON's exact integers: refused here, never sent
    assert _http(f"{d.url}api/evidence?ws=cvf/test/web&task={too_big}")[0] == 400
    # the farmer's other actions: a mended slot cleared, a demonstration activated
    cell.ws.store.set_slot(PANEL, (3, 3), "unknown")
    clear = {"panel_id": PANEL, "slot": [3, 3], "state": "empty", "note": "looked: nothing there"}
    status, reply = _http(d.url + "api/action", {**action, "command": "slot_clear", "payload": clear}, bearer)
    assert status == 200 and reply["state"] == "empty" and cell.ws.store.slot(PANEL, (3, 3)).state == "empty"
    demo_id = ws["demonstrations"][0]["demonstration_id"]
    payload = {"demonstration_id": demo_id}
    status, reply = _http(
        d.url + "api/action", {**action, "command": "demonstration_activate", "payload": payload}, bearer
    )
    assert status == 200 and reply["active_ids"] == [demo_id]
    # the cell leaves the bus: shown lost (its liveliness token went), not silently stale
    cell.close()
    ws = _wait(lambda: (s := _station(d)) and s["health"] == "GONE" and s, 15.0)
    assert ws["alive"] is False
    # ... and comes back (a restarted daemon, its own store): live again, asked afresh
    make_cell(bus=True, prefix="cvf/test/web", router=router_endpoint).client()
    ws = _wait(lambda: (s := _station(d)) and s["health"] == "OK" and s["alive"] and not s["history"] and s, 20.0)
    assert ws["state"] == "idle"


def test_a_dashboard_without_a_token_is_read_only(make_cell):
    from cvfd.web import Dashboard

    cell = make_cell(bus=True, prefix="cvf/test/webro")
    cell.client()
    with Dashboard(WebConfig(port=free_port(), connect=[cell.endpoint], key=["cvf/test/webro"])) as d:
        _wait(lambda: (s := _http(d.url + "api/farm")[1]["workstations"]) and s[0]["state"] == "idle")
        status, reply = _http(d.url + "api/action", {"workstation": "cvf/test/webro", "command": "pause"})
        assert status == 403 and "token_file" in reply["error"]["message"]
        assert _http(d.url + "api/session")[1] == {"logged_in": False, "actions_enabled": False}
