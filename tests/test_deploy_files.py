"""The deployment files: the systemd unit, the zenoh router / access-control files and
the production bus example. With openssl, a router, a daemon and the three parties run
over mutual TLS with exactly these files, to check who gets what."""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import threading
import time
import tomllib
from pathlib import Path

import pytest
import zenoh

from cvfd.bus.transport import Bus, BusClient, BusConfig, BusError, zenoh_config
from cvfd.errors import CvfdError

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "cvfd.service"
ZDIR = ROOT / "config" / "zenoh"
ACL = ZDIR / "access_control.json5"
ACL_WS0 = ZDIR / "access_control_ws0.json5"
ROUTER = ZDIR / "router.json5"
PROD_TOML = ZDIR / "cvfd-production-bus.toml"
MAKE_CERTS = ZDIR / "make-certs.sh"

MESSAGES = {
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
}


# --- the systemd unit ---------------------------------------------------------------------


def parse_unit(text: str) -> dict[str, list[tuple[str, str]]]:
    """systemd's unit syntax: sections of ``Key=value`` lines, keys may repeat, ``#``/``;``
    comments, a trailing backslash continues the line."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current = None
    pending = ""
    for raw in text.splitlines():
        line = pending + raw.strip()
        pending = ""
        if not line or line[0] in "#;":
            continue
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], [])
            continue
        assert current is not None, f"line outside a section: {line!r}"
        key, sep, value = line.partition("=")
        assert sep, f"not Key=value: {line!r}"
        current.append((key.strip(), value.strip()))
    return sections


@pytest.fixture(scope="module")
def unit():
    return parse_unit(UNIT.read_text())


def values(unit, section: str, key: str) -> list[str]:
    return [v for k, v in unit.get(section, []) if k == key]


def one(unit, section: str, key: str) -> str:
    v = values(unit, section, key)
    assert len(v) == 1, f"[{section}] {key}: expected exactly one, found {v}"
    return v[0]


def test_unit_parses_with_configparser_too():
    import configparser

    cp = configparser.ConfigParser(strict=False, interpolation=None, comment_prefixes=("#", ";"))
    cp.optionxform = str  # keys are case-sensitive
    cp.read_string(UNIT.read_text())
    assert cp.sections() == ["Unit", "Service", "Install"]


def test_unit_service_basics(unit):
    s = "Service"
    assert one(unit, s, "Type") == "notify"
    assert one(unit, s, "NotifyAccess") == "main"
    assert one(unit, s, "ExecStart") == "/opt/cvfd/.venv/bin/cvfd --config /etc/cvfd/cvfd.toml run"
    assert one(unit, s, "WatchdogSec") == "10"
    assert one(unit, s, "Restart") == "on-failure"
    assert one(unit, s, "RestartSec") == "5"
    assert one(unit, s, "KillSignal") == "SIGTERM"
    assert int(one(unit, s, "TimeoutStopSec")) > 0
    assert int(one(unit, "Unit", "StartLimitIntervalSec")) > 0
    assert int(one(unit, "Unit", "StartLimitBurst")) > 0
    assert one(unit, s, "User") == "cvfd" and one(unit, s, "Group") == "cvfd"
    assert "plugdev" in " ".join(values(unit, s, "SupplementaryGroups")).split()
    assert one(unit, s, "StateDirectory") == "cvfd"
    assert one(unit, s, "StateDirectoryMode") == "0750"
    assert one(unit, s, "ConfigurationDirectory") == "cvfd"
    assert "PYTHONUNBUFFERED=1" in " ".join(values(unit, s, "Environment")).split()
    assert one(unit, "Install", "WantedBy") == "multi-user.target"


def test_unit_realtime_without_capabilities(unit):
    s = "Service"
    assert one(unit, s, "LimitRTPRIO") == "99"
    assert one(unit, s, "LimitMEMLOCK") == "infinity"
    # rtprio through the limit, not CAP_SYS_NICE: no capabilities at all
    assert values(unit, s, "AmbientCapabilities") == [""]
    assert values(unit, s, "CapabilityBoundingSet") == [""]
    # the driver thread raises its own priority; the whole daemon is not real-time
    assert not values(unit, s, "CPUSchedulingPolicy") and not values(unit, s, "CPUSchedulingPriority")
    assert values(unit, s, "RestrictRealtime") in ([], ["no"])  # would refuse SCHED_FIFO


def test_unit_hardening(unit):
    s = "Service"
    expected = {
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "NoNewPrivileges": "yes",
        "ProtectKernelTunables": "yes",
        "ProtectKernelModules": "yes",
        "ProtectKernelLogs": "yes",
        "ProtectControlGroups": "yes",
        "LockPersonality": "yes",
        "RestrictNamespaces": "yes",
        "RestrictSUIDSGID": "yes",
        "SystemCallArchitectures": "native",
    }
    for key, value in expected.items():
        assert one(unit, s, key) == value, key
    families = " ".join(values(unit, s, "RestrictAddressFamilies")).split()
    assert {"AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"} <= set(families)
    assert not any(f.startswith("~") for f in families)


def test_unit_keeps_usb_and_the_robot_network(unit):
    s = "Service"
    # the RealSense (USB, via libusb) and the GPU need real device nodes
    assert values(unit, s, "PrivateDevices") in ([], ["no"])
    # any DeviceAllow= (ProtectClock=yes implies one) turns on an allow-list: then it
    # must list every USB device node
    allow = values(unit, s, "DeviceAllow")
    if allow or values(unit, s, "ProtectClock") == ["yes"] or values(unit, s, "DevicePolicy"):
        assert any(a.split()[0] == "char-usb_device" for a in allow)
    # FCI: UDP/TCP to the robot's controller on its own NIC
    assert values(unit, s, "PrivateNetwork") in ([], ["no"])
    assert not values(unit, s, "IPAddressDeny")
    # JIT / code generation in the perception stack
    assert values(unit, s, "MemoryDenyWriteExecute") in ([], ["no"])


def test_unit_systemd_analyze_verify(tmp_path):
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed")
    text = UNIT.read_text()
    if not Path("/opt/cvfd/.venv/bin/cvfd").exists():
        # verify checks that ExecStart's program exists: stand in for the install
        text = text.replace("ExecStart=/opt/cvfd/.venv/bin/cvfd ", "ExecStart=/bin/true ", 1)
    path = tmp_path / "cvfd.service"
    path.write_text(text)
    r = subprocess.run([tool, "verify", str(path)], capture_output=True, text=True, timeout=60)
    about_us = [line for line in (r.stdout + r.stderr).splitlines() if "cvfd.service" in line]
    if r.returncode != 0 and not about_us:
        pytest.skip(f"systemd-analyze verify cannot run here: {(r.stderr or r.stdout).strip()[:200]}")
    assert r.returncode == 0 and not about_us, r.stdout + r.stderr


# --- the zenoh files ----------------------------------------------------------------------


def acl_value(path: Path) -> dict:
    """The access_control section as cvfd's daemon loads it (bus.zenoh_config)."""
    config = zenoh_config(BusConfig(access_control_file=str(path)))
    return json.loads(config.get_json("access_control"))


