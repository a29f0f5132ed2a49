"""cvfd doctor: the checks on fake machines (a tmp folder laid out like /sys and /proc,
local sockets standing in for the robot's ports, fake imports and cameras), the
command on this machine through cvfd.cli.main, and the real cell's example config."""

import ipaddress
import json
import re
import socket
import tomllib
import types
from dataclasses import fields, replace
from pathlib import Path

import pytest

from cvfd.cli import doctor
from cvfd.cli import build_parser, main
from cvfd.config import DEFAULT_CONFIG_PATH, load_config
from cvfd.hal.franka_config import FrankaConfig
from cvfd.hal.realsense_config import RealSenseConfig

REAL_CELL = DEFAULT_CONFIG_PATH.parent / "cvfd-real-cell.toml"
#: ulimit -r and -l of a cell PC set up as docs/real-cell.md says.
LIMITS = {
    doctor.resource.RLIMIT_RTPRIO: (99, 99),
    doctor.resource.RLIMIT_MEMLOCK: (doctor.resource.RLIM_INFINITY, doctor.resource.RLIM_INFINITY),
}
#: The example's robot address: on a fake machine its ports are local sockets.
ROBOT_IP = "172.16.0.2"
NOT_RT = ("6.1.0-18-amd64", "#1 SMP PREEMPT_DYNAMIC Debian 6.1.76-1")
RT = ("6.1.0-18-rt-amd64", "#1 SMP PREEMPT_RT Debian 6.1.76-1")
D415 = {
    "name": "Intel RealSense D415",
    "serial": "012345678901",
    "usb": "3.2",
    "firmware": "5.16.0.1",
    "recommended_firmware": "5.16.0.1",
}


# --- helpers ---------------------------------------------------------------------------
@pytest.fixture
def listening():
    """A local TCP port that accepts connections."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(16)
    yield server.getsockname()[1]
    server.close()


def closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def hexaddr(address: str) -> str:
    return f"{int.from_bytes(ipaddress.IPv4Address(address).packed, 'little'):08X}"


def write_routes(root: Path, *routes: tuple[str, str, str, str]) -> None:
    """/proc/net/route under ``root``: (interface, destination, gateway, mask)."""
    lines = ["Iface\tDestination\tGateway\tFlags\tRefCnt\tUse\tMetric\tMask\tMTU\tWindow\tIRTT"]
    lines += [f"{i}\t{hexaddr(d)}\t{hexaddr(g)}\t0003\t0\t0\t0\t{hexaddr(m)}\t0\t0\t0" for i, d, g, m in routes]
    (root / "proc/net").mkdir(parents=True, exist_ok=True)
    (root / "proc/net/route").write_text("\n".join(lines) + "\n")


def write_sys(root: Path, realtime: str | None = None, governors: tuple[str, ...] = (), speeds: dict | None = None):
    if realtime is not None:
        (root / "sys/kernel").mkdir(parents=True, exist_ok=True)
        (root / "sys/kernel/realtime").write_text(realtime + "\n")
    for i, g in enumerate(governors):
        d = root / f"sys/devices/system/cpu/cpu{i}/cpufreq"
        d.mkdir(parents=True)
        (d / "scaling_governor").write_text(g + "\n")
    for iface, speed in (speeds or {}).items():
        (root / f"sys/class/net/{iface}").mkdir(parents=True, exist_ok=True)
        (root / f"sys/class/net/{iface}/speed").write_text(f"{speed}\n")


def fake_imports(present=("pinocchio", "open3d", "zenoh", "pyrealsense2", "panda_py", "panda_py.libfranka")):
    def import_module(name):
        if name not in present:
            raise ImportError(f"No module named {name!r}")
        return types.SimpleNamespace(__name__=name)

    return import_module


def fake_machine(root: Path, ports: dict[int, int] | None = None, **overrides) -> doctor.Probes:
    """A cell PC under ``root``: the robot's ports mapped onto local ones (a port not in
    ``ports`` is closed; nothing ever goes to the robot's address), a PREEMPT_RT kernel,
    rtprio 99, every package, one D415."""
    ports = ports or {}

    def connect(host, port, timeout_s):
        if host != ROBOT_IP:  # the router of a test: a real local endpoint
            return doctor.tcp_connect(host, port, timeout_s)
        return doctor.tcp_connect("127.0.0.1", ports.get(port, closed_port()), timeout_s)

    probes = doctor.Probes(
        root=root,
        uname=lambda: RT,
        import_module=fake_imports(),
        dist_version=lambda name: "1.0",
        dist_files=lambda name: ["panda_python.libs/libfranka-8f177c07.so.0.9.2"],
        connect=connect,
        getrlimit=lambda which: LIMITS[which],
        euid=lambda: 1000,
        groups=lambda: ["cvfd", "realtime"],
        realsense_devices=lambda: [dict(D415)],
        franka_handshake=lambda ip, t: {"robot": 5, "gripper": 3},
    )
    return replace(probes, **overrides)


def real_config(tmp_path: Path, **franka) -> Path:
    """The real cell's example, with the store in tmp, no TLS files, and ``franka`` options."""
    doc = REAL_CELL.read_text()
    doc = doc.replace('"/var/lib/cvfd', f'"{tmp_path}/state')
    doc = re.sub(r"(?m)^(tls_root_ca|tls_cert|tls_key|access_control_file) = .*\n", "", doc)
    for key, value in franka.items():
        doc = re.sub(rf"(?m)^{key} = .*$", f"{key} = {json.dumps(value)}", doc, count=1)
    path = tmp_path / "real.toml"
    path.write_text(doc)
    return path


