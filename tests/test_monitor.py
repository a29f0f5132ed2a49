"""``cvfd monitor``: the status board (pure), the table, the options, and the live view
over loopback Zenoh with real daemon buses."""

from __future__ import annotations

import argparse
import io
import json
import re
import socket
import threading
import time

import pytest

from cvfd.bus.transport import Bus, BusConfig, BusError
from cvfd.cli.monitor import (
    CLEAR_SCREEN,
    Health,
    Monitor,
    MonitorConfig,
    Row,
    StatusBoard,
    add_arguments,
    config_from_args,
    display_width,
    format_duration,
    main,
    render,
    run_monitor,
)
from cvfd.errors import ConfigError

T0 = 1_765_570_000.0
ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")

FULL = {
    "workstation": "cvf/site0/ws0",
    "state": "job_executing",
    "since": T0,
    "panel": "P1",
    "job": "transplant",
    "slot": [1, 2],
    "progress": {"done": 3, "skipped": 1, "total": 19},
    "last_error": "grasp failed on slot 1,1",
    "counts": {"slots_done": 10, "slots_skipped": 2, "faults": 0, "estops": 0},
    "pause_pending": False,
    "alerts": [],
    "time": T0 + 1.2,
    "uptime_s": 12.5,
    "seq": 42,
}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(pred, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def row(board: StatusBoard, prefix: str, now: float) -> Row:
    (r,) = [r for r in board.rows(now) if r.prefix == prefix]
    return r


# --- StatusBoard ----------------------------------------------------------------------
def test_full_status_row():
    b = StatusBoard(stale_after_s=5.0)
    assert b.update("cvf/site0/ws0", dict(FULL), received_at=T0 + 1.5)
    r = row(b, "cvf/site0/ws0", T0 + 2.0)
    assert (r.health, r.state, r.panel, r.job, r.slot) == (Health.OK, "job_executing", "P1", "transplant", "1,2")
    assert r.progress == "3/19 (1 skipped)"
    # daemon clock up to publishing (1.2 s) + our age of the sample (0.5 s)
    assert r.time_in_state_s == pytest.approx(1.7)
    assert r.last_error == "grasp failed on slot 1,1"
    assert r.alerts == () and r.pause_pending is False
    assert r.age_s == pytest.approx(0.5) and r.alive is None


def test_time_in_state_robust_to_clock_skew():
    b = StatusBoard()
    # the daemon's clock is 1 h behind ours: time in state still from its own clock
    b.update("cvf/a/b", {"state": "idle", "since": 100.0, "time": 110.0}, received_at=T0)
    assert row(b, "cvf/a/b", T0 + 5).time_in_state_s == pytest.approx(15.0)
    # without "time": our clock minus "since", never negative
    b.update("cvf/a/c", {"state": "idle", "since": T0 + 100}, received_at=T0)
    assert row(b, "cvf/a/c", T0 + 1).time_in_state_s == 0.0
    b.update("cvf/a/d", {"state": "idle", "since": T0 - 30}, received_at=T0)
    assert row(b, "cvf/a/d", T0).time_in_state_s == pytest.approx(30.0)


@pytest.mark.parametrize(
    "status,health",
    [
        ({"state": "idle"}, Health.OK),
        ({"state": "fault"}, Health.FAULT),
        ({"state": "estopped"}, Health.ESTOP),
        ({"state": "estopped", "alerts": ["x"]}, Health.ESTOP),
        ({"state": "fault", "alerts": ["in fault for 320 s (alert after 300 s)"]}, Health.FAULT),
        ({"state": "idle", "alerts": ["in fault for 320 s (alert after 300 s)"]}, Health.ALERT),
        ({"state": "idle", "alerts": []}, Health.OK),
        ({}, Health.OK),
    ],
)
def test_health_from_state_and_alerts(status, health):
    b = StatusBoard()
    b.update("cvf/s/w", status, T0)
    assert row(b, "cvf/s/w", T0 + 0.1).health is health


def test_stale_detection_and_heartbeat():
    b = StatusBoard(stale_after_s=5.0)
    b.update("cvf/s/w", {"state": "idle"}, T0)
    assert row(b, "cvf/s/w", T0 + 4.9).health is Health.OK
    r = row(b, "cvf/s/w", T0 + 5.1)
    assert r.health is Health.SILENT and r.state == "idle" and r.age_s == pytest.approx(5.1)
    b.update("cvf/s/w", {"state": "idle"}, T0 + 6)  # a heartbeat
    assert row(b, "cvf/s/w", T0 + 6.5).health is Health.OK
    # stale beats fault: the state shown is old
    b.update("cvf/s/w", {"state": "fault"}, T0 + 7)
    assert row(b, "cvf/s/w", T0 + 20).health is Health.SILENT


def test_liveliness_loss_and_return():
    b = StatusBoard(stale_after_s=5.0)
    b.set_alive("cvf/s/w", True, T0)
    b.update("cvf/s/w", {"state": "job_ready"}, T0 + 0.1)
    assert row(b, "cvf/s/w", T0 + 1).alive is True
    b.set_alive("cvf/s/w", False, T0 + 1)
    r = row(b, "cvf/s/w", T0 + 1.5)
    assert r.health is Health.GONE and r.alive is False and r.gone_for_s == pytest.approx(0.5)
    assert r.state == "job_ready"  # last known, still shown
    assert row(b, "cvf/s/w", T0 + 60).health is Health.GONE  # gone beats silent
    # a status after the token dropped: someone is publishing again
    b.update("cvf/s/w", {"state": "booting"}, T0 + 2)
    assert row(b, "cvf/s/w", T0 + 2.1).health is Health.OK
    b.set_alive("cvf/s/w", False, T0 + 3)
    b.set_alive("cvf/s/w", True, T0 + 4)
    assert row(b, "cvf/s/w", T0 + 4.1).health is Health.OK


def test_token_without_status_waits_then_silent():
    b = StatusBoard(stale_after_s=2.0)
    b.set_alive("cvf/s/w", True, T0)
    r = row(b, "cvf/s/w", T0 + 1)
    assert r.health is Health.WAITING and r.state == "?" and r.progress == "?" and r.age_s is None
    assert row(b, "cvf/s/w", T0 + 3).health is Health.SILENT
    b.set_alive("cvf/s/x", False, T0)
    assert row(b, "cvf/s/x", T0).health is Health.GONE


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xff\xfe",
        b"{not json",
        b"[1, 2]",
        b"null",
        b'"idle"',
        b"42",
        b"true",
        b"[" * 100_000 + b"]" * 100_000,
        b"{" + b'"a":' * 10,
    ],
)
def test_garbage_payloads_counted_and_ignored(payload):
    b = StatusBoard()
    assert b.update_payload("cvf/s/w", payload, T0) is False
    assert b.ignored == 1 and b.rows(T0) == [] and len(b) == 0