def allowed(acl: dict, cn: str, flow: str, message: str, key: str) -> bool:
    """zenoh's decision for this file (allow rules only, default deny): some rule of a
    policy of a subject naming ``cn`` lists the flow and message and has a key
    expression that includes ``key``."""
    assert message in MESSAGES and flow in ("ingress", "egress")
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"] for s in acl["subjects"] if cn in (s.get("cert_common_names") or [])}
    for policy in acl["policies"]:
        if not subjects & set(policy["subjects"]):
            continue
        for rid in policy["rules"]:
            r = rules[rid]
            if (
                r["permission"] == "allow"
                and flow in r["flows"]
                and message in r["messages"]
                and any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in r["key_exprs"])
            ):
                return True
    return acl["default_permission"] == "allow"


@pytest.mark.parametrize("path", [ACL, ACL_WS0], ids=lambda p: p.name)
def test_acl_loads_denies_by_default_and_is_consistent(path):
    acl = acl_value(path)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rule_ids = [r["id"] for r in acl["rules"]]
    subject_ids = [s["id"] for s in acl["subjects"]]
    assert len(set(rule_ids)) == len(rule_ids) and len(set(subject_ids)) == len(subject_ids)
    for r in acl["rules"]:
        assert r["permission"] == "allow"  # only grants: what is not granted is denied
        assert set(r["flows"]) <= {"ingress", "egress"} and set(r["messages"]) <= MESSAGES
        assert all(k.startswith("cvf/") for k in r["key_exprs"])  # never the admin space
    used = set()
    for p in acl["policies"]:
        assert set(p["rules"]) <= set(rule_ids) and set(p["subjects"]) <= set(subject_ids)
        used |= set(p["rules"])
    assert used == set(rule_ids)