def lines(checks, name):
    found = [c for c in checks if c.name == name]
    assert found, f"no {name!r} line in {[c.name for c in checks]}"
    return found[0]


# --- the command on this machine -------------------------------------------------------
def test_sim_config_passes_on_this_machine(capsys):
    assert main(["doctor", "--config", str(DEFAULT_CONFIG_PATH)]) == 0
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    statuses = [line.split()[0] for line in out.splitlines()[:-1] if not line.startswith(" ")]
    assert statuses and set(statuses) <= {"ok", "warn", "skip"}
    assert re.search(r"^skip\s+robot\s", out, re.M) and re.search(r"^skip\s+camera\s", out, re.M)
    assert "0 fail" in out.splitlines()[-1]


def test_config_option_before_or_after_the_command():
    assert build_parser().parse_args(["--config", "a.toml", "doctor"]).config == Path("a.toml")
    assert build_parser().parse_args(["doctor", "--config", "b.toml", "--json"]).config == Path("b.toml")


def test_real_cell_on_this_machine_says_what_is_missing(tmp_path, capsys):
    """No robot (its address here: localhost, where nothing listens on the FCI ports), no
    camera, no router: fail lines with advice, exit 1, no traceback."""
    cfg = real_config(tmp_path, robot_ip="127.0.0.1")
    cfg.write_text(cfg.read_text().replace("tls/router.farm.local:7447", f"tcp/127.0.0.1:{closed_port()}"))
    assert main(["doctor", "--config", str(cfg), "--json"]) == 1
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    report = json.loads(out)
    assert report["cell"] == "real" and not report["ok"]
    checks = {c["name"]: c for c in report["checks"]}
    assert checks["robot fci"]["status"] == "fail" and "172.16.0.x" in checks["robot fci"]["advice"]
    assert checks["robot version"]["status"] == "skip"
    assert checks["zenoh router"]["status"] == "fail"
    if not doctor.query_realsense():
        assert checks["camera"]["status"] == "fail" and "udev" in checks["camera"]["advice"]
    release, version = doctor.Probes().uname()
    if "PREEMPT_RT" not in version and not Path("/sys/kernel/realtime").is_file():
        assert checks["kernel"]["status"] == "fail"  # the example has hal.franka.realtime = true
    assert report["counts"]["fail"] == sum(c["status"] == "fail" for c in report["checks"])
    # the same in words: one line per check, advice indented below
    assert main(["doctor", "--config", str(cfg)]) == 1
    text = capsys.readouterr().out
    assert re.search(r"^fail\s+robot fci\s+127\.0\.0\.1:1337", text, re.M)
    assert re.search(r"^\s+-> ", text, re.M)


