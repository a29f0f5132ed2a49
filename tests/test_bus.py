"""The Zenoh bus over loopback: commands, errors, flood, status, heartbeat, config."""

from __future__ import annotations

import json
import os
import socket
import threading
import time

import pytest

from cvfd.bus.transport import Bus, BusClient, BusConfig, BusError, zenoh_config
from cvfd.bus.protocol import Command, MAX_PAYLOAD_BYTES
from cvfd.errors import ConfigError, PlanningError

PREFIX = "cvf/test/ws1"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Recorder:
    def __init__(self):
        self.commands: list[Command] = []
        self.lock = threading.Lock()

    def __call__(self, command: Command) -> dict:
        if command.name == "abort":
            raise PlanningError("nothing to abort")
        if command.name == "reset":
            raise RuntimeError("bug in the daemon")
        if command.name == "teach_stop":
            return "not a dict"  # type: ignore[return-value]
        with self.lock:
            self.commands.append(command)
        return {"accepted": command.name, "ok": False}  # "ok" from the handler is ignored


def wait_for(pred, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


@pytest.fixture
def bus_pair():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rec = Recorder()
    bus = Bus(BusConfig(prefix=PREFIX, listen=[endpoint], heartbeat_s=0.1), rec, initial_status={"state": "booting"})
    client = None
    try:
        client = BusClient(BusConfig(prefix=PREFIX, listen=[], connect=[endpoint]))
        # the peers connect asynchronously: wait until a command goes through
        assert wait_for(lambda: _try(client), 5.0), "client never reached the bus"
        yield bus, client, rec, endpoint
    finally:
        if client is not None:
            client.close()
        bus.close()


def _try(client) -> bool:
    try:
        return client.request("status", {}, timeout_s=0.5)["ok"] is True
    except BusError:
        return False


def test_valid_command_reaches_handler(bus_pair):
    bus, client, rec, _ = bus_pair
    payload = {"panel_id": "P-1", "spec": "std", "job": "transplant", "slots": [[0, 1], [2, 3]]}
    t0 = time.perf_counter()
    reply = client.request("panel_arrival", payload, timeout_s=2)
    rtt = time.perf_counter() - t0
    assert reply == {"ok": True, "accepted": "panel_arrival"}
    last = rec.commands[-1]
    assert last == Command(
        "panel_arrival", {"panel_id": "P-1", "spec": "std", "job": "transplant", "slots": [(0, 1), (2, 3)]}
    )
    assert rtt < 1.0
    # no payload at all = {}
    assert client.request("pause", b"", timeout_s=2)["ok"] is True


@pytest.mark.parametrize(
    "name,payload,code",
    [
        ("pause", os.urandom(256) + b"\xff", "not_json"),
        ("pause", b"{not json", "not_json"),
        ("pause", b"[1, 2]", "not_object"),
        ("panel_arrival", {"panel_id": "P-1"}, "missing_field"),
        ("panel_arrival", {"panel_id": "P 1!", "spec": "s", "job": "transplant", "slots": "all"}, "bad_value"),
        ("panel_arrival", {"panel_id": "P1", "spec": "s", "job": "dance", "slots": "all"}, "bad_value"),
        ("pause", {"force": True}, "unknown_field"),
        ("pause", b" " + b"x" * (MAX_PAYLOAD_BYTES + 10), "too_large"),
        ("panel_arrival", os.urandom(200_000), "too_large"),
        ("launch_missiles", {}, "unknown_command"),
    ],
)
def test_malformed_commands_get_error_replies(bus_pair, name, payload, code):
    bus, client, rec, _ = bus_pair
    n = len(rec.commands)
    reply = client.request(name, payload, timeout_s=2)
    assert reply["ok"] is False
    assert reply["error"]["code"] == code
    assert reply["error"]["message"]
    assert len(rec.commands) == n  # never reached the daemon
    assert client.request("resume", {}, timeout_s=2)["ok"] is True  # still serving


def test_a_message_over_the_transport_limit_is_dropped_unread(bus_pair):
    _, client, rec, _ = bus_pair
    n = len(rec.commands)
    with pytest.raises(BusError) as e:
        client.request("panel_arrival", os.urandom(1 << 20), timeout_s=1)
    assert e.value.code == "timeout"
    assert len(rec.commands) == n
    assert client.request("resume", {}, timeout_s=2)["ok"] is True  # the session goes on


def test_handler_failures_become_error_replies(bus_pair):
    _, client, _, _ = bus_pair
    reply = client.request("abort", {}, timeout_s=2)
    assert reply["ok"] is False and reply["error"]["code"] == "PlanningError"
    assert "nothing to abort" in reply["error"]["message"]
    reply = client.request("reset", {}, timeout_s=2)
    assert reply == {"ok": False, "error": {"code": "internal", "message": reply["error"]["message"]}}
    assert "RuntimeError" in reply["error"]["message"]
    assert client.request("teach_stop", {}, timeout_s=2)["error"]["code"] == "internal"
    assert client.request("pause", {}, timeout_s=2)["ok"] is True


def test_flood_then_status_still_published(bus_pair):
    bus, client, rec, _ = bus_pair
    results: list[bool] = []
    lock = threading.Lock()
    bodies = [b"garbage\x00", b"{}", b'{"x": 1}', b"null"]

    def worker(k: int) -> None:
        for i in range(250):
            name = "pause" if i % 2 else "nope"
            r = client.request(name, bodies[(i + k) % len(bodies)], timeout_s=5)
            with lock:
                results.append("ok" in r and (r["ok"] is True or "code" in r["error"]))

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=15)
    elapsed = time.perf_counter() - t0
    assert not any(t.is_alive() for t in threads)
    assert len(results) == 1000 and all(results), elapsed

    seen: list[dict] = []
    client.subscribe_status(seen.append)
    time.sleep(0.2)
    bus.publish_status({"state": "idle", "counts": {"flood": 1000}})
    assert wait_for(lambda: any(s.get("counts") == {"flood": 1000} for s in seen))