def test_acl_names_the_parties_by_certificate():
    acl = acl_value(ACL)
    cns = {cn for s in acl["subjects"] for cn in s.get("cert_common_names", [])}
    assert cns == {"ws0", "ws1", "conveyor-ws0", "conveyor-ws1", "farmer"}
    # only the certificate decides (no interface, username, protocol or zid condition)
    assert all(v is None for s in acl["subjects"] for k, v in s.items() if k not in ("id", "cert_common_names"))
    assert {cn for s in acl_value(ACL_WS0)["subjects"] for cn in s.get("cert_common_names", [])} == {"router"}


CMD = "cvf/site0/ws0/cmd"
CMD1 = "cvf/site0/ws1/cmd"
# (cn, flow, message, key, allowed?) as the router sees it
ROUTER_CASES = [
    ("conveyor-ws0", "ingress", "query", f"{CMD}/panel_arrival", True),
    ("conveyor-ws0", "ingress", "query", f"{CMD}/estop", True),
    ("conveyor-ws0", "egress", "reply", f"{CMD}/estop", True),
    ("conveyor-ws0", "ingress", "query", f"{CMD1}/panel_arrival", False),  # the other container's
    ("conveyor-ws0", "ingress", "query", f"{CMD1}/estop", False),
    ("conveyor-ws0", "ingress", "query", "cvf/site0/ws1/status", True),  # but it may watch it
    ("conveyor-ws1", "ingress", "query", f"{CMD1}/panel_arrival", True),
    ("conveyor-ws1", "ingress", "query", f"{CMD}/pause", False),
    ("conveyor-ws0", "ingress", "declare_subscriber", "cvf/site0/ws0/status", True),
    ("conveyor-ws0", "egress", "put", "cvf/site0/ws0/events", True),
    ("conveyor-ws0", "ingress", "put", "cvf/site0/ws0/status", False),  # cannot fake a status
    ("conveyor-ws0", "ingress", "declare_queryable", f"{CMD}/*", False),  # cannot pose as a daemon
    ("farmer", "ingress", "query", f"{CMD}/status", True),
    ("farmer", "ingress", "query", f"{CMD}/health", True),
    ("farmer", "ingress", "query", f"{CMD}/slot_registry", True),
    ("farmer", "ingress", "query", f"{CMD}/tasks", True),
    ("farmer", "ingress", "query", f"{CMD1}/task_evidence", True),
    ("farmer", "ingress", "query", "cvf/site0/ws0/status", True),
    ("farmer", "ingress", "query", f"{CMD}/pause", True),  # the dashboard's logged-in actions
    ("farmer", "ingress", "query", f"{CMD1}/slot_clear", True),
    ("farmer", "egress", "reply", f"{CMD}/abort", True),
    ("farmer", "ingress", "query", f"{CMD}/estop", False),  # no e-stop on the dashboard
    ("farmer", "ingress", "query", f"{CMD}/panel_arrival", False),
    ("farmer", "ingress", "query", f"{CMD}/teach_start", False),
    ("farmer", "ingress", "query", f"{CMD}/reset", False),
    ("farmer", "ingress", "query", f"{CMD}/*", False),  # no wildcard way round
    ("farmer", "ingress", "query", f"{CMD}/**", False),
    ("farmer", "ingress", "declare_liveliness_subscriber", "cvf/site0/ws0/alive", True),
    ("farmer", "ingress", "liveliness_query", "cvf/*/*/alive", True),
    ("farmer", "egress", "liveliness_token", "cvf/site0/ws0/alive", True),
    ("farmer", "ingress", "put", f"{CMD}/pause", False),
    ("farmer", "ingress", "declare_subscriber", "cvf/**/status", True),  # cvfd monitor's default
    ("farmer", "ingress", "declare_subscriber", "cvf/**", False),
    ("farmer", "ingress", "declare_subscriber", f"{CMD}/*", False),
    ("farmer", "ingress", "declare_liveliness_subscriber", "cvf/**/alive", True),
    ("ws0", "egress", "declare_subscriber", "cvf/**/status", True),
    ("ws0", "ingress", "declare_queryable", f"{CMD}/*", True),
    ("ws0", "ingress", "declare_queryable", "cvf/site0/ws0/status", True),
    ("ws0", "ingress", "reply", f"{CMD}/pause", True),
    ("ws0", "ingress", "put", "cvf/site0/ws0/status", True),
    ("ws0", "ingress", "put", "cvf/site0/ws0/events", True),
    ("ws0", "ingress", "liveliness_token", "cvf/site0/ws0/alive", True),
    ("ws0", "egress", "query", f"{CMD}/pause", True),
    ("ws0", "egress", "declare_subscriber", "cvf/site0/ws0/status", True),
    ("ws0", "ingress", "put", "cvf/site0/ws1/status", False),  # only its own prefix
    ("ws0", "ingress", "declare_queryable", f"{CMD1}/*", False),
    ("ws0", "ingress", "query", f"{CMD1}/pause", False),
    ("ws0", "egress", "query", f"{CMD1}/pause", False),  # never asked the other's commands
    ("ws1", "ingress", "put", "cvf/site0/ws1/status", True),
    ("ws1", "ingress", "declare_queryable", f"{CMD1}/*", True),
    ("ws1", "ingress", "put", "cvf/site0/ws0/events", False),
    ("intruder", "ingress", "query", f"{CMD}/status", False),
    ("conveyor-ws0", "ingress", "query", "@/**", False),  # admin space
]