def test_garbage_does_not_replace_good_status():
    b = StatusBoard()
    b.update_payload("cvf/s/w", json.dumps({"state": "idle"}).encode(), T0)
    b.update_payload("cvf/s/w", b"\x00garbage", T0 + 1)
    b.update("cvf/s/w", ["not", "a", "dict"], T0 + 1)
    b.update("", {"state": "idle"}, T0 + 1)
    b.update(None, {"state": "idle"}, T0 + 1)  # type: ignore[arg-type]
    b.update("cvf/s/w", {"state": "x"}, float("nan"))
    assert b.ignored == 5
    assert row(b, "cvf/s/w", T0 + 1).state == "idle"


def test_wrong_types_show_question_marks():
    b = StatusBoard()
    bad = {
        "state": 5,
        "panel": ["P1"],
        "job": {"x": 1},
        "slot": [1],
        "since": "yesterday",
        "progress": {"done": "3", "total": 19},
        "last_error": 42,
        "alerts": {"a": 1},
        "pause_pending": "yes",
        "time": None,
        "counts": "many",
        "seq": "x",
        "extra": object.__name__,
    }
    b.update("cvf/s/w", bad, T0)
    r = row(b, "cvf/s/w", T0)
    assert (r.state, r.panel, r.job, r.slot, r.progress) == ("?", "?", "?", "?", "?")
    assert r.time_in_state_s is None and r.last_error == "?" and r.pause_pending is False
    assert len(r.alerts) == 1 and r.alerts[0].startswith("?")
    assert r.health is Health.ALERT  # a malformed alerts field is itself worth a look
    render(b.rows(T0), T0)


