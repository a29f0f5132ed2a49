"""``cvfd doctor``: what this machine lacks for the configured cell.

Each check is a small function of a :class:`Context` (the configuration and the
:class:`Probes`) that returns :class:`Check` lines: ``ok``, ``warn``, ``fail`` or
``skip``, what was found, what to do. Everything the checks look at goes through the
probes (the filesystem root under which ``/sys`` and ``/proc`` are read, TCP connects,
imports, the RealSense device query, the robot handshake), so that the tests run the
same logic on fake trees and local sockets. Every probe is bounded in time, and an
exception inside a check becomes a ``fail`` line naming it: the doctor never hangs and
never prints a traceback.

For the simulator, what only the real cell needs (real-time kernel, robot, camera) is
informational (``ok`` or ``skip``); for the real cell it warns or fails.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata
import ipaddress
import json
import os
import re
import resource
import shutil
import socket
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

from cvfd.errors import CvfdError
from cvfd.hal.franka import PANDA_PY_INSTALL

Status = Literal["ok", "warn", "fail", "skip"]
STATUSES: tuple[str, ...] = ("ok", "warn", "fail", "skip")

#: Bound of one TCP connect (s): the robot is one cable away, a live port answers in
#: well under a millisecond.
CONNECT_TIMEOUT_S = 0.5
#: libfranka's command port on the controller (research_interface::robot::kCommandPort),
#: the Franka Hand's (research_interface::gripper::kCommandPort), Desk's https.
FCI_PORT = 1337
HAND_PORT = 1338
DESK_PORT = 443
#: Timed connects for the round trip, and what libfranka's 1 kHz loop tolerates: the
#: whole cycle (state in, command out) must fit in 1 ms; cvfd's margin gives the link
#: at most half of it.
RTT_SAMPLES = 5
RTT_GOOD_S = 0.5e-3
RTT_MAX_S = 1.0e-3
#: A gigabit link to the controller (Franka recommends 1000BASE-T for the FCI).
LINK_SPEED_MIN_MBPS = 1000
#: The libfranka handshake (a Connect, no motion) runs in a child process, killed after
#: this: on a direct link it takes well under a second, the interpreter's start included.
HANDSHAKE_TIMEOUT_S = 5.0
#: The RealSense device query runs on a thread, abandoned after this.
DEVICE_QUERY_TIMEOUT_S = 5.0
#: Per libfranka release for the Panda (FER): the robot and gripper server versions it
#: speaks and the robot system version it needs (Franka's compatibility matrix); 0.10
#: and later are for the FR3.
SERVER_VERSIONS: dict[tuple[int, ...], tuple[int, int, str]] = {
    (0, 7): (3, 3, "3.0.0"), (0, 8): (4, 3, "4.0.0"), (0, 9): (5, 3, "4.2.1")}
#: panda-python's PyPI wheels bundle this libfranka; the file name says which.
PANDA_PY_PYPI_LIBFRANKA = "0.9.2"
_BUNDLED_LIBFRANKA = re.compile(r"libfranka[^/]*\.so\.(\d+\.\d+\.\d+)$")
#: Franka's real-time group limits: memlock 102400 KiB.
MEMLOCK_MIN_BYTES = 102400 * 1024
#: Free space the store and captures should have (captures: a few MB per task).
FREE_SPACE_MIN_BYTES = 1 << 30
PYTHON_MIN = (3, 11)
#: Width of the name column of the text report (longer names push their line).
NAME_WIDTH = 20
INSTALL_FRANKA = f"{PANDA_PY_INSTALL}; it bundles libfranka 0.9.2, for the Panda (FER); an FR3 needs pylibfranka"
DOCS = "docs/real-cell.md"


@dataclass(frozen=True)
class Check:
    """One line of the report.

    Attributes
    ----------
    name : str
        What was checked ("kernel", "robot fci", ...).
    status : {"ok", "warn", "fail", "skip"}
        ``fail``: the cell will not work; ``warn``: it may work badly; ``skip``: not
        checked (not needed for this cell, or a prerequisite is missing).
    found : str
        What was found, in words.
    advice : str
        What to do ("" when nothing).
    """

    name: str
    status: Status
    found: str
    advice: str = ""

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"check {self.name}: status {self.status!r} is not one of {STATUSES}")


# --- probes --------------------------------------------------------------------------
def _bounded(fn: Callable[[], Any], timeout_s: float, what: str) -> Any:
    """``fn()`` on a daemon thread; TimeoutError if it takes longer than ``timeout_s``
    (the thread is abandoned: getaddrinfo and USB queries cannot be interrupted)."""
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["value"] = fn()
        except BaseException as e:  # noqa: BLE001 - handed to the caller
            box["error"] = e

    t = threading.Thread(target=run, name=f"cvfd-doctor-{what}", daemon=True)
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        raise TimeoutError(f"{what}: no answer within {timeout_s:g} s")
    if "error" in box:
        raise box["error"]
    return box.get("value")


def tcp_connect(host: str, port: int, timeout_s: float) -> float:
    """Seconds a TCP connect to ``host:port`` took (name resolution not counted);
    OSError (refused, unreachable) or TimeoutError."""
    infos = _bounded(lambda: socket.getaddrinfo(host, port, type=socket.SOCK_STREAM), timeout_s, f"resolving {host}")
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as s:
        s.settimeout(timeout_s)
        t0 = time.perf_counter()
        s.connect(address)
        return time.perf_counter() - t0


def _dist_version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def _dist_files(name: str) -> list[str]:
    try:
        return [str(f) for f in importlib.metadata.files(name) or ()]
    except importlib.metadata.PackageNotFoundError:
        return []


def _group_names() -> list[str]:
    import grp

    names = []
    for gid in sorted(set(os.getgroups()) | {os.getegid()}):
        try:
            names.append(grp.getgrgid(gid).gr_name)
        except KeyError:
            names.append(str(gid))
    return names


def describe_realsense(dev: Any) -> dict[str, str]:
    """The camera_info fields the doctor reads from a pyrealsense2 ``device`` (those it
    supports): name, serial, usb (``usb_type_descriptor``, e.g. "3.2"), firmware,
    recommended_firmware."""
    import pyrealsense2 as rs

    fields = {"name": rs.camera_info.name, "serial": rs.camera_info.serial_number,
              "usb": rs.camera_info.usb_type_descriptor, "firmware": rs.camera_info.firmware_version,
              "recommended_firmware": rs.camera_info.recommended_firmware_version}
    return {key: dev.get_info(info) for key, info in fields.items() if dev.supports(info)}


def query_realsense() -> list[dict[str, str]]:
    """Every RealSense librealsense sees, described by :func:`describe_realsense`."""
    import pyrealsense2 as rs

    return [describe_realsense(dev) for dev in rs.context().query_devices()]


#: Runs in a child process: a libfranka Connect (no motion) and the server versions.
_HANDSHAKE = """\
import json, sys
from panda_py import libfranka
out = {}
robot = libfranka.Robot(sys.argv[1], libfranka.RealtimeConfig.kIgnore)
out["robot"] = int(robot.server_version())
try:
    out["gripper"] = int(libfranka.Gripper(sys.argv[1]).server_version())