@pytest.mark.parametrize("cn,flow,message,key,expected", ROUTER_CASES)
def test_acl_decisions(cn, flow, message, key, expected):
    assert allowed(acl_value(ACL), cn, flow, message, key) is expected


def test_router_config_loads_and_enforces_mtls():
    config = zenoh.Config.from_json5(ROUTER.read_text())
    get = lambda key: json.loads(config.get_json(key))  # noqa: E731
    assert get("mode") == "router"
    assert get("listen/endpoints") == ["tls/0.0.0.0:7447"]
    assert get("transport/link/protocols") == ["tls"]
    tls = get("transport/link/tls")
    assert tls["enable_mtls"] is True
    for key in ("root_ca_certificate", "listen_certificate", "listen_private_key"):
        assert tls[key].startswith("/etc/cvfd/tls/"), key
    assert get("scouting/multicast/enabled") is False and get("scouting/gossip/enabled") is False
    # the access control goes in as zenohd's --cfg does; the result must open as a router
    assert '--cfg "access_control:$(cat ' in ROUTER.read_text()
    config.insert_json5("access_control", ACL.read_text())
    config.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    config.insert_json5("transport/link/protocols", json.dumps(["tcp"]))
    session = zenoh.open(config)  # refused if a policy names an unknown rule or subject
    session.close()


def test_production_toml_builds_a_bus_config():
    doc = tomllib.loads(PROD_TOML.read_text())
    cfg = BusConfig(**doc["zenoh"])
    assert cfg.mode == "client" and cfg.router_endpoints == ["tls/router.farm.local:7447"]
    for name in ("tls_root_ca", "tls_cert", "tls_key", "access_control_file"):
        assert getattr(cfg, name).startswith("/etc/cvfd/"), name
    assert Path(cfg.access_control_file).name == ACL_WS0.name  # the daemon's own, not the router's
    zenoh_config(BusConfig(**{**doc["zenoh"], "access_control_file": str(ACL_WS0)}))
    assert doc["daemon"] == {"store_path": "/var/lib/cvfd/cvfd.sqlite", "data_dir": "/var/lib/cvfd"}


def test_production_sections_in_the_shipped_config_load(tmp_path):
    """config/cvfd.toml with its [zenoh] and [daemon] replaced by the production ones
    (what docs/install.md says to do) passes the daemon's own configuration loader."""
    from cvfd.config import load_config

    text = (ROOT / "config" / "cvfd.toml").read_text()
    kept = [block for block in re.split(r"(?m)^(?=\[)", text) if not re.match(r"\[(zenoh|daemon)\]", block)]
    path = tmp_path / "cvfd.toml"
    path.write_text("".join(kept) + "\n" + PROD_TOML.read_text())
    cfg = load_config(path)
    assert cfg.zenoh.mode == "client" and cfg.zenoh.tls_cert == "/etc/cvfd/tls/ws0.pem"
    assert cfg.daemon.store_path == "/var/lib/cvfd/cvfd.sqlite" and cfg.daemon.data_dir == "/var/lib/cvfd"