@pytest.mark.parametrize(
    "field_,value,text",
    [
        ("slot", [True, 2], "?"),
        ("slot", [1, 2, 3], "?"),
        ("slot", "1,2", "?"),
        ("slot", None, "-"),
        ("slot", [0, 9999], "0,9999"),
        ("progress", {"done": True, "total": 2}, "?"),
        ("progress", {"done": 2, "total": 2}, "2/2"),
        ("progress", {"done": 2, "total": 2, "skipped": "1"}, "2/2"),
        ("progress", [1, 2], "?"),
        ("progress", None, "-"),
        ("panel", None, "-"),
        ("panel", "", "?"),
        ("panel", 7, "?"),
        ("job", "harvest", "harvest"),
    ],
)
def test_field_formats(field_, value, text):
    b = StatusBoard()
    b.update("cvf/s/w", {"state": "idle", field_: value}, T0)
    assert getattr(row(b, "cvf/s/w", T0), field_) == text


def test_missing_fields_and_non_finite_numbers():
    b = StatusBoard()
    b.update("cvf/s/w", {"state": "idle", "since": float("nan"), "time": float("inf")}, T0)
    r = row(b, "cvf/s/w", T0)
    assert (r.panel, r.job, r.slot, r.progress) == ("?", "?", "?", "?")
    assert r.time_in_state_s is None and r.last_error is None and r.alerts == ()
    b.update("cvf/s/v", {"state": "idle", "since": T0, "time": float("nan")}, T0)
    assert row(b, "cvf/s/v", T0 + 2).time_in_state_s == pytest.approx(2.0)


def test_terminal_escapes_in_payload_are_neutralized():
    b = StatusBoard()
    b.update(
        "cvf/s/w",
        {"state": "\x1b[2Jidle", "panel": "P\n1", "last_error": "bad\x07\x1b]0;owned\x07", "alerts": ["\x1b[31mred"]},
        T0,
    )
    r = row(b, "cvf/s/w", T0)
    text = render(b.rows(T0), T0)
    for s in (r.state, r.panel, r.last_error, *r.alerts, text):
        assert "\x1b" not in s and "\x07" not in s
    assert text.count("\n") == len(text.splitlines()) - 1
    assert r.panel == "P 1"


def test_long_text_is_bounded():
    b = StatusBoard()
    b.update("cvf/s/w", {"state": "x" * 10_000, "last_error": "e" * 1_000_000, "alerts": ["a"] * 1000}, T0)
    r = row(b, "cvf/s/w", T0)
    assert len(r.state) <= 200 and len(r.last_error) <= 200 and len(r.alerts) <= 20


def test_rows_sorted_by_prefix():
    b = StatusBoard()
    for p in ("cvf/site1/ws0", "cvf/site0/ws10", "cvf/site0/ws2", "cvf/site0/ws1"):
        b.update(p, {"state": "idle"}, T0)
    b.set_alive("cvf/a/ws", True, T0)
    assert [r.prefix for r in b.rows(T0)] == sorted(
        ["cvf/site1/ws0", "cvf/site0/ws10", "cvf/site0/ws2", "cvf/site0/ws1", "cvf/a/ws"]
    )
    assert b.prefixes() == [r.prefix for r in b.rows(T0)]


def test_get_answer_does_not_replace_newer_sample():
    b = StatusBoard()
    b.update("cvf/s/w", {"state": "job_planning"}, T0 + 1)  # published after the get was sent
    assert b.update("cvf/s/w", {"state": "idle"}, T0 + 2, requested_at=T0) is False
    assert row(b, "cvf/s/w", T0 + 2).state == "job_planning"
    assert b.update("cvf/s/w", {"state": "idle"}, T0 + 3, requested_at=T0 + 2) is True
    assert row(b, "cvf/s/w", T0 + 3).state == "idle"
    assert b.update("cvf/s/new", {"state": "idle"}, T0, requested_at=T0 - 1) is True