def test_a_missing_config_is_a_fail_line_not_a_traceback(tmp_path, capsys):
    assert main(["doctor", "--config", str(tmp_path / "nope.toml")]) == 1
    out, err = capsys.readouterr()
    assert re.search(r"^fail\s+config\s.*does not exist", out, re.M) and "Traceback" not in out + err
    assert re.search(r"^ok\s+python\s", out, re.M)  # the machine checks still ran


# --- the real cell's example configuration -----------------------------------------------
def test_real_cell_example_loads_and_names_the_real_cell():
    cfg = load_config(REAL_CELL)
    assert cfg.hal.cell == "real"
    assert ipaddress.IPv4Address(cfg.hal.franka.robot_ip) in ipaddress.IPv4Network("172.16.0.0/24")
    assert cfg.hal.realsense.serial
    assert cfg.zenoh.mode == "client" and cfg.zenoh.tls_root_ca and cfg.zenoh.tls_cert and cfg.zenoh.access_control_file
    assert all(e.startswith("tls/") for e in cfg.zenoh.router_endpoints)
    assert cfg.daemon.store_path.startswith("/var/lib/cvfd/") and cfg.daemon.data_dir == "/var/lib/cvfd"
    assert cfg.time_scaling.speed_factor <= cfg.hal.franka.max_speed_factor


def test_real_cell_example_sets_every_key():
    """Every option of the shipped default (but the simulator's) and every field of the
    Franka and RealSense options is in the example, so nothing is left to a default
    nobody saw."""
    real = tomllib.loads(REAL_CELL.read_text())
    default = tomllib.loads(DEFAULT_CONFIG_PATH.read_text())
    for section, table in default.items():
        keys = {k for k in table if not (section == "hal" and k.startswith("sim_"))}
        assert keys <= set(real[section]), f"[{section}] lacks {sorted(keys - set(real[section]))}"
    for name, cls in (("franka", FrankaConfig), ("realsense", RealSenseConfig)):
        missing = {f.name for f in fields(cls)} - set(real["hal"][name])
        assert not missing, f"[hal.{name}] lacks {sorted(missing)}"


# --- real time on fake sysfs ---------------------------------------------------------------
@pytest.mark.parametrize(
    "realtime_file, uname, enforce, status",
    [
        ("1", NOT_RT, True, "ok"),  # /sys/kernel/realtime is what libfranka reads
        ("1", RT, True, "ok"),
        (None, RT, True, "fail"),  # PREEMPT_RT in uname -v alone: libfranka still refuses
        (None, RT, False, "warn"),
        (None, NOT_RT, True, "fail"),  # hal.franka.realtime = true refuses to move
        ("0", NOT_RT, False, "warn"),  # it moves, motions may abort
    ],
)
def test_kernel(tmp_path, realtime_file, uname, enforce, status):
    write_sys(tmp_path, realtime=realtime_file)
    ctx, checks = doctor.run_checks(
        real_config(tmp_path, realtime=enforce), fake_machine(tmp_path, uname=lambda: uname)
    )
    kernel = lines(checks, "kernel")
    assert kernel.status == status, kernel
    assert ("/sys/kernel/realtime" in kernel.found) == ("PREEMPT_RT" in uname[1] or status == "ok")


def test_kernel_is_informational_for_the_simulator(tmp_path):
    _, checks = doctor.run_checks(DEFAULT_CONFIG_PATH, fake_machine(tmp_path, uname=lambda: NOT_RT))
    assert lines(checks, "kernel").status == "skip"


def test_governors_mixed_all_performance_or_absent(tmp_path):
    mixed, same, none = tmp_path / "mixed", tmp_path / "same", tmp_path / "none"
    write_sys(mixed, governors=("performance", "powersave", "performance", "schedutil"))
    write_sys(same, governors=("performance",) * 4)
    none.mkdir()
    cfg = real_config(tmp_path)
    gov = lines(doctor.run_checks(cfg, fake_machine(mixed))[1], "cpu governor")
    assert gov.status == "warn" and "2 of 4" in gov.found and "cpu1 powersave" in gov.found
    assert "cpu3 schedutil" in gov.found and "cpu0" not in gov.found and "cpupower" in gov.advice
    assert lines(doctor.run_checks(cfg, fake_machine(same))[1], "cpu governor").status == "ok"
    absent = lines(doctor.run_checks(cfg, fake_machine(none))[1], "cpu governor")
    assert absent.status == "skip" and "VM or container" in absent.found
    assert lines(doctor.run_checks(DEFAULT_CONFIG_PATH, fake_machine(mixed))[1], "cpu governor").status == "skip"