def test_late_joiner_gets_current_status(bus_pair):
    bus, _, _, endpoint = bus_pair
    bus.publish_status({"state": "executing", "panel": "P-7", "slot": [1, 2], "progress": 0.5})
    late = BusClient(BusConfig(prefix=PREFIX, listen=[], connect=[endpoint]))
    try:
        assert wait_for(lambda: late.latest_status(timeout_s=0.5) is not None, 5.0)
        assert late.latest_status(timeout_s=1) == {
            "state": "executing",
            "panel": "P-7",
            "slot": [1, 2],
            "progress": 0.5,
        }
    finally:
        late.close()


def test_heartbeat_republishes_and_events(bus_pair):
    bus, client, _, _ = bus_pair
    seen: list[dict] = []
    events: list[dict] = []
    client.subscribe_status(seen.append)
    client.subscribe_events(events.append)
    time.sleep(0.2)
    bus.publish_status({"state": "idle", "n": 1})
    # heartbeat_s = 0.1: several copies within a second without further publish_status
    assert wait_for(lambda: sum(1 for s in seen if s == {"state": "idle", "n": 1}) >= 3, 3.0)
    bus.publish_event({"type": "panel_done", "panel_id": "P-1"})
    assert wait_for(lambda: events == [{"type": "panel_done", "panel_id": "P-1"}])


def test_close_twice_and_context_manager():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Bus(BusConfig(prefix=PREFIX, listen=[endpoint]), lambda c: {}) as bus:
        bus.publish_status({"state": "idle"})
    bus.close()
    bus.close()
    with pytest.raises(BusError):
        bus.publish_status({"state": "idle"})
    client = BusClient(BusConfig(prefix=PREFIX, listen=[], connect=[endpoint]))
    client.close()
    client.close()


def test_request_without_daemon_times_out():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with BusClient(BusConfig(prefix=PREFIX, listen=[endpoint])) as client:
        with pytest.raises(BusError) as e:
            client.request("pause", {}, timeout_s=0.2)
        assert e.value.code == "timeout"