def test_board_is_thread_safe():
    b = StatusBoard()
    errors: list[BaseException] = []

    def writer(k: int) -> None:
        try:
            for i in range(300):
                b.update(f"cvf/s/w{k}", {"state": "idle", "seq": i}, T0 + i)
                b.set_alive(f"cvf/s/w{k}", i % 2 == 0, T0 + i)
                b.update_payload(f"cvf/s/w{k}", b"junk", T0 + i)
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    def reader() -> None:
        try:
            for _ in range(100):
                render(b.rows(T0 + 100), T0 + 100)
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(4)] + [threading.Thread(target=reader)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=10)
    assert not errors
    assert len(b) == 4 and b.ignored == 1200


def test_board_rejects_bad_stale_after():
    for bad in (0, -1, True, "5"):
        with pytest.raises(ConfigError):
            StatusBoard(stale_after_s=bad)  # type: ignore[arg-type]


# --- render ---------------------------------------------------------------------------
def _board() -> StatusBoard:
    b = StatusBoard(stale_after_s=5.0)
    full = dict(
        FULL,
        last_error="perception refused: " + "segment mask too small " * 20,
        alerts=["in fault for 320 s (alert after 300 s)"],
        pause_pending=True,
    )
    b.update("cvf/site0/ws0", full, T0 + 1.5)
    b.update("cvf/site0/ws1", {"state": "fault", "since": T0 - 400}, T0 - 10)
    b.update("cvf/site0/ws2", {"state": "estopped"}, T0 + 2)
    b.set_alive("cvf/site0/ws3", False, T0 + 1)
    b.update("cvf/site1/a-workstation-with-a-really-long-name", {"state": "idle", "panel": "面板一二三四五"}, T0 + 2)
    return b


@pytest.mark.parametrize("width", [100, 80, 60, 30])
def test_render_fits_width(width):
    b = _board()
    for color in (False, True):
        text = render(
            b.rows(T0 + 2),
            T0 + 2,
            width=width,
            color=color,
            ignored=3,
            source="cvf/** via tcp/127.0.0.1:7447, tcp/10.0.0.1:7447",
        )
        for line in text.splitlines():
            assert display_width(ANSI.sub("", line)) <= width, line


def test_render_contents():
    b = _board()
    text = render(b.rows(T0 + 2), T0 + 2, ignored=3, source="cvf/** via tcp/127.0.0.1:7447")
    lines = text.splitlines()
    assert lines[0].startswith("cvfd monitor ") and "5 workstations" in lines[0]
    assert lines[1] == "watching cvf/** via tcp/127.0.0.1:7447; 3 unreadable payloads ignored"
    assert time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(T0 + 2)) in lines[0]
    for word in ("HEALTH", "WORKSTATION", "STATE", "PANEL", "JOB", "SLOT", "PROGRESS", "IN STATE"):
        assert word in text
    ws0 = next(line for line in lines if "cvf/site0/ws0" in line)
    for cell in ("ALERT", "job_executing", "P1", "transplant", "1,2", "3/19 (1 skipped)"):
        assert cell in ws0
    assert "in fault for 320 s (alert after 300 s)" in text
    assert "pause pending" in text
    err = next(line for line in lines if "perception refused" in line)
    assert err.endswith("…")
    assert re.search(r"SILENT\s+cvf/site0/ws1\s+fault", text)
    assert "last status 12s ago" in text
    assert re.search(r"ESTOP\s+cvf/site0/ws2\s+estopped", text)
    assert re.search(r"GONE\s+cvf/site0/ws3", text) and "liveliness token dropped 1s ago" in text
    assert "cvf/site1/a-workstati…" in text and "\x1b" not in text
    # rows in prefix order
    order = [line.split()[1] for line in lines if line.split() and line.split()[0] in {h.value for h in Health}]
    assert order == sorted(order)


def test_render_colour_only_when_asked():
    b = _board()
    plain = render(b.rows(T0 + 2), T0 + 2)
    coloured = render(b.rows(T0 + 2), T0 + 2, color=True)
    assert "\x1b[" not in plain and "\x1b[" in coloured
    assert ANSI.sub("", coloured) == plain


def test_render_empty():
    text = render([], T0)
    assert "0 workstations" in text and "(no workstation seen yet)" in text