# --- the whole bus over mutual TLS ----------------------------------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


class Handler:
    def __init__(self):
        self.names: list[str] = []
        self.lock = threading.Lock()

    def __call__(self, command) -> dict:
        with self.lock:
            self.names.append(command.name)
        return {"done": command.name}

    def count(self, name: str) -> int:
        with self.lock:
            return self.names.count(name)


def request(client: BusClient, name: str, payload: dict | None = None, timeout_s: float = 2.0):
    try:
        return client.request(name, payload or {}, timeout_s=timeout_s)
    except BusError as e:
        return e.code


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    if shutil.which("openssl") is None or shutil.which("bash") is None:
        pytest.skip("openssl (or bash) is not installed")
    out = tmp_path_factory.mktemp("tls")
    env = {**os.environ, "SAN": "DNS:localhost,IP:127.0.0.1"}
    subprocess.run(
        [
            "bash",
            str(MAKE_CERTS),
            str(out),
            "router",
            "ws0",
            "ws1",
            "conveyor-ws0",
            "conveyor-ws1",
            "farmer",
            "intruder",
        ],
        check=True,
        capture_output=True,
        env=env,
        timeout=120,
    )
    return out


def party(certs: Path, cn: str, prefix: str = "cvf/site0/ws0", **kw) -> BusConfig:
    return BusConfig(
        prefix=prefix,
        tls_root_ca=str(certs / "ca.pem"),
        tls_cert=str(certs / f"{cn}.pem"),
        tls_key=str(certs / f"{cn}.key"),
        **kw,
    )


def _daemon_bus(certs: Path, endpoint: str, name: str, acl_dir: Path) -> tuple[Bus, Handler]:
    """Workstation ``name``'s daemon bus as cvfd-production-bus.toml sets it up, with its
    own access control (access_control_ws0.json5, ws0 replaced by ``name``)."""
    own_acl = acl_dir / f"access_control_{name}.json5"
    own_acl.write_text(ACL_WS0.read_text().replace("ws0", name))
    table = tomllib.loads(PROD_TOML.read_text())["zenoh"]
    table.update(
        prefix=f"cvf/site0/{name}",
        router_endpoints=[endpoint],
        heartbeat_s=0.1,
        tls_root_ca=str(certs / "ca.pem"),
        tls_cert=str(certs / f"{name}.pem"),
        tls_key=str(certs / f"{name}.key"),
        access_control_file=str(own_acl),
    )
    handler = Handler()
    return Bus(BusConfig(**table), handler, initial_status={"state": "idle", "workstation": name}), handler


@pytest.fixture(scope="module")
def farm(certs, tmp_path_factory):
    """The production topology of a farm of two containers: the router (router.json5 +
    access_control.json5) and the daemons ws0 and ws1 (cvfd-production-bus.toml's
    [zenoh] with their own access control), paths pointed at the test's certificates and
    a free port."""
    port = free_port()
    rc = zenoh.Config.from_json5(ROUTER.read_text())
    rc.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    for key, name in (
        ("root_ca_certificate", "ca.pem"),
        ("listen_certificate", "router.pem"),
        ("listen_private_key", "router.key"),
    ):
        rc.insert_json5(f"transport/link/tls/{key}", json.dumps(str(certs / name)))
    rc.insert_json5("access_control", ACL.read_text())
    router = zenoh.open(rc)
    endpoint = f"tls/localhost:{port}"
    acl_dir = tmp_path_factory.mktemp("acl")
    buses: list[Bus] = []
    try:
        bus, handler = _daemon_bus(certs, endpoint, "ws0", acl_dir)
        buses.append(bus)
        bus1, handler1 = _daemon_bus(certs, endpoint, "ws1", acl_dir)
        buses.append(bus1)
        yield {"endpoint": endpoint, "handler": handler, "bus": bus, "handler1": handler1, "bus1": bus1}
    finally:
        for b in buses:
            b.close()
        router.close()


def client_of(farm, certs, cn, prefix: str = "cvf/site0/ws0") -> BusClient:
    return BusClient(party(certs, cn, prefix, mode="client", router_endpoints=[farm["endpoint"]]))