@pytest.mark.parametrize(
    "limit, euid, groups, enforce, status",
    [
        (99, 1000, ["cvfd"], True, "ok"),
        (doctor.resource.RLIM_INFINITY, 1000, [], True, "ok"),
        (0, 0, ["root"], True, "ok"),  # root may set any priority
        (0, 1000, ["users"], False, "warn"),
        (50, 1000, ["realtime"], True, "fail"),  # below libfranka's 99, and enforced
    ],
)
def test_rtprio(tmp_path, limit, euid, groups, enforce, status):
    rlimits = {**LIMITS, doctor.resource.RLIMIT_RTPRIO: (limit, limit)}
    probes = fake_machine(tmp_path, getrlimit=rlimits.__getitem__, euid=lambda: euid, groups=lambda: groups)
    check = lines(doctor.run_checks(real_config(tmp_path, realtime=enforce), probes)[1], "rtprio")
    assert check.status == status, check
    if status != "ok":
        assert "limits.d" in check.advice and ("realtime has no rtprio" in check.advice) == ("realtime" in groups)


# --- the robot through local sockets -----------------------------------------------------------
def test_robot_ports_open_and_closed(tmp_path, listening):
    write_routes(
        tmp_path, ("eth1", "172.16.0.0", "0.0.0.0", "255.255.255.0"), ("eth0", "0.0.0.0", "192.168.1.1", "0.0.0.0")
    )
    write_sys(tmp_path, speeds={"eth1": 1000})
    probes = fake_machine(tmp_path, ports={doctor.FCI_PORT: listening, doctor.DESK_PORT: listening})
    _, checks = doctor.run_checks(real_config(tmp_path), probes)
    assert lines(checks, "robot fci").status == "ok" and lines(checks, "robot desk").status == "ok"
    hand = lines(checks, "robot hand")
    assert hand.status == "fail" and "ConnectionRefusedError" in hand.found and "Hand" in hand.advice
    latency = lines(checks, "robot latency")
    assert latency.status == "ok" and f":{doctor.DESK_PORT}" in latency.found
    route = lines(checks, "robot route")
    assert route.status == "ok" and "eth1" in route.found and "1000 Mb/s" in route.found
    assert lines(checks, "robot version").status == "ok"


def test_desk_without_fci_and_nothing_at_all(tmp_path, listening):
    cfg = real_config(tmp_path)
    desk_only = doctor.run_checks(cfg, fake_machine(tmp_path, ports={doctor.DESK_PORT: listening}))[1]
    fci = lines(desk_only, "robot fci")
    assert fci.status == "fail" and "activate FCI" in fci.advice
    assert lines(desk_only, "robot version").status == "skip"
    nothing = doctor.run_checks(cfg, fake_machine(tmp_path))[1]
    assert "static address" in lines(nothing, "robot fci").advice
    assert lines(nothing, "robot desk").status == "warn"
    assert lines(nothing, "robot latency").status == "skip"


def test_route_through_a_gateway_or_none(tmp_path):
    shared, none = tmp_path / "shared", tmp_path / "none"
    write_routes(shared, ("eth0", "0.0.0.0", "192.168.1.1", "0.0.0.0"))
    write_sys(shared, speeds={"eth0": 100})
    write_routes(none, ("eth0", "192.168.1.0", "0.0.0.0", "255.255.255.0"))
    cfg = real_config(tmp_path)
    route = lines(doctor.run_checks(cfg, fake_machine(shared))[1], "robot route")
    assert route.status == "warn" and "via 192.168.1.1" in route.found and "default route" in route.found
    assert "below 1000 Mb/s" in route.found
    missing = lines(doctor.run_checks(cfg, fake_machine(none))[1], "robot route")
    assert missing.status == "fail" and "172.16.0.1/24" in missing.advice