@pytest.mark.parametrize(
    "s,text",
    [
        (None, "?"),
        (float("nan"), "?"),
        (0, "0s"),
        (59.9, "59s"),
        (61, "1m01s"),
        (3600 * 2 + 300, "2h05m"),
        (86400 * 3 + 3600 * 4, "3d04h"),
        (-3, "0s"),
    ],
)
def test_format_duration(s, text):
    assert format_duration(s) == text


# --- configuration and options ----------------------------------------------------------
@pytest.mark.parametrize(
    "endpoint",
    [
        "nonsense",
        "foo/bar",
        "tcp/127.0.0.1",
        "tcp/127.0.0.1:99999",
        "tcp/127.0.0.1:0",
        "tcp/:7447",
        "",
        5,
        None,
        "tcp/a b:1",
    ],
)
def test_bad_endpoint_is_config_error(endpoint):
    with pytest.raises(ConfigError, match="endpoint"):
        MonitorConfig(connect=[endpoint])


@pytest.mark.parametrize("connect", [[], "tcp/127.0.0.1:7447", None])
def test_bad_connect_list(connect):
    with pytest.raises(ConfigError, match="connect"):
        MonitorConfig(connect=connect)


@pytest.mark.parametrize("key", ["", "  ", "cvf//ws0", "cvf/**/**", "/cvf", "cvf/", 5, None, []])
def test_bad_key_is_config_error(key):
    with pytest.raises(ConfigError, match="key"):
        MonitorConfig(key_expr=key)


def test_good_config():
    c = MonitorConfig(
        key_expr=["cvf/site0/ws0/status", "cvf/**", "cvf/site1/*/alive", "cvf/**"],
        connect=["tcp/127.0.0.1:7447", "tcp/[::1]:7448", "tls/router.farm:7447"],
    )
    assert c.keys == ("cvf/**",)  # the others are inside cvf/**
    assert MonitorConfig(key_expr=["cvf/a/b/status", "cvf/c/*"]).keys == ("cvf/a/b", "cvf/c/*")
    assert MonitorConfig().keys == ("cvf/**",) and MonitorConfig().endpoints == ("tcp/127.0.0.1:7447",)
    bc = c.bus_config()
    assert bc.listen == [] and bc.connect == list(c.endpoints)
    for bad in (
        dict(stale_after_s=0),
        dict(stale_after_s=True),
        dict(mode="router"),
        dict(tls_cert="c.pem"),
        dict(query_timeout_s=0),
    ):
        with pytest.raises(ConfigError):
            MonitorConfig(**bad)


def test_arguments_to_config():
    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(
        [
            "--connect",
            "tcp/127.0.0.1:1000",
            "--connect",
            "tcp/127.0.0.1:1001",
            "--key",
            "cvf/test/**",
            "--key",
            "cvf/other/ws",
            "--once",
            "--interval",
            "0.5",
            "--stale-after",
            "2",
            "--color",
            "never",
        ]
    )
    c = config_from_args(args)
    assert c.endpoints == ("tcp/127.0.0.1:1000", "tcp/127.0.0.1:1001")
    assert c.keys == ("cvf/test/**", "cvf/other/ws") and c.stale_after_s == 2.0
    assert args.once is True and args.interval == 0.5 and args.color == "never"
    d = config_from_args(p.parse_args([]))
    assert d.keys == ("cvf/**",) and d.endpoints == ("tcp/127.0.0.1:7447",) and d.stale_after_s == 5.0


def test_main_bad_options_raise_config_error():
    p = argparse.ArgumentParser()
    add_arguments(p)
    with pytest.raises(ConfigError, match="endpoint"):
        main(p.parse_args(["--connect", "localhost:7447", "--once"]))
    with pytest.raises(ConfigError, match="key"):
        main(p.parse_args(["--key", "cvf//x", "--once"]))
    with pytest.raises(ConfigError, match="interval"):
        main(p.parse_args(["--interval", "0", "--connect", "tcp/127.0.0.1:1"]))


def test_unsupported_protocol_is_bus_error():
    with pytest.raises(BusError, match="cannot open the zenoh session"):
        Monitor(MonitorConfig(connect=["serial/ttyNOPE"]))


