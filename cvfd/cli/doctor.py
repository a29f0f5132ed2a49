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

The checks live by concern: :mod:`~cvfd.cli.doctor_host` (this machine: Python,
packages, real time), :mod:`~cvfd.cli.doctor_robot` (the robot link) and
:mod:`~cvfd.cli.doctor_cell` (configuration, camera, store, bus); :class:`Check`,
:class:`Probes` and :class:`Context` in :mod:`~cvfd.cli.doctor_probes`. This module
orders them, runs them and renders the report; it re-exports their public names.
"""

from __future__ import annotations

import dataclasses
import json
import resource  # noqa: F401 - cvfd.cli.doctor.resource, as before the split (the tests read its limits)
from pathlib import Path
from typing import Callable

from cvfd.cli.doctor_cell import (
    DEVICE_QUERY_TIMEOUT_S,
    FREE_SPACE_MIN_BYTES,
    ZENOH_FILE_ADVICE,
    ZENOH_FILES,
    check_camera,
    check_config,
    check_hand_eye,
    check_speed,
    check_store,
    check_zenoh,
)
from cvfd.cli.doctor_host import (
    DRIVERS,
    MEMLOCK_MIN_BYTES,
    PACKAGES,
    PANDA_PY_PYPI_LIBFRANKA,
    PYTHON_MIN,
    SERVER_VERSIONS,
    check_governor,
    check_kernel,
    check_libfranka,
    check_memlock,
    check_packages,
    check_python,
    check_rtprio,
    check_segmenter,
)
from cvfd.cli.doctor_probes import (
    CONNECT_TIMEOUT_S,
    DOCS,
    INSTALL_FRANKA,
    STATUSES,
    Check,
    Context,
    Probes,
    Status,
    describe_realsense,
    franka_handshake,
    query_realsense,
    tcp_connect,
)
from cvfd.cli.doctor_robot import (
    DESK_PORT,
    FCI_PORT,
    HAND_PORT,
    HANDSHAKE_TIMEOUT_S,
    LINK_SPEED_MIN_MBPS,
    RTT_GOOD_S,
    RTT_MAX_S,
    RTT_SAMPLES,
    check_robot_latency,
    check_robot_ports,
    check_robot_route,
    check_robot_version,
)

#: Width of the name column of the text report (longer names push their line).
NAME_WIDTH = 20


#: The checks, in the order they are reported; the first loads the configuration.
CHECKS: tuple[Callable[[Context], list[Check]], ...] = (
    check_config,
    check_python,
    check_packages,
    check_libfranka,
    check_segmenter,
    check_kernel,
    check_rtprio,
    check_memlock,
    check_governor,
    check_robot_ports,
    check_robot_latency,
    check_robot_route,
    check_robot_version,
    check_camera,
    check_hand_eye,
    check_speed,
    check_store,
    check_zenoh,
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
            checks.append(
                Check(
                    name,
                    "fail",
                    f"the check itself failed: {type(e).__name__}: {e}",
                    "report this to cvfd's maintainers with the line above",
                )
            )
    return ctx, checks


def exit_status(checks: list[Check]) -> int:
    """0 when nothing fails, 1 otherwise."""
    return 1 if any(c.status == "fail" for c in checks) else 0


def report_json(ctx: Context, checks: list[Check]) -> dict:
    counts = {s: sum(c.status == s for c in checks) for s in STATUSES}
    return {
        "config": str(ctx.config_path) if ctx.config_path else None,
        "cell": ctx.cell,
        "checks": [dataclasses.asdict(c) for c in checks],
        "counts": counts,
        "ok": exit_status(checks) == 0,
    }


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


#: The public names, as before the split (the check modules' re-exported).
__all__ = [
    "Status",
    "STATUSES",
    "CONNECT_TIMEOUT_S",
    "FCI_PORT",
    "HAND_PORT",
    "DESK_PORT",
    "RTT_SAMPLES",
    "RTT_GOOD_S",
    "RTT_MAX_S",
    "LINK_SPEED_MIN_MBPS",
    "HANDSHAKE_TIMEOUT_S",
    "DEVICE_QUERY_TIMEOUT_S",
    "SERVER_VERSIONS",
    "PANDA_PY_PYPI_LIBFRANKA",
    "MEMLOCK_MIN_BYTES",
    "FREE_SPACE_MIN_BYTES",
    "PYTHON_MIN",
    "NAME_WIDTH",
    "INSTALL_FRANKA",
    "DOCS",
    "Check",
    "tcp_connect",
    "describe_realsense",
    "query_realsense",
    "franka_handshake",
    "Probes",
    "Context",
    "check_config",
    "check_speed",
    "check_hand_eye",
    "check_python",
    "PACKAGES",
    "DRIVERS",
    "check_packages",
    "check_libfranka",
    "check_segmenter",
    "check_kernel",
    "check_rtprio",
    "check_memlock",
    "check_governor",
    "check_robot_ports",
    "check_robot_latency",
    "check_robot_route",
    "check_robot_version",
    "check_camera",
    "check_store",
    "check_zenoh",
    "ZENOH_FILES",
    "ZENOH_FILE_ADVICE",
    "CHECKS",
    "run_checks",
    "exit_status",
    "report_json",
    "report_text",
    "main",
    "cmd_doctor",
]