except Exception as e:
    out["gripper_error"] = str(e)
print(json.dumps(out))
"""


def franka_handshake(robot_ip: str, timeout_s: float) -> dict:
    """``{"robot": server version, "gripper": ...}`` from a libfranka Connect in a child
    process (killed after ``timeout_s``); RuntimeError with libfranka's message (e.g. an
    incompatible version) when the connect fails, TimeoutError when it hangs."""
    try:
        run = subprocess.run([sys.executable, "-c", _HANDSHAKE, robot_ip], capture_output=True, text=True,
                             timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise TimeoutError(f"the libfranka connect to {robot_ip} did not finish within {timeout_s:g} s") from None
    if run.returncode != 0:
        lines = [ln for ln in run.stderr.strip().splitlines() if ln.strip()]
        raise RuntimeError(lines[-1] if lines else f"exit status {run.returncode}")
    return json.loads(run.stdout.strip().splitlines()[-1])


@dataclass
class Probes:
    """Everything the checks look at; the defaults look at this machine.

    Attributes
    ----------
    root : Path
        Filesystem root under which ``sys/`` and ``proc/`` are read.
    uname : () -> (release, version)
        The kernel's release and version strings (``uname -r``, ``uname -v``).
    import_module, dist_version, dist_files : callables
        Import a module by name; the installed version of a distribution (None if
        absent); the files it installed (paths relative to site-packages).
    connect : (host, port, timeout_s) -> seconds
        A TCP connect; raises OSError / TimeoutError.
    getrlimit, euid, groups : callables
        Resource limits (``resource.getrlimit``), the effective user id, the names of
        this process's groups.
    realsense_devices : () -> list of dict
        The RealSense cameras attached (see :func:`describe_realsense`).
    franka_handshake : (robot_ip, timeout_s) -> dict
        The robot's and the hand's server versions (see :func:`franka_handshake`).
    timeout_s : float
        Bound of each TCP connect (s).
    """

    root: Path = Path("/")
    uname: Callable[[], tuple[str, str]] = lambda: (os.uname().release, os.uname().version)
    import_module: Callable[[str], Any] = importlib.import_module
    dist_version: Callable[[str], str | None] = _dist_version
    dist_files: Callable[[str], list[str]] = _dist_files
    connect: Callable[[str, int, float], float] = tcp_connect
    getrlimit: Callable[[int], tuple[int, int]] = resource.getrlimit
    euid: Callable[[], int] = os.geteuid
    groups: Callable[[], list[str]] = _group_names
    realsense_devices: Callable[[], list[dict[str, str]]] = query_realsense
    franka_handshake: Callable[[str, float], dict] = franka_handshake
    timeout_s: float = CONNECT_TIMEOUT_S

    def path(self, absolute: str) -> Path:
        return self.root / absolute.lstrip("/")


@dataclass
class Context:
    """What the checks share: the configuration (None if it did not load), the probes,
    and what earlier checks learnt (``facts``: e.g. whether the FCI port answered)."""

    config: Any
    config_path: Path | None
    probes: Probes
    facts: dict[str, Any] = field(default_factory=dict)

    @property
    def cell(self) -> str | None:
        return None if self.config is None else self.config.hal.cell

    @property
    def real(self) -> bool:
        return self.cell == "real"

    def needed(self, status: Status) -> Status:
        """``status`` for the real cell; informational ``skip`` otherwise."""
        return status if self.real else "skip"


# --- configuration -----------------------------------------------------------------
def check_config(ctx: Context) -> list[Check]:
    from cvfd.config import DEFAULT_CONFIG_PATH, load_config

    shown = ctx.config_path or DEFAULT_CONFIG_PATH
    try:
        ctx.config = load_config(ctx.config_path)
    except CvfdError as e:
        return [Check("config", "fail", f"{shown} does not load: {e}", "fix the file; cvfd config check FILE "
                      "names each bad key")]
    hal = ctx.config.hal
    note = ""
    if ctx.config_path is None and ctx.probes.path("/etc/cvfd/cvfd.toml").is_file():
        note = "the service reads /etc/cvfd/cvfd.toml: cvfd doctor --config /etc/cvfd/cvfd.toml"
    what = {"sim": "the simulated workstation", "real": "the real cell"}[hal.cell]
    return [Check("config", "ok", f"{shown} loads: {what} (robot {hal.robot}, gripper {hal.gripper}, "
                  f"camera {hal.camera})", note)]


def check_speed(ctx: Context) -> list[Check]:
    if not ctx.real:
        return []
    planned, ceiling = ctx.config.time_scaling.speed_factor, ctx.config.hal.franka.speed_factor
    found = f"motions planned at {planned:g} of the Panda's limits, the driver's ceiling {ceiling:g}"
    if planned > ceiling:
        return [Check("speed", "fail", found + ": every trajectory would be refused",
                      "[time_scaling] speed_factor at or below [hal.franka] speed_factor")]
    return [Check("speed", "ok", found)]


def check_hand_eye(ctx: Context) -> list[Check]:
    from cvfd.hal.factory import HalConfig

    if not ctx.real:
        return []  # the simulator mounts its camera where the config says
    hal, default = ctx.config.hal, HalConfig()
    found = f"camera at {list(hal.hand_eye_position_m)} m in panda_hand"
    if (hal.hand_eye_position_m, hal.hand_eye_quaternion) == (default.hand_eye_position_m, default.hand_eye_quaternion):
        return [Check("hand-eye", "warn", found + ": the shipped default, not this cell's",
                      f"calibrate: cvfd calibrate hand-eye --config {ctx.config_path or 'FILE'} --write "
                      f"({DOCS}, section 6)")]
    return [Check("hand-eye", "ok", found)]


# --- Python and packages ---------------------------------------------------------------
def check_python(ctx: Context) -> list[Check]:
    v = sys.version_info
    found = f"Python {v.major}.{v.minor}.{v.micro} ({sys.executable})"
    if (v.major, v.minor) < PYTHON_MIN:
        return [Check("python", "fail", found, f"cvfd needs Python >= {PYTHON_MIN[0]}.{PYTHON_MIN[1]}")]
    return [Check("python", "ok", found)]


#: (module, distribution, needed by the real cell only, pip command)
PACKAGES = (
    ("pinocchio", "pin", False, "pip install -e ."),
    ("open3d", "open3d", False, "pip install -e ."),
    ("zenoh", "eclipse-zenoh", False, "pip install -e ."),
    ("pyrealsense2", "pyrealsense2", True, "pip install -e .  (and apt install libusb-1.0-0)"),
)
#: The robot driver per hal.franka.driver: (module, distribution, pip command).
DRIVERS = {
    "panda-python": ("panda_py", "panda-python", INSTALL_FRANKA),
    "pylibfranka": ("pylibfranka", "pylibfranka", "pip install pylibfranka (libfranka >= 0.15, the FR3 only)"),
}


def _package(ctx: Context, module: str, dist: str, real_only: bool, pip: str) -> Check:
    name = f"package {module}"
    try:
        ctx.probes.import_module(module)
    except Exception as e:  # noqa: BLE001 - ImportError, or a missing shared library (OSError)
        status: Status = ctx.needed("fail") if real_only else "fail"
        return Check(name, status, f"{dist} does not import ({type(e).__name__}: {e})",
                     pip if status != "skip" else "not needed for the simulator")
    ctx.facts[module] = True
    return Check(name, "ok", f"{dist} {ctx.probes.dist_version(dist) or '(version unknown)'}")


def check_packages(ctx: Context) -> list[Check]:
    driver = ctx.config.hal.franka.driver if ctx.config is not None else "panda-python"
    module, dist, pip = DRIVERS.get(driver, DRIVERS["panda-python"])
    return [_package(ctx, *p) for p in PACKAGES] + [_package(ctx, module, dist, True, pip)]


def _libfranka_version(ctx: Context) -> tuple[str, str]:
    """(version, where it came from) of the libfranka panda_py bundles."""
    lib = ctx.probes.import_module("panda_py.libfranka")
    version = getattr(lib, "__version__", None)
    if version:
        return str(version), "panda_py.libfranka.__version__"
    # The wheels bundle the library as panda_python.libs/libfranka-<hash>.so.<version>.
    for f in ctx.probes.dist_files("panda-python"):
        m = _BUNDLED_LIBFRANKA.search(f)
        if m:
            return m.group(1), f"bundled {Path(f).name}"
    return PANDA_PY_PYPI_LIBFRANKA, "assumed: the PyPI wheel's; the module does not say"


def check_libfranka(ctx: Context) -> list[Check]:
    if ctx.config is not None and ctx.config.hal.franka.driver != "panda-python":
        return [Check("libfranka", "skip", f"driver {ctx.config.hal.franka.driver}: the doctor reads libfranka's "
                      "version through panda_py only")]
    if not ctx.facts.get("panda_py"):
        return [Check("libfranka", "skip", "panda_py is not installed")]
    version, source = _libfranka_version(ctx)
    ctx.facts["libfranka"] = version
    expected = SERVER_VERSIONS.get(_version_tuple(version)[:2])
    if expected is None:
        return [Check("libfranka", ctx.needed("warn"), f"libfranka {version} ({source}): not a Panda (FER) release",
                      "the Panda needs libfranka 0.9.x (panda-python from PyPI); 0.10 and later are for the FR3")]
    ctx.facts["server_versions"] = expected
    return [Check("libfranka", "ok", f"libfranka {version} ({source}): speaks robot server version {expected[0]}, "
                  f"gripper {expected[1]} (Panda system version >= {expected[2]})")]


def check_segmenter(ctx: Context) -> list[Check]:
    if ctx.config is None or ctx.config.perception.segmenter != "sam":
        return []
    path = Path(ctx.config.perception.sam_checkpoint)
    lines = []
    if not (path.is_file() and os.access(path, os.R_OK)):
        lines.append(Check("sam checkpoint", "fail", f"{path} is not a readable file",
                           "copy the Segment Anything checkpoint there (weights are never downloaded)"))
    else:
        lines.append(Check("sam checkpoint", "ok", f"{path}, {path.stat().st_size / 1e6:.0f} MB"))
    for module, dist in (("torch", "torch"), ("segment_anything", "segment-anything")):
        lines.append(_package(ctx, module, dist, False, 'pip install -e ".[sam]"'))
    return lines


# --- real time -------------------------------------------------------------------------------
def check_kernel(ctx: Context) -> list[Check]:
    release, version = ctx.probes.uname()
    flag = ctx.probes.path("/sys/kernel/realtime")
    rt_flag = flag.is_file() and flag.read_text().strip() == "1"
    found = f"kernel {release} ({version})"
    if rt_flag:
        return [Check("kernel", "ok", found + ": PREEMPT_RT (/sys/kernel/realtime = 1)")]
    if "PREEMPT_RT" in version:
        # libfranka's hasRealtimeKernel() reads only /sys/kernel/realtime.
        status: Status = "fail" if _enforces_realtime(ctx) else ctx.needed("warn")
        return [Check("kernel", status, found + ": PREEMPT_RT, but no /sys/kernel/realtime = 1, which is what "
                      "libfranka checks" + (" (hal.franka.realtime = true: it refuses to move)" if status == "fail"
                                            else ""),
                      "a kernel with the RT patch's /sys/kernel/realtime (Debian's linux-image-rt-amd64, Ubuntu "
                      "Pro's realtime-kernel)" if ctx.real else "")]
    if not ctx.real:
        return [Check("kernel", "skip", found + ": not PREEMPT_RT", "the simulator does not need one")]
    if _enforces_realtime(ctx):
        return [Check("kernel", "fail", found + ": not PREEMPT_RT, and hal.franka.realtime = true refuses to move "
                      "without it", f"install a PREEMPT_RT kernel ({DOCS}, section 2)")]
    return [Check("kernel", "warn", found + ": not PREEMPT_RT (hal.franka.realtime = false: the arm moves, but "
                  "latency spikes abort motions with communication_constraints_violation)",
                  f"install a PREEMPT_RT kernel ({DOCS}, section 2)")]


def _enforces_realtime(ctx: Context) -> bool:
    return ctx.real and ctx.config.hal.franka.realtime


def _limit_text(value: int) -> str:
    return "unlimited" if value == resource.RLIM_INFINITY else str(value)


def check_rtprio(ctx: Context) -> list[Check]:
    # libfranka's control thread asks for the highest SCHED_FIFO priority.
    wanted = os.sched_get_priority_max(os.SCHED_FIFO)
    soft, _ = ctx.probes.getrlimit(resource.RLIMIT_RTPRIO)
    groups = ctx.probes.groups()
    found = f"rtprio limit {_limit_text(soft)} (ulimit -r), groups: {', '.join(groups) or 'none'}"
    if ctx.probes.euid() == 0:
        return [Check("rtprio", "ok", found + "; root may set any priority",
                      "the service runs as cvfd with LimitRTPRIO=99 (systemd/cvfd.service)" if ctx.real else "")]
    if soft == resource.RLIM_INFINITY or soft >= wanted:
        return [Check("rtprio", "ok", found)]
    member = "realtime" in groups
    advice = ("the group realtime has no rtprio limit: add '@realtime - rtprio 99' to "
              "/etc/security/limits.d/99-realtime.conf, log in again" if member else
              "for shell runs: sudo usermod -aG realtime $USER with '@realtime - rtprio 99' in "
              "/etc/security/limits.d/99-realtime.conf, log in again; the service has LimitRTPRIO=99")
    # A shell run with hal.franka.realtime = true is refused; the service gets the limit from its unit.
    status = "fail" if _enforces_realtime(ctx) else ctx.needed("warn")
    return [Check("rtprio", status, found + f": libfranka wants SCHED_FIFO priority {wanted}",
                  advice if ctx.real else "")]


def check_memlock(ctx: Context) -> list[Check]:
    soft, _ = ctx.probes.getrlimit(resource.RLIMIT_MEMLOCK)
    found = f"memlock limit {_limit_text(soft)} bytes (ulimit -l is in KiB)"
    if ctx.probes.euid() == 0 or soft == resource.RLIM_INFINITY or soft >= MEMLOCK_MIN_BYTES:
        return [Check("memlock", "ok", found)]
    return [Check("memlock", ctx.needed("warn"), found + f": below Franka's {MEMLOCK_MIN_BYTES // 1024} KiB",
                  "'@realtime - memlock unlimited' in /etc/security/limits.d/99-realtime.conf "
                  "(the service has LimitMEMLOCK=infinity)" if ctx.real else "")]


def check_governor(ctx: Context) -> list[Check]:
    cpus = ctx.probes.path("/sys/devices/system/cpu")
    files = sorted(cpus.glob("cpu[0-9]*/cpufreq/scaling_governor"), key=lambda p: int(p.parent.parent.name[3:]))
    if not files:
        return [Check("cpu governor", "skip", "no cpufreq in /sys (a VM or container: the host sets the clock)",
                      "on the cell's own PC this must be 'performance'" if ctx.real else "")]
    governors = {p.parent.parent.name: p.read_text().strip() for p in files}
    other = {cpu: g for cpu, g in governors.items() if g != "performance"}
    if not other:
        return [Check("cpu governor", "ok", f"performance on all {len(governors)} cores")]
    found = f"{len(other)} of {len(governors)} cores not 'performance': " + ", ".join(
        f"{cpu} {g}" for cpu, g in list(other.items())[:8]) + (" ..." if len(other) > 8 else "")
    return [Check("cpu governor", ctx.needed("warn"), found,
                  "frequency changes show up as missed control cycles: sudo cpupower frequency-set -g performance"
                  if ctx.real else "")]


# --- the robot ----------------------------------------------------------------------------------
def _robot_ip(ctx: Context) -> str | None:
    return ctx.config.hal.franka.robot_ip if ctx.real else None


def _try_connect(ctx: Context, host: str, port: int) -> tuple[float | None, str]:
    try:
        return ctx.probes.connect(host, port, ctx.probes.timeout_s), ""
    except (OSError, TimeoutError) as e:
        return None, type(e).__name__ if not str(e) else f"{type(e).__name__}: {e}"


def check_robot_ports(ctx: Context) -> list[Check]:
    ip = _robot_ip(ctx)
    if ip is None:
        return [Check("robot", "skip", "the simulator has no robot to reach")]
    lines = []
    answered = {}
    for name, port, role in (("robot fci", FCI_PORT, "libfranka's command port"),
                             ("robot hand", HAND_PORT, "the Franka Hand's command port"),
                             ("robot desk", DESK_PORT, "Desk (https)")):
        seconds, error = _try_connect(ctx, ip, port)
        answered[port] = seconds is not None
        if seconds is not None:
            lines.append(Check(name, "ok", f"{ip}:{port} ({role}) accepts TCP in {seconds * 1e3:.2f} ms"))
        else:
            lines.append(Check(name, "fail", f"{ip}:{port} ({role}): {error}", ""))
    ctx.facts["robot_ports"] = answered
    fci, hand, desk = (lines[0], lines[1], lines[2])
    if not answered[FCI_PORT]:
        advice = ("Desk answers but FCI does not: unlock the brakes and activate FCI in Desk" if answered[DESK_PORT]
                  else f"nothing answers at {ip}: cable to the Control box's LAN port, this PC's static address in "
                  f"its subnet (172.16.0.x/24), hal.franka.robot_ip as set in Desk ({DOCS})")
        lines[0] = dataclasses.replace(fci, advice=advice)
    if not answered[HAND_PORT]:
        lines[1] = dataclasses.replace(hand, advice="is the Franka Hand mounted and enabled in Desk (Settings, End effector)?")
    if not answered[DESK_PORT]:
        lines[2] = dataclasses.replace(desk, status="warn",
                                       advice="Desk is where FCI is activated and the brakes unlocked: "
                                       f"open https://{ip} from this PC")
    return lines


def check_robot_latency(ctx: Context) -> list[Check]:
    ip = _robot_ip(ctx)
    ports = ctx.facts.get("robot_ports", {})
    # Desk's port first: a bare connect to libfranka's command port is a client that never says hello.
    port = next((p for p in (DESK_PORT, FCI_PORT) if ports.get(p)), None)
    if ip is None:
        return []
    if port is None:
        return [Check("robot latency", "skip", "no robot port answers")]
    samples = []
    for _ in range(RTT_SAMPLES):
        seconds, error = _try_connect(ctx, ip, port)
        if seconds is None:
            return [Check("robot latency", "warn", f"a connect to {ip}:{port} failed midway: {error}",
                          "a flaky link: check the cable and that no switch sits between PC and Control")]
        samples.append(seconds)
    median, worst = statistics.median(samples), max(samples)
    found = f"TCP connect to {ip}:{port}: median {median * 1e3:.3f} ms, worst {worst * 1e3:.3f} ms of {RTT_SAMPLES}"
    if worst <= RTT_GOOD_S:
        return [Check("robot latency", "ok", found)]
    status: Status = "warn" if median <= RTT_MAX_S else "fail"
    return [Check("robot latency", status, found + ": libfranka's cycle is 1 ms",
                  "a direct cable on a dedicated NIC (no switch, no Wi-Fi, no USB adapter); measure with "
                  "panda-py's examples/communication_test.py")]


def _routes(ctx: Context) -> list[tuple[str, int, int, int]]:
    """(interface, destination, gateway, mask) of each IPv4 route in /proc/net/route."""
    text = ctx.probes.path("/proc/net/route").read_text()
    routes = []
    for line in text.splitlines()[1:]:
        cols = line.split()
        if len(cols) >= 8:
            # the kernel writes addresses as host-order hex: little-endian on x86 and arm
            dest, gateway, mask = (int.from_bytes(bytes.fromhex(c), "little") for c in (cols[1], cols[2], cols[7]))
            routes.append((cols[0], dest, gateway, mask))
    return routes


def check_robot_route(ctx: Context) -> list[Check]:
    ip = _robot_ip(ctx)
    if ip is None:
        return []
    try:
        target = int(ipaddress.IPv4Address(ip))
    except ipaddress.AddressValueError:
        return [Check("robot route", "skip", f"hal.franka.robot_ip {ip!r} is a name, not an IPv4 address",
                      "give the controller's address (e.g. 172.16.0.2): no name lookup on the control path")]
    routes = [r for r in _routes(ctx) if target & r[3] == r[1]]
    if not routes:
        return [Check("robot route", "fail", f"no route to {ip}",
                      "give this PC's dedicated NIC a static address in the controller's subnet, e.g. 172.16.0.1/24")]
    iface, _, gateway, mask = max(routes, key=lambda r: bin(r[3]).count("1"))
    via = f" via {ipaddress.IPv4Address(gateway)}" if gateway else ""
    found = f"{ip} on {iface}{via}"
    speed = _link_speed(ctx, iface)
    if speed is not None:
        found += f", {speed} Mb/s"
    problems = []
    if gateway:
        problems.append("reached through a gateway, not a direct link")
    if mask == 0 or any(r[0] == iface and r[3] == 0 for r in _routes(ctx)):
        problems.append(f"{iface} also carries the default route (not a dedicated NIC)")
    if speed is not None and speed < LINK_SPEED_MIN_MBPS:
        problems.append(f"link below {LINK_SPEED_MIN_MBPS} Mb/s")
    if problems:
        return [Check("robot route", "warn", found + ": " + "; ".join(problems),
                      "libfranka wants a dedicated gigabit NIC cabled straight to the Control box")]
    return [Check("robot route", "ok", found)]


def _link_speed(ctx: Context, iface: str) -> int | None:
    try:
        speed = int(ctx.probes.path(f"/sys/class/net/{iface}/speed").read_text().strip())
    except (OSError, ValueError):  # virtual links have no speed (EINVAL on read)
        return None
    return speed if speed > 0 else None


def check_robot_version(ctx: Context) -> list[Check]:
    ip = _robot_ip(ctx)
    if ip is None:
        return []
    if not ctx.facts.get("robot_ports", {}).get(FCI_PORT):
        return [Check("robot version", "skip", "the FCI port does not answer: the server version cannot be read")]
    if ctx.config.hal.franka.driver != "panda-python":
        return [Check("robot version", "skip", "read through panda_py only")]
    if not ctx.facts.get("panda_py"):
        return [Check("robot version", "skip", "panda_py is not installed", INSTALL_FRANKA)]
    try:
        versions = ctx.probes.franka_handshake(ip, HANDSHAKE_TIMEOUT_S)
    except TimeoutError as e:
        return [Check("robot version", "fail", f"libfranka {ctx.facts.get('libfranka', '?')}: {e}",
                      "the port accepts TCP but no Franka controller answers libfranka's Connect: is "
                      f"{ip} the controller (not a proxy or another host, see robot route)? is FCI active in Desk?")]
    except RuntimeError as e:
        incompatible = "incompatible" in str(e).lower()
        return [Check("robot version", "fail", f"libfranka {ctx.facts.get('libfranka', '?')} cannot connect: {e}",
                      "the robot's system version needs another libfranka (Franka's compatibility matrix; "
                      "panda-python's release page has wheels per libfranka)" if incompatible else
                      "is another program (the cvfd service, Desk's apps) connected? stop it and retry")]
    found = f"robot server version {versions.get('robot')}, gripper {versions.get('gripper', versions.get('gripper_error'))}"
    expected = ctx.facts.get("server_versions")
    if expected and versions.get("robot") != expected[0]:
        return [Check("robot version", "fail", found + f"; libfranka {ctx.facts['libfranka']} speaks {expected[0]}",
                      "install the panda-python build for the robot's system version")]
    return [Check("robot version", "ok", found)]


# --- the camera ------------------------------------------------------------------------------------
def _version_tuple(text: str) -> tuple[int, ...]:
    return tuple(int(p) for p in re.findall(r"\d+", text))


def check_camera(ctx: Context) -> list[Check]:
    if not ctx.real:
        return [Check("camera", "skip", "the simulator renders its own images")]
    if not ctx.facts.get("pyrealsense2"):
        return [Check("camera", "skip", "pyrealsense2 does not import")]
    serial = ctx.config.hal.realsense.serial
    try:
        devices = _bounded(ctx.probes.realsense_devices, DEVICE_QUERY_TIMEOUT_S, "RealSense device query")
    except TimeoutError as e:
        return [Check("camera", "fail", str(e), "a camera stuck in a bad state: replug it (or power-cycle the hub)")]
    if not devices:
        return [Check("camera", "fail", "librealsense sees no camera",
                      "plug the D415 into a USB 3 port; install librealsense's udev rules "
                      "(99-realsense-libusb.rules) and replug; lsusb -d 8086:0ad3 should list it")]
    listed = ", ".join(f"{d.get('name', '?')} {d.get('serial', '?')}" for d in devices)
    if serial:
        chosen = next((d for d in devices if d.get("serial") == serial), None)
        if chosen is None:
            return [Check("camera", "fail", f"serial {serial} is not among: {listed}",
                          "set hal.realsense.serial to the wrist camera's serial (rs-enumerate-devices -s)")]
    elif len(devices) > 1:
        return [Check("camera", "fail", f"{len(devices)} cameras and no serial configured: {listed}",
                      "set hal.realsense.serial to the wrist camera's")]
    else:
        chosen = devices[0]
    name = chosen.get("name", "?")
    lines = [Check("camera", "ok" if "D415" in name else "warn", f"{name}, serial {chosen.get('serial', '?')}",
                   "" if "D415" in name else "cvfd's noise model and depth settings are the D415's")]
    lines += _camera_usb(chosen) + _camera_firmware(chosen)
    return lines


def _camera_usb(dev: dict[str, str]) -> list[Check]:
    usb = dev.get("usb")
    if usb is None:
        return [Check("camera usb", "skip", "the camera does not report its USB type")]
    if usb.startswith("3"):
        return [Check("camera usb", "ok", f"USB {usb}")]
    return [Check("camera usb", "fail", f"USB {usb}: USB 2 cuts the D415's modes and frame rates",
                  "use a USB 3 port (blue) and a USB 3 cable, no hub")]


def _camera_firmware(dev: dict[str, str]) -> list[Check]:
    fw, recommended = dev.get("firmware"), dev.get("recommended_firmware")
    if fw is None:
        return [Check("camera firmware", "skip", "the camera does not report its firmware")]
    if recommended is None:
        return [Check("camera firmware", "ok", f"firmware {fw} (no recommendation from librealsense)")]
    if _version_tuple(fw) < _version_tuple(recommended):
        return [Check("camera firmware", "warn", f"firmware {fw}, librealsense recommends {recommended}",
                      "update it (realsense-viewer, or rs-fw-update with the image for this librealsense)")]
    return [Check("camera firmware", "ok", f"firmware {fw} (recommended {recommended})")]


# --- store and bus -------------------------------------------------------------------------------
def _writable(path: Path) -> tuple[bool, str]:
    """Whether ``path`` (a folder) is writable or could be created; in words."""
    if path.is_dir():
        return os.access(path, os.W_OK | os.X_OK), f"{path} exists"
    parent = next((p for p in path.parents if p.exists()), None)
    if parent is None or not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        return False, f"{path} does not exist and {parent} is not a writable folder"
    return True, f"{path} does not exist yet ({parent} is writable)"


def check_store(ctx: Context) -> list[Check]:
    if ctx.config is None:
        return []
    d = ctx.config.daemon
    lines = []
    for name, folder in (("store", Path(d.store_path).parent), ("data dir", Path(d.data_dir))):
        ok, found = _writable(folder)
        if not ok:
            lines.append(Check(name, "fail" if ctx.real else "warn", found + " (not writable by this user)",
                               "the service's StateDirectory=cvfd makes /var/lib/cvfd for user cvfd: run the doctor "
                               f"as the service would ({DOCS}, section 5) or fix the ownership"))
            continue
        existing = folder if folder.exists() else next(p for p in folder.parents if p.exists())
        free = shutil.disk_usage(existing).free
        status: Status = "ok" if free >= FREE_SPACE_MIN_BYTES else "warn"
        lines.append(Check(name, status, f"{found}, {free / 2**30:.1f} GiB free",
                           "" if status == "ok" else "captures fill the disk: free some space"))
    return lines


def check_zenoh(ctx: Context) -> list[Check]:
    if ctx.config is None:
        return []
    from cvfd.daemon.bus import zenoh_config

    bus = ctx.config.zenoh
    lines = []
    for key, short in ZENOH_FILES.items():
        value = getattr(bus, key)
        if value is None:
            continue
        path = Path(value)
        try:
            with path.open("rb") as f:
                f.read(1)
            lines.append(Check(f"zenoh {short}", "ok", f"zenoh.{key} {path} readable"))
        except OSError as e:
            lines.append(Check(f"zenoh {short}", "fail", f"zenoh.{key} {path}: {e.strerror or e}",
                               ZENOH_FILE_ADVICE[key]))
    if any(c.status == "fail" for c in lines):
        lines.append(Check("zenoh", "skip", "not built: a file above is missing"))
        return lines + [_router(ctx, endpoint, bus.mode == "client") for endpoint in bus.router_endpoints]
    try:
        zenoh_config(bus)
        summary = f"{bus.mode}, prefix {bus.prefix}, " + (
            "mutual TLS" if bus.tls_root_ca and bus.tls_cert else "TLS" if bus.tls_root_ca else "no TLS")
        if ctx.real and not bus.tls_root_ca:
            lines.append(Check("zenoh", "warn", summary, "production: a client of the farm router over mutual TLS "
                               "(config/zenoh/cvfd-production-bus.toml)"))
        else:
            lines.append(Check("zenoh", "ok", summary))
    except CvfdError as e:
        lines.append(Check("zenoh", "fail", str(e), "fix the [zenoh] section or the access-control file"))
    lines += [_router(ctx, endpoint, bus.mode == "client") for endpoint in bus.router_endpoints]
    return lines


#: The files of the [zenoh] section, and their short names in the report.
ZENOH_FILES = {"tls_root_ca": "ca", "tls_cert": "cert", "tls_key": "key", "access_control_file": "acl"}
_CERTIFICATES = "make and install it as in config/zenoh/README.md (certificates 0644, the key root:cvfd 0640)"
ZENOH_FILE_ADVICE = {"tls_root_ca": _CERTIFICATES, "tls_cert": _CERTIFICATES, "tls_key": _CERTIFICATES,
                     "access_control_file": "copy config/zenoh/access_control_ws0.json5 there "
                                            "(config/zenoh/README.md, the workstation)"}


def _router(ctx: Context, endpoint: str, needed: bool) -> Check:
    """A TCP connect to a ``tcp/HOST:PORT`` or ``tls/HOST:PORT`` endpoint."""
    name = "zenoh router"
    m = re.match(r"^(tcp|tls)/\[?([^\]]+?)\]?:(\d+)(#.*)?$", endpoint)
    if not m:
        return Check(name, "skip", f"{endpoint}: not a tcp/ or tls/ endpoint, not checked")
    host, port = m.group(2), int(m.group(3))
    seconds, error = _try_connect(ctx, host, port)
    if seconds is not None:
        return Check(name, "ok", f"{endpoint} accepts TCP in {seconds * 1e3:.2f} ms")
    return Check(name, "fail" if needed else "warn", f"{endpoint}: {error}",
                 "is the router (zenohd) running and this name resolvable from here? "
                 "a client-mode daemon cannot open its session without it" if needed else "")


#: The checks, in the order they are reported; the first loads the configuration.
CHECKS: tuple[Callable[[Context], list[Check]], ...] = (
    check_config, check_python, check_packages, check_libfranka, check_segmenter,
    check_kernel, check_rtprio, check_memlock, check_governor,
    check_robot_ports, check_robot_latency, check_robot_route, check_robot_version,
    check_camera, check_hand_eye, check_speed, check_store, check_zenoh,
)


def run_checks(config_path: str | Path | None = None, probes: Probes | None = None) -> tuple[Context, list[Check]]:
    """Every check, in order; an exception inside one becomes a ``fail`` line."""
    ctx = Context(config=None, config_path=Path(config_path) if config_path else None, probes=probes or Probes())
    checks: list[Check] = []
    for fn in CHECKS:
        name = fn.__name__.removeprefix("check_").replace("_", " ")
        try:
            checks += fn(ctx)
        except Exception as e:  # noqa: BLE001 - the doctor reports, it never crashes
            checks.append(Check(name, "fail", f"the check itself failed: {type(e).__name__}: {e}",
                                "report this to cvfd's maintainers with the line above"))
    return ctx, checks


def exit_status(checks: list[Check]) -> int:
    """0 when nothing fails, 1 otherwise."""
    return 1 if any(c.status == "fail" for c in checks) else 0


def report_json(ctx: Context, checks: list[Check]) -> dict:
    counts = {s: sum(c.status == s for c in checks) for s in STATUSES}
    return {"config": str(ctx.config_path) if ctx.config_path else None, "cell": ctx.cell,
            "checks": [dataclasses.asdict(c) for c in checks], "counts": counts, "ok": exit_status(checks) == 0}


def report_text(ctx: Context, checks: list[Check]) -> str:
    width = min(max((len(c.name) for c in checks), default=0), NAME_WIDTH)
    lines = []
    for c in checks:
        lines.append(f"{c.status:<5} {c.name:<{width}}  {c.found}")
        if c.advice:
            lines.append(f"{'':<5} {'':<{width}}  -> {c.advice}")
    counts = report_json(ctx, checks)["counts"]
    lines.append(", ".join(f"{counts[s]} {s}" for s in STATUSES) + f" ({ctx.cell or 'no'} cell)")
    return "\n".join(lines)


def main(config_path: str | Path | None = None, as_json: bool = False, probes: Probes | None = None) -> int:
    """Run the checks, print the report, return the exit status."""
    ctx, checks = run_checks(config_path, probes)
    if as_json:
        print(json.dumps(report_json(ctx, checks), indent=2))
    else:
        print(report_text(ctx, checks))
    return exit_status(checks)


def cmd_doctor(args) -> int:
    """``cvfd doctor [--config FILE] [--json]`` (also ``cvfd --config FILE doctor``)."""
    return main(args.config, args.json)