@pytest.mark.parametrize(
    "handshake, status, words",
    [
        ({"robot": 5, "gripper": 3}, "ok", "server version 5"),
        ({"robot": 6, "gripper": 3}, "fail", "speaks 5"),
        (
            RuntimeError("libfranka: Incompatible library version (Robot version: 6, Library version: 5)"),
            "fail",
            "compatibility matrix",
        ),
        (TimeoutError("no answer within 5 s"), "fail", "FCI active"),
    ],
)
def test_robot_server_version(tmp_path, listening, handshake, status, words):
    def franka_handshake(ip, timeout_s):
        if isinstance(handshake, Exception):
            raise handshake
        return handshake

    probes = fake_machine(tmp_path, ports={doctor.FCI_PORT: listening}, franka_handshake=franka_handshake)
    check = lines(doctor.run_checks(real_config(tmp_path), probes)[1], "robot version")
    assert check.status == status and words in check.found + check.advice, check


def test_libfranka_version_from_the_bundled_library(tmp_path):
    probes = fake_machine(tmp_path, dist_files=lambda name: ["panda_python.libs/libfranka-0d1e2f.so.0.8.0"])
    check = lines(doctor.run_checks(real_config(tmp_path), probes)[1], "libfranka")
    assert check.status == "ok" and "0.8.0" in check.found and "server version 4" in check.found
    fr3 = fake_machine(tmp_path, dist_files=lambda name: ["panda_python.libs/libfranka-0d1e2f.so.0.13.3"])
    assert lines(doctor.run_checks(real_config(tmp_path), fr3)[1], "libfranka").status == "warn"


def test_missing_driver_names_the_pip_command(tmp_path):
    probes = fake_machine(tmp_path, import_module=fake_imports(("pinocchio", "open3d", "zenoh", "pyrealsense2")))
    check = lines(doctor.run_checks(real_config(tmp_path), probes)[1], "package panda_py")
    assert check.status == "fail" and ".[franka]" in check.advice
    sim = lines(doctor.run_checks(DEFAULT_CONFIG_PATH, probes)[1], "package panda_py")
    assert sim.status == "skip"


# --- the camera ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "devices, name, status, words",
    [
        ([], "camera", "fail", "udev"),
        ([dict(D415, serial="999")], "camera", "fail", "not among"),
        ([dict(D415)], "camera", "ok", "D415"),
        ([dict(D415, usb="2.1")], "camera usb", "fail", "USB 3"),
        ([dict(D415, firmware="5.12.7.100")], "camera firmware", "warn", "recommends 5.16.0.1"),
        ([dict(D415, firmware="5.17.0.9")], "camera firmware", "ok", "5.17.0.9"),
    ],
)
def test_camera(tmp_path, devices, name, status, words):
    probes = fake_machine(tmp_path, realsense_devices=lambda: devices)
    check = lines(doctor.run_checks(real_config(tmp_path), probes)[1], name)
    assert check.status == status and words in check.found + check.advice, check


def test_describe_realsense_reads_camera_info_from_a_device():
    rs = pytest.importorskip("pyrealsense2")
    dev = rs.software_device()
    dev.register_info(rs.camera_info.name, "Intel RealSense D415")
    dev.register_info(rs.camera_info.serial_number, "012345678901")
    dev.register_info(rs.camera_info.usb_type_descriptor, "3.2")
    info = doctor.describe_realsense(dev)
    assert info == {"name": "Intel RealSense D415", "serial": "012345678901", "usb": "3.2"}


# --- store, bus, robustness ------------------------------------------------------------------
def test_store_below_a_file_fails_for_the_real_cell(tmp_path):
    (tmp_path / "afile").write_text("")
    cfg = real_config(tmp_path)
    cfg.write_text(cfg.read_text().replace(f'data_dir = "{tmp_path}/state"', f'data_dir = "{tmp_path}/afile/data"'))
    _, checks = doctor.run_checks(cfg, fake_machine(tmp_path))
    assert lines(checks, "store").status == "ok" and "GiB free" in lines(checks, "store").found
    assert lines(checks, "data dir").status == "fail"


