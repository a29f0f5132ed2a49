"""``cvfd doctor``'s checks of this machine: Python, the packages (with the libfranka
that panda_py bundles and the segmenter's), and real time (kernel, rtprio, memlock, CPU
governor)."""

from __future__ import annotations

import os
import re
import resource
import sys
from pathlib import Path

from cvfd.cli.doctor_probes import DOCS, INSTALL_FRANKA, Check, Context, Status, _version_tuple

#: Per libfranka release for the Panda (FER): the robot and gripper server versions it
#: speaks and the robot system version it needs (Franka's compatibility matrix); 0.10
#: and later are for the FR3.
SERVER_VERSIONS: dict[tuple[int, ...], tuple[int, int, str]] = {
    (0, 7): (3, 3, "3.0.0"),
    (0, 8): (4, 3, "4.0.0"),
    (0, 9): (5, 3, "4.2.1"),
}
#: panda-python's PyPI wheels bundle this libfranka; the file name says which.
PANDA_PY_PYPI_LIBFRANKA = "0.9.2"
_BUNDLED_LIBFRANKA = re.compile(r"libfranka[^/]*\.so\.(\d+\.\d+\.\d+)$")
#: Franka's real-time group limits: memlock 102400 KiB.
MEMLOCK_MIN_BYTES = 102400 * 1024
PYTHON_MIN = (3, 11)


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
        return Check(
            name,
            status,
            f"{dist} does not import ({type(e).__name__}: {e})",
            pip if status != "skip" else "not needed for the simulator",
        )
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
        return [
            Check(
                "libfranka",
                "skip",
                f"driver {ctx.config.hal.franka.driver}: the doctor reads libfranka's version through panda_py only",
            )
        ]
    if not ctx.facts.get("panda_py"):
        return [Check("libfranka", "skip", "panda_py is not installed")]
    version, source = _libfranka_version(ctx)
    ctx.facts["libfranka"] = version
    expected = SERVER_VERSIONS.get(_version_tuple(version)[:2])
    if expected is None:
        return [
            Check(
                "libfranka",
                ctx.needed("warn"),
                f"libfranka {version} ({source}): not a Panda (FER) release",
                "the Panda needs libfranka 0.9.x (panda-python from PyPI); 0.10 and later are for the FR3",
            )
        ]
    ctx.facts["server_versions"] = expected
    return [
        Check(
            "libfranka",
            "ok",
            f"libfranka {version} ({source}): speaks robot server version {expected[0]}, "
            f"gripper {expected[1]} (Panda system version >= {expected[2]})",
        )
    ]


def check_segmenter(ctx: Context) -> list[Check]:
    if ctx.config is None or ctx.config.perception.segmenter != "sam":
        return []
    path = Path(ctx.config.perception.sam_checkpoint)
    lines = []
    if not (path.is_file() and os.access(path, os.R_OK)):
        lines.append(
            Check(
                "sam checkpoint",
                "fail",
                f"{path} is not a readable file",
                "copy the Segment Anything checkpoint there (weights are never downloaded)",
            )
        )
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
        return [
            Check(
                "kernel",
                status,
                found + ": PREEMPT_RT, but no /sys/kernel/realtime = 1, which is what "
                "libfranka checks" + (" (hal.franka.realtime = true: it refuses to move)" if status == "fail" else ""),
                "a kernel with the RT patch's /sys/kernel/realtime (Debian's linux-image-rt-amd64, Ubuntu "
                "Pro's realtime-kernel)"
                if ctx.real
                else "",
            )
        ]
    if not ctx.real:
        return [Check("kernel", "skip", found + ": not PREEMPT_RT", "the simulator does not need one")]
    if _enforces_realtime(ctx):
        return [
            Check(
                "kernel",
                "fail",
                found + ": not PREEMPT_RT, and hal.franka.realtime = true refuses to move without it",
                f"install a PREEMPT_RT kernel ({DOCS}, section 2)",
            )
        ]
    return [
        Check(
            "kernel",
            "warn",
            found + ": not PREEMPT_RT (hal.franka.realtime = false: the arm moves, but "
            "latency spikes abort motions with communication_constraints_violation)",
            f"install a PREEMPT_RT kernel ({DOCS}, section 2)",
        )
    ]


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
        return [
            Check(
                "rtprio",
                "ok",
                found + "; root may set any priority",
                "the service runs as cvfd with LimitRTPRIO=99 (systemd/cvfd.service)" if ctx.real else "",
            )
        ]
    if soft == resource.RLIM_INFINITY or soft >= wanted:
        return [Check("rtprio", "ok", found)]
    member = "realtime" in groups
    advice = (
        "the group realtime has no rtprio limit: add '@realtime - rtprio 99' to "
        "/etc/security/limits.d/99-realtime.conf, log in again"
        if member
        else "for shell runs: sudo usermod -aG realtime $USER with '@realtime - rtprio 99' in "
        "/etc/security/limits.d/99-realtime.conf, log in again; the service has LimitRTPRIO=99"
    )
    # A shell run with hal.franka.realtime = true is refused; the service gets the limit from its unit.
    status = "fail" if _enforces_realtime(ctx) else ctx.needed("warn")
    return [
        Check("rtprio", status, found + f": libfranka wants SCHED_FIFO priority {wanted}", advice if ctx.real else "")
    ]


def check_memlock(ctx: Context) -> list[Check]:
    soft, _ = ctx.probes.getrlimit(resource.RLIMIT_MEMLOCK)
    found = f"memlock limit {_limit_text(soft)} bytes (ulimit -l is in KiB)"
    if ctx.probes.euid() == 0 or soft == resource.RLIM_INFINITY or soft >= MEMLOCK_MIN_BYTES:
        return [Check("memlock", "ok", found)]
    return [
        Check(
            "memlock",
            ctx.needed("warn"),
            found + f": below Franka's {MEMLOCK_MIN_BYTES // 1024} KiB",
            "'@realtime - memlock unlimited' in /etc/security/limits.d/99-realtime.conf "
            "(the service has LimitMEMLOCK=infinity)"
            if ctx.real
            else "",
        )
    ]


def check_governor(ctx: Context) -> list[Check]:
    cpus = ctx.probes.path("/sys/devices/system/cpu")
    files = sorted(cpus.glob("cpu[0-9]*/cpufreq/scaling_governor"), key=lambda p: int(p.parent.parent.name[3:]))
    if not files:
        return [
            Check(
                "cpu governor",
                "skip",
                "no cpufreq in /sys (a VM or container: the host sets the clock)",
                "on the cell's own PC this must be 'performance'" if ctx.real else "",
            )
        ]
    governors = {p.parent.parent.name: p.read_text().strip() for p in files}
    other = {cpu: g for cpu, g in governors.items() if g != "performance"}
    if not other:
        return [Check("cpu governor", "ok", f"performance on all {len(governors)} cores")]
    found = (
        f"{len(other)} of {len(governors)} cores not 'performance': "
        + ", ".join(f"{cpu} {g}" for cpu, g in list(other.items())[:8])
        + (" ..." if len(other) > 8 else "")
    )
    return [
        Check(
            "cpu governor",
            ctx.needed("warn"),
            found,
            "frequency changes show up as missed control cycles: sudo cpupower frequency-set -g performance"
            if ctx.real
            else "",
        )
    ]