@pytest.mark.parametrize(
    "kwargs",
    [
        {"prefix": ""},
        {"prefix": "cvf/*/ws0"},
        {"prefix": "cvf//ws0"},
        {"prefix": "/cvf"},
        {"prefix": "cvf/**"},
        {"prefix": "a/$b"},
        {"mode": "router"},
        {"listen": "tcp/1.2.3.4:1"},
        {"heartbeat_s": 0},
        {"heartbeat_s": True},
        {"tls_cert": "c.pem"},
        {"mode": "client"},
        {"prefix": "cvf/site0/ws0\n"},
        {"prefix": "cvf/site 0/ws0"},
        {"log_refusals_burst": -1},
        {"log_refusals_burst": 2.5},
        {"log_refusals_interval_s": 0.1},
    ],
)
def test_config_validation(kwargs):
    with pytest.raises(ConfigError):
        BusConfig(**kwargs)


def test_zenoh_config_peer_default():
    cfg = zenoh_config(BusConfig())
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(cfg.get_json("transport/link/tls/root_ca_certificate")) is None
    assert json.loads(cfg.get_json("access_control/enabled")) is False


def test_zenoh_config_tls_and_acl(tmp_path):
    acl = tmp_path / "acl.json5"
    acl.write_text("""{
      // only the conveyor may command; the farmer may only watch
      enabled: true,
      default_permission: "deny",
      rules: [
        {id: "cmd", messages: ["query", "reply"], flows: ["ingress", "egress"], permission: "allow",
         key_exprs: ["cvf/site0/ws0/cmd/**"]},
      ],
      subjects: [{id: "conveyor", cert_common_names: ["conveyor"]}],
      policies: [{rules: ["cmd"], subjects: ["conveyor"]}],
    }""")
    cfg = zenoh_config(
        BusConfig(
            mode="client",
            router_endpoints=["tls/router.farm:7447"],
            tls_root_ca="/etc/cvfd/ca.pem",
            tls_cert="/etc/cvfd/ws0.pem",
            tls_key="/etc/cvfd/ws0.key",
            access_control_file=str(acl),
        )
    )
    get = lambda k: json.loads(cfg.get_json(k))  # noqa: E731
    assert get("mode") == "client"
    assert get("connect/endpoints") == ["tls/router.farm:7447"]
    tls = get("transport/link/tls")
    assert tls["root_ca_certificate"] == "/etc/cvfd/ca.pem"
    assert tls["listen_certificate"] == tls["connect_certificate"] == "/etc/cvfd/ws0.pem"
    assert tls["listen_private_key"] == tls["connect_private_key"] == "/etc/cvfd/ws0.key"
    assert tls["enable_mtls"] is True
    assert get("access_control/enabled") is True
    assert get("access_control/default_permission") == "deny"
    assert get("access_control/subjects")[0]["id"] == "conveyor"
    assert get("access_control/policies")[0]["rules"] == ["cmd"]


def test_zenoh_config_bad_acl(tmp_path):
    with pytest.raises(ConfigError, match="access_control_file"):
        zenoh_config(BusConfig(access_control_file=str(tmp_path / "missing.json5")))
    bad = tmp_path / "bad.json5"
    bad.write_text("{enabled: ")
    with pytest.raises(ConfigError, match="access_control_file"):
        zenoh_config(BusConfig(access_control_file=str(bad)))


# --- the e-stop over the bus (issue 14.1) and the refusal log (issue 14.7) ---------------
@pytest.mark.parametrize(
    "payload, problem",
    [
        ({"reason": "operator"}, None),
        (b"null", "not_object"),
        (b"[]", "not_object"),
        (b"\xff\xfe\xfd", "not_json"),
        (b" " * (MAX_PAYLOAD_BYTES + 100), "too_large"),
        (b'{"n": ' + b"1" * 5000 + b"}", "bad_value"),
    ],
)
def test_estop_with_any_payload_reaches_the_daemon(bus_pair, payload, problem):
    _, client, rec, _ = bus_pair
    reply = client.request("estop", payload, timeout_s=2)
    assert reply["ok"] is True, reply
    (command,) = [c for c in rec.commands if c.name == "estop"]
    assert command.args["reason"] == ("operator" if problem is None else None)
    if problem is None:
        assert command.args["payload_problem"] is None
    else:
        assert problem in command.args["payload_problem"]