class FakeMonitor:
    def __init__(self, config: MonitorConfig):
        self.board = StatusBoard(config.stale_after_s)
        self.board.update("cvf/fake/ws", {"state": "idle"}, time.time() + 60)
        self.closed = False

    def close(self) -> None:
        self.closed = True


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_run_loop_redraws_with_separator_or_clear():
    made: list[FakeMonitor] = []

    def factory(c):
        made.append(FakeMonitor(c))
        return made[-1]

    cfg = MonitorConfig(stale_after_s=0.05)
    out = io.StringIO()
    assert run_monitor(cfg, once=False, interval_s=0.05, out=out, max_iterations=3, monitor_factory=factory) == 0
    text = out.getvalue()
    assert text.count("cvf/fake/ws") == 3 and text.count("-" * 100 + "\n") == 2 and CLEAR_SCREEN not in text
    assert "\x1b" not in text and made[-1].closed
    tty = Tty()
    assert run_monitor(cfg, interval_s=0.05, out=tty, max_iterations=2, width=100, monitor_factory=factory) == 0
    assert tty.getvalue().count(CLEAR_SCREEN) == 2 and "\x1b[32m" in tty.getvalue()  # colour on a TTY
    assert made[-1].closed


def test_run_loop_ctrl_c_returns_0_and_closes():
    made: list[FakeMonitor] = []

    class Interrupting(io.StringIO):
        def write(self, s):
            if self.getvalue():
                raise KeyboardInterrupt
            return super().write(s)

    def factory(c):
        made.append(FakeMonitor(c))
        return made[-1]

    out = Interrupting()
    assert run_monitor(MonitorConfig(stale_after_s=0.05), interval_s=0.05, out=out, monitor_factory=factory) == 0
    assert made[0].closed and "cvf/fake/ws" in out.getvalue()


# --- live, over loopback Zenoh ------------------------------------------------------------
class Commands:
    """A daemon command handler that records what reached it (the monitor must send none)."""

    def __init__(self):
        self.names: list[str] = []

    def __call__(self, command):
        self.names.append(command.name)
        return {}


@pytest.fixture
def two_buses():
    buses: list[Bus] = []
    handlers = [Commands(), Commands()]
    endpoints = []
    try:
        for name, h in zip(("wsA", "wsB"), handlers):
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            buses.append(Bus(BusConfig(prefix=f"cvf/test/{name}", listen=[endpoint], heartbeat_s=0.1), h))
            endpoints.append(endpoint)
        buses[0].publish_status({"workstation": "cvf/test/wsA", "state": "idle", "since": time.time()})
        buses[1].publish_status(
            {
                "workstation": "cvf/test/wsB",
                "state": "job_executing",
                "panel": "P7",
                "job": "harvest",
                "slot": [0, 3],
                "progress": {"done": 1, "total": 4},
                "since": time.time(),
            }
        )
        yield buses, endpoints, handlers
    finally:
        for b in buses:
            b.close()


def test_monitor_sees_both_workstations_and_one_going(two_buses):
    buses, endpoints, handlers = two_buses
    with Monitor(MonitorConfig(key_expr="cvf/test/**", connect=endpoints, stale_after_s=1.0)) as mon:

        def states():
            return {r.prefix: (r.health, r.state) for r in mon.rows()}

        assert wait_for(
            lambda: states() == {"cvf/test/wsA": (Health.OK, "idle"), "cvf/test/wsB": (Health.OK, "job_executing")}, 3.0
        ), states()
        rb = next(r for r in mon.rows() if r.prefix == "cvf/test/wsB")
        assert (rb.panel, rb.job, rb.slot, rb.progress, rb.alive) == ("P7", "harvest", "0,3", "1/4", True)
        buses[0].publish_status({"state": "fault", "last_error": "reflex: cartesian_reflex"})
        assert wait_for(lambda: states()["cvf/test/wsA"] == (Health.FAULT, "fault"), 2.0), states()
        assert "reflex: cartesian_reflex" in render(mon.rows(), time.time())
        buses[1].close()
        assert wait_for(lambda: states()["cvf/test/wsB"][0] in (Health.GONE, Health.SILENT), 3.0), states()
        assert states()["cvf/test/wsA"][0] is Health.FAULT  # the other one is unaffected
        assert mon.board.ignored == 0
    assert handlers[0].names == [] and handlers[1].names == []  # watching sent no command