def test_zenoh_files_and_router(tmp_path, listening):
    (tmp_path / "ca.pem").write_text("x")
    cfg = real_config(tmp_path)
    text = cfg.read_text().replace("tls/router.farm.local:7447", f"tcp/127.0.0.1:{listening}")
    cfg.write_text(
        text.replace(
            "[zenoh]\n", f'[zenoh]\ntls_root_ca = "{tmp_path}/ca.pem"\naccess_control_file = "{tmp_path}/acl.json5"\n'
        )
    )
    _, checks = doctor.run_checks(cfg, fake_machine(tmp_path))
    assert lines(checks, "zenoh ca").status == "ok"
    acl = lines(checks, "zenoh acl")
    assert acl.status == "fail" and "acl.json5" in acl.found and "access_control_ws0.json5" in acl.advice
    assert lines(checks, "zenoh").status == "skip"
    assert lines(checks, "zenoh router").status == "ok"
    cfg.write_text(cfg.read_text().replace(f"tcp/127.0.0.1:{listening}", f"tcp/127.0.0.1:{closed_port()}"))
    assert lines(doctor.run_checks(cfg, fake_machine(tmp_path))[1], "zenoh router").status == "fail"


def test_a_check_that_raises_becomes_a_fail_line(tmp_path):
    def broken():
        raise RuntimeError("uname exploded")

    _, checks = doctor.run_checks(real_config(tmp_path), fake_machine(tmp_path, uname=broken))
    kernel = lines(checks, "kernel")
    assert kernel.status == "fail" and "RuntimeError: uname exploded" in kernel.found
    assert lines(checks, "zenoh").status in ("ok", "warn")  # the checks after it still ran


def test_json_report_parses_and_counts(tmp_path, listening, capsys):
    probes = fake_machine(tmp_path, ports={p: listening for p in (doctor.FCI_PORT, doctor.HAND_PORT, doctor.DESK_PORT)})
    write_routes(tmp_path, ("eth1", "172.16.0.0", "0.0.0.0", "255.255.255.0"))
    write_sys(tmp_path, realtime="1", governors=("performance",) * 2)
    cfg = real_config(tmp_path)
    cfg.write_text(cfg.read_text().replace("tls/router.farm.local:7447", f"tcp/127.0.0.1:{listening}"))
    status = doctor.main(cfg, as_json=True, probes=probes)
    report = json.loads(capsys.readouterr().out)
    assert status == (0 if report["ok"] else 1)
    assert set(report["counts"]) == set(doctor.STATUSES)
    assert sum(report["counts"].values()) == len(report["checks"])
    assert all(set(c) == {"name", "status", "found", "advice"} for c in report["checks"])
    # a fully equipped fake cell: only the uncalibrated hand-eye and the missing TLS warn
    assert report["counts"]["fail"] == 0, [c for c in report["checks"] if c["status"] == "fail"]
    assert {c["name"] for c in report["checks"] if c["status"] == "warn"} == {"hand-eye", "zenoh"}


@pytest.mark.parametrize(
    "memlock, status", [(64 * 1024, "warn"), (doctor.MEMLOCK_MIN_BYTES, "ok"), (doctor.resource.RLIM_INFINITY, "ok")]
)
def test_memlock(tmp_path, memlock, status):
    rlimits = {**LIMITS, doctor.resource.RLIMIT_MEMLOCK: (memlock, memlock)}
    check = lines(
        doctor.run_checks(real_config(tmp_path), fake_machine(tmp_path, getrlimit=rlimits.__getitem__))[1], "memlock"
    )
    assert check.status == status and (status == "ok" or "memlock unlimited" in check.advice)


@pytest.mark.parametrize("seconds, status", [(0.2e-3, "ok"), (0.8e-3, "warn"), (2e-3, "fail")])
def test_robot_latency_against_the_1ms_cycle(tmp_path, seconds, status):
    probes = fake_machine(tmp_path, connect=lambda host, port, timeout_s: seconds)
    check = lines(doctor.run_checks(real_config(tmp_path), probes)[1], "robot latency")
    assert check.status == status and f"median {seconds * 1e3:.3f} ms" in check.found
    assert (status == "ok") == (check.advice == "")