def test_a_flood_of_refusals_is_counted_not_logged_line_by_line(caplog):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = BusConfig(
        prefix=PREFIX, listen=[endpoint], heartbeat_s=0.05, log_refusals_burst=5, log_refusals_interval_s=1.0
    )
    caplog.set_level("INFO", logger="cvfd.bus.transport")
    with Bus(cfg, Recorder()) as _bus, BusClient(BusConfig(prefix=PREFIX, listen=[], connect=[endpoint])) as client:
        assert wait_for(lambda: _try(client), 5.0)
        t0 = time.monotonic()
        for i in range(300):
            assert client.request("pause" if i % 2 else "nope", b"junk", timeout_s=2)["ok"] is False
        busy_s = time.monotonic() - t0
        time.sleep(1.3)  # the interval ends: the heartbeat reports the count
    lines = [r.getMessage() for r in caplog.records if r.name == "cvfd.bus.transport"]
    refused = [m for m in lines if m.startswith("bus: refused")]
    summaries = [m for m in lines if "not logged" in m]
    n_intervals = int(busy_s / 1.0) + 2
    assert 5 <= len(refused) <= 5 * n_intervals, (len(refused), busy_s)
    assert summaries, lines[-3:]
    counted = sum(int(m.split()[0]) for m in summaries)
    assert counted + len(refused) == 300, (counted, len(refused))
    assert "not_json" in summaries[-1] and "unknown_command" in " ".join(summaries)


# --- memory under new client sessions (issue 14.3) ---------------------------------------
def test_zenoh_config_bounds_memory():
    cfg = zenoh_config(BusConfig())
    assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is False
    assert json.loads(cfg.get_json("transport/link/rx/max_message_size")) == 256 * 1024
    tls = zenoh_config(BusConfig(tls_root_ca="ca.pem", tls_cert="c.pem", tls_key="k.pem", max_message_bytes=100_000))
    assert json.loads(tls.get_json("transport/link/rx/max_message_size")) == 100_000
    assert json.loads(tls.get_json("transport/link/tls/enable_mtls")) is True
    with pytest.raises(ConfigError, match="max_message_bytes"):
        BusConfig(max_message_bytes=MAX_PAYLOAD_BYTES)


_SERVER = """
import sys, time
from cvfd.bus.transport import Bus, BusConfig
bus = Bus(BusConfig(prefix=sys.argv[1], listen=[sys.argv[2]]), lambda command: {})
print("up", flush=True)
sys.stdin.read()  # until the test closes our stdin
bus.close()
"""


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        kb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    return kb / 1024


@pytest.mark.slow
def test_new_sessions_sending_large_payloads_do_not_grow_the_daemon(tmp_path):
    """Each new client session that sent more than 3 KB used to leave 16 MiB of zenoh's
    shared memory mapped in the daemon for good (+96 MB for these 6 sessions)."""
    import subprocess
    import sys

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    prefix = f"cvf/test/mem{os.getpid()}"
    server = subprocess.Popen(
        [sys.executable, "-c", _SERVER, prefix, endpoint], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert server.stdout.readline().strip() == "up"
        cfg = BusConfig(prefix=prefix, listen=[], connect=[endpoint])

        def session(n_requests: int) -> None:
            with BusClient(cfg) as client:
                assert wait_for(lambda: _try(client), 10.0)
                for i in range(n_requests):
                    assert client.request("pause", b'{"x": "' + b"y" * 30_000 + b'"}', timeout_s=5)["ok"] is False
                    time.sleep(0.05)  # zenoh sets up its shared memory lazily, after the first messages

        session(3)  # warm: the daemon's own first allocations
        time.sleep(0.5)
        before = _rss_mb(server.pid)
        for _ in range(6):
            session(10)
        time.sleep(1.0)
        grown = _rss_mb(server.pid) - before
        assert grown < 30.0, f"the daemon grew by {grown:.0f} MB over 6 sessions"
    finally:
        server.stdin.close()
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.kill()