def watch(client: BusClient, pattern: str = "cvf/*/*") -> dict[str, list]:
    """Subscribe to ``pattern``/status, /events and /alive (``cvf/**`` is what
    ``cvfd monitor`` uses by default)."""
    seen: dict[str, list] = {"status": [], "events": [], "alive": []}
    session = client._session
    for name in ("status", "events"):
        client._subs.append(
            session.declare_subscriber(
                f"{pattern}/{name}", lambda s, name=name: seen[name].append(json.loads(s.payload.to_bytes()))
            )
        )
    client._subs.append(
        session.liveliness().declare_subscriber(
            f"{pattern}/alive", lambda s: seen["alive"].append(str(s.key_expr)), history=True
        )
    )
    return seen


def alive_keys(client: BusClient) -> list[str]:
    return [
        str(r.ok.key_expr) for r in client._session.liveliness().get("cvf/*/*/alive", timeout=2.0) if r.ok is not None
    ]


@pytest.mark.slow
def test_mtls_each_conveyor_commands_its_own_workstation_and_watches_all(farm, certs):
    both = ["cvf/site0/ws0/alive", "cvf/site0/ws1/alive"]
    with client_of(farm, certs, "conveyor-ws0") as c, client_of(farm, certs, "conveyor-ws0", "cvf/site0/ws1") as c1:
        seen = watch(c)
        assert wait_for(lambda: request(c, "status", timeout_s=0.5) != "timeout", 10), "no session to the router"
        assert request(c, "pause") == {"ok": True, "done": "pause"}
        assert request(
            c, "panel_arrival", {"panel_id": "P-1", "spec": "default", "job": "transplant", "slots": "all"}
        ) == {"ok": True, "done": "panel_arrival"}
        assert c.latest_status(timeout_s=2.0) == {"state": "idle", "workstation": "ws0"}
        # container B's workstation: watched, never commanded by container A's conveyor
        assert c1.latest_status(timeout_s=2.0) == {"state": "idle", "workstation": "ws1"}
        before = farm["handler1"].count("pause") + farm["handler1"].count("estop")
        assert request(c1, "pause", timeout_s=0.7) == "timeout"
        assert request(c1, "estop", timeout_s=0.7) == "timeout"
        assert farm["handler1"].count("pause") + farm["handler1"].count("estop") == before
        assert wait_for(lambda: seen["status"], 3), "no status heartbeat reached the conveyor"
        farm["bus"].publish_event({"event": "for-conveyor"})
        assert wait_for(lambda: {"event": "for-conveyor"} in seen["events"], 3)
        assert wait_for(lambda: sorted(alive_keys(c)) == both, 5), alive_keys(c)  # via the router
    with client_of(farm, certs, "conveyor-ws1", "cvf/site0/ws1") as d:
        assert wait_for(lambda: request(d, "status", timeout_s=0.5) != "timeout", 10)
        assert request(d, "pause") == {"ok": True, "done": "pause"}
        before = farm["handler"].count("abort")
        with client_of(farm, certs, "conveyor-ws1") as d0:
            assert request(d0, "abort", timeout_s=0.7) == "timeout"
        assert farm["handler"].count("abort") == before


@pytest.mark.slow
def test_mtls_farmer_watches_reads_and_sends_only_the_dashboards_actions(farm, certs):
    handler = farm["handler"]
    with client_of(farm, certs, "farmer") as c:
        seen = watch(c, "cvf/**")  # the dashboard / cvfd monitor's default pattern
        assert wait_for(lambda: request(c, "status", timeout_s=0.5) != "timeout", 10), "no session to the router"
        for name in ("health", "tasks", "demonstrations"):
            assert request(c, name) == {"ok": True, "done": name}
        assert request(c, "slot_registry", {"panel_id": "P-1"}) == {"ok": True, "done": "slot_registry"}
        assert request(c, "task_evidence", {"task_id": 1}) == {"ok": True, "done": "task_evidence"}
        assert c.latest_status(timeout_s=5.0) == {
            "state": "idle",
            "workstation": "ws0",
        }  # a loaded machine answers late
        assert request(c, "pause") == {"ok": True, "done": "pause"}  # the dashboard's logged-in action
        before = {n: handler.count(n) for n in ("estop", "panel_arrival", "reset", "teach_start")}
        assert request(c, "estop", timeout_s=0.7) == "timeout"  # dropped by the router: no reply
        assert request(c, "reset", timeout_s=0.7) == "timeout"
        assert (
            request(c, "panel_arrival", {"panel_id": "P", "spec": "d", "job": "harvest", "slots": "all"}, 0.7)
            == "timeout"
        )
        assert request(c, "teach_start", {"task": "harvest"}, timeout_s=0.7) == "timeout"
        assert {n: handler.count(n) for n in before} == before
        assert wait_for(lambda: seen["status"], 3)
        farm["bus"].publish_event({"event": "for-farmer"})
        assert wait_for(lambda: {"event": "for-farmer"} in seen["events"], 3)
        assert wait_for(lambda: len(alive_keys(c)) == 2, 5), alive_keys(c)  # via the router