def test_late_joiner_gets_status_without_waiting_for_heartbeat():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    handler = Commands()
    # a heartbeat far beyond the test: only the monitor's get can bring the status
    with Bus(
        BusConfig(prefix="cvf/test/late", listen=[endpoint], heartbeat_s=60),
        handler,
        initial_status={"state": "teaching", "panel": None},
    ):
        with Monitor(MonitorConfig(key_expr="cvf/**", connect=[endpoint], stale_after_s=30)) as mon:
            assert wait_for(
                lambda: [(r.prefix, r.state) for r in mon.rows()] == [("cvf/test/late", "teaching")], 3.0
            ), mon.rows()
            assert mon.rows()[0].panel == "-"
    assert handler.names == []


def test_monitor_counts_garbage_published_on_a_status_key():
    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Bus(
        BusConfig(prefix="cvf/test/ws", listen=[endpoint], heartbeat_s=0.1),
        Commands(),
        initial_status={"state": "idle"},
    ) as bus:
        with Monitor(MonitorConfig(key_expr="cvf/test/*", connect=[endpoint])) as mon:
            # the row may come from the token or the get before the subscription reaches the
            # daemon: wait for a published (not queried) status first
            bus.publish_status({"state": "job_ready"})
            assert wait_for(lambda: [r.state for r in mon.rows()] == ["job_ready"], 3.0)
            # a rogue publisher on the daemon's session, on another workstation's key
            bus._session.put("cvf/test/rogue/status", b"\xff not json")
            bus._session.put("cvf/test/rogue/status", b"[1, 2, 3]")
            assert wait_for(lambda: mon.board.ignored >= 2, 3.0)
            assert [r.prefix for r in mon.rows()] == ["cvf/test/ws"]
            assert isinstance(zenoh.SampleKind.PUT, zenoh.SampleKind)


def test_run_once_with_a_workstation(two_buses):
    _, endpoints, _ = two_buses
    out, err = io.StringIO(), io.StringIO()
    cfg = MonitorConfig(key_expr=["cvf/test/wsA", "cvf/test/wsB"], connect=endpoints, stale_after_s=0.5)
    assert run_monitor(cfg, once=True, out=out, err=err) == 0
    text = out.getvalue()
    assert "2 workstations" in text and "cvf/test/wsA" in text and "job_executing" in text
    assert err.getvalue() == "" and "\x1b" not in text


def test_run_once_with_nothing_says_what_was_tried():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out, err = io.StringIO(), io.StringIO()
    t0 = time.monotonic()
    rc = run_monitor(
        MonitorConfig(key_expr="cvf/test/**", connect=[endpoint], stale_after_s=0.2), once=True, out=out, err=err
    )
    assert rc == 1
    assert time.monotonic() - t0 < 3.0
    assert "0 workstations" in out.getvalue()
    msg = err.getvalue()
    assert "no workstation seen" in msg and "cvf/test/**" in msg and endpoint in msg


def test_tls_options_reach_the_zenoh_configuration():
    import argparse

    from cvfd.bus.transport import zenoh_config_dict
    from cvfd.cli.monitor import add_arguments, config_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(
        [
            "--connect",
            "tls/router.farm.local:7447",
            "--tls-root-ca",
            "/etc/cvfd/tls/ca.pem",
            "--tls-cert",
            "/etc/cvfd/tls/farmer.pem",
            "--tls-key",
            "/etc/cvfd/tls/farmer.key",
        ]
    )
    doc = zenoh_config_dict(config_from_args(args).bus_config())
    tls = doc["transport"]["link"]["tls"]
    assert tls["root_ca_certificate"] == "/etc/cvfd/tls/ca.pem"
    assert tls["connect_certificate"] == "/etc/cvfd/tls/farmer.pem" and tls["enable_mtls"] is True
    assert doc["connect"]["endpoints"] == ["tls/router.farm.local:7447"]
