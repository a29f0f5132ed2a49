"""What ``cvfd doctor``'s checks share: :class:`Check` (one line of the report), the
:class:`Probes` (everything the checks look at, bounded in time) and the
:class:`Context` (the configuration, the probes, what earlier checks learnt).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import json
import os
import re
import resource
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

from cvfd.hal.franka import PANDA_PY_INSTALL

Status = Literal["ok", "warn", "fail", "skip"]
STATUSES: tuple[str, ...] = ("ok", "warn", "fail", "skip")

#: Bound of one TCP connect (s): the robot is one cable away, a live port answers in
#: well under a millisecond.
CONNECT_TIMEOUT_S = 0.5
#: Advice several checks give: how to install the Panda's driver, the real cell's guide.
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

    fields = {
        "name": rs.camera_info.name,
        "serial": rs.camera_info.serial_number,
        "usb": rs.camera_info.usb_type_descriptor,
        "firmware": rs.camera_info.firmware_version,
        "recommended_firmware": rs.camera_info.recommended_firmware_version,
    }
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
        run = subprocess.run(
            [sys.executable, "-c", _HANDSHAKE, robot_ip], capture_output=True, text=True, timeout=timeout_s
        )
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


# --- shared by the checks ------------------------------------------------------------
def _try_connect(ctx: Context, host: str, port: int) -> tuple[float | None, str]:
    try:
        return ctx.probes.connect(host, port, ctx.probes.timeout_s), ""
    except (OSError, TimeoutError) as e:
        return None, type(e).__name__ if not str(e) else f"{type(e).__name__}: {e}"


def _version_tuple(text: str) -> tuple[int, ...]:
    return tuple(int(p) for p in re.findall(r"\d+", text))