@pytest.mark.slow
def test_mtls_the_dashboard_holds_the_farm_and_acts_only_as_the_farmer(farm, certs):
    """cvfd web with the farmer's certificate: both workstations, an action goes through,
    and nothing the farmer may not send leaves it."""
    from cvfd.web import Dashboard, WebConfig

    config = WebConfig(
        port=0,
        connect=[farm["endpoint"]],
        key=["cvf/site0/*"],
        tls_root_ca=str(certs / "ca.pem"),
        tls_cert=str(certs / "farmer.pem"),
        tls_key=str(certs / "farmer.key"),
    )
    with Dashboard(config) as d:
        assert wait_for(
            lambda: len([w for w in d.hub.view.snapshot()["workstations"] if w["state"] == "idle"]) == 2, 10
        )
        before = farm["handler1"].count("abort")
        assert d.hub.action("cvf/site0/ws1", "abort", {}) == {"ok": True, "done": "abort"}
        assert farm["handler1"].count("abort") == before + 1
        with pytest.raises(CvfdError, match="not an action of the dashboard"):
            d.hub.action("cvf/site0/ws1", "estop", {})


@pytest.mark.slow
def test_mtls_unknown_common_name_gets_nothing(farm, certs):
    handler = farm["handler"]
    with client_of(farm, certs, "intruder") as c:  # signed by the farm CA, CN not in the ACL
        seen = watch(c)
        before = handler.count("status")
        time.sleep(0.5)
        assert request(c, "status", timeout_s=0.7) == "timeout"
        assert c.latest_status(timeout_s=0.7) is None
        assert alive_keys(c) == []
        farm["bus"].publish_event({"event": "secret"})
        time.sleep(0.5)
        assert seen == {"status": [], "events": [], "alive": []}
        assert handler.count("status") == before


@pytest.mark.slow
def test_mtls_peer_mode_daemon_enforces_the_router_acl(certs):
    """Without a router: the daemon listens and applies access_control.json5 itself."""
    port = free_port()
    handler = Handler()
    daemon = party(
        certs, "ws0", mode="peer", listen=[f"tls/127.0.0.1:{port}"], heartbeat_s=0.1, access_control_file=str(ACL)
    )
    with Bus(daemon, handler, initial_status={"state": "idle"}):

        def peer(cn):
            return BusClient(party(certs, cn, mode="peer", listen=[], connect=[f"tls/localhost:{port}"]))

        with peer("conveyor-ws0") as conveyor, peer("farmer") as farmer:
            assert wait_for(lambda: request(conveyor, "status", timeout_s=0.5) != "timeout", 10)
            assert request(conveyor, "pause") == {"ok": True, "done": "pause"}
            assert wait_for(lambda: request(farmer, "status", timeout_s=0.5) != "timeout", 10)
            assert request(farmer, "health") == {"ok": True, "done": "health"}
            assert request(farmer, "estop", timeout_s=0.7) == "timeout"
            assert handler.count("estop") == 0


def test_make_certs_documented_in_readme():
    readme = (ZDIR / "README.md").read_text()
    script = MAKE_CERTS.read_text()
    # the commands the README shows are the ones the script runs (the script is tested above)
    for fragment in (
        "-newkey ec -pkeyopt ec_paramgen_curve:prime256v1",
        "extendedKeyUsage=serverAuth,clientAuth",
        "basicConstraints=critical,CA:TRUE",
    ):
        assert fragment in readme and fragment in script, fragment
    assert re.search(r"zenohd -c \S*router\.json5", readme)
