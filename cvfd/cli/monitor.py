"""``cvfd monitor``: a live terminal view of one or many workstations, read from Zenoh.

This is what the remote farmer sees in a terminal (``cvfd web`` is the same in a
browser). The pieces live below the command line: :class:`~cvfd.watch.session.MonitorConfig`
(which workstations, where to connect), :class:`~cvfd.watch.session.Monitor` (the Zenoh
session), :class:`~cvfd.watch.board.StatusBoard` (the pure model and the health of a row),
:func:`~cvfd.cli.monitor_view.render` (rows to a plain-text table). This module is the
command: :func:`run_monitor`, :func:`add_arguments`, :func:`main`; it re-exports the
pieces' public names.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from typing import Any, Callable, TextIO

from cvfd.cli.monitor_view import CLEAR_SCREEN, display_width, format_duration, render
from cvfd.errors import ConfigError
from cvfd.watch.board import MAX_TEXT, Health, Row, StatusBoard, _seconds
from cvfd.watch.session import ALIVE, DEFAULT_ENDPOINT, DEFAULT_KEY, STATUS, Monitor, MonitorConfig


# --- command line -----------------------------------------------------------------------
def _isatty(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except Exception:  # noqa: BLE001
        return False


def run_monitor(
    config: MonitorConfig,
    once: bool = False,
    interval_s: float = 1.0,
    out: TextIO | None = None,
    max_iterations: int | None = None,
    *,
    color: bool | None = None,
    width: int | None = None,
    err: TextIO | None = None,
    monitor_factory: Callable[[MonitorConfig], Monitor] = Monitor,
) -> int:
    """Show the workstations of ``config`` on ``out`` (default stdout).

    ``once``: gather for ``min(1.0, stale_after_s)`` seconds, print one table, return 0,
    or 1 when no workstation was seen at all (a line on ``err``, default stderr, says
    which key expressions and endpoints were tried). Otherwise redraw every
    ``interval_s`` seconds (clearing the screen when ``out`` is a terminal, else printing
    a separator line) until Ctrl-C (returns 0) or ``max_iterations`` tables.
    ``color``: ANSI colours; None = only when ``out`` is a terminal. ``width``: columns;
    None = the terminal's width (100 when not a terminal)."""
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    interval_s = _seconds("interval", interval_s, 0.05, 3600)
    if max_iterations is not None and (
        isinstance(max_iterations, bool) or not isinstance(max_iterations, int) or max_iterations < 1
    ):
        raise ConfigError(f"monitor max_iterations: expected a positive integer, got {max_iterations!r}")
    tty = _isatty(out)
    color = tty if color is None else bool(color)
    if width is None:
        width = shutil.get_terminal_size((100, 24)).columns if tty else 100
    source = config.describe()
    monitor = None
    try:
        monitor = monitor_factory(config)
        board = monitor.board

        def draw() -> str:
            return render(
                board.rows(time.time()), time.time(), width, color=color, ignored=board.ignored, source=source
            )

        if once:
            gather = min(1.0, config.stale_after_s)
            time.sleep(gather)
            out.write(draw() + "\n")
            out.flush()
            if len(board) == 0:
                err.write(
                    f"cvfd monitor: no workstation seen on {', '.join(config.keys)} (no status, no "
                    f"liveliness token) via {', '.join(config.endpoints)} within {gather:.1f} s; "
                    f"is a daemon running, and does --connect name its zenoh listen endpoint "
                    f"(or the router)?\n"
                )
                err.flush()
                return 1
            return 0
        time.sleep(min(0.5, interval_s, config.stale_after_s))
        i = 0
        while max_iterations is None or i < max_iterations:
            if i:
                time.sleep(interval_s)
            text = draw()
            out.write((CLEAR_SCREEN if tty else ("-" * min(width, 100) + "\n" if i else "")) + text + "\n")
            out.flush()
            i += 1
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        if monitor is not None:
            monitor.close()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``cvfd monitor`` options to ``parser``."""
    parser.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        default=None,
        help=f"zenoh endpoint of a daemon or router, repeatable (default: {DEFAULT_ENDPOINT})",
    )
    parser.add_argument(
        "--key",
        metavar="PREFIX_OR_PATTERN",
        action="append",
        default=None,
        help=f"workstation prefix (cvf/site0/ws0) or pattern (cvf/site0/*), repeatable "
        f"(default: {DEFAULT_KEY}, every workstation)",
    )
    parser.add_argument("--once", action="store_true", help="print one table and exit (1: none seen)")
    parser.add_argument("--interval", metavar="S", type=float, default=1.0, help="seconds between redraws (default: 1)")
    parser.add_argument(
        "--stale-after",
        metavar="S",
        type=float,
        default=5.0,
        help="show a workstation SILENT after this many seconds without status (default: 5)",
    )
    parser.add_argument(
        "--color",
        choices=("auto", "always", "never"),
        default="auto",
        help="ANSI colours (default: auto, only on a terminal)",
    )
    parser.add_argument("--tls-root-ca", metavar="FILE", help="CA certificate of the farm (tls/ endpoints)")
    parser.add_argument("--tls-cert", metavar="FILE", help="this watcher's certificate (mutual TLS, e.g. CN farmer)")
    parser.add_argument("--tls-key", metavar="FILE", help="its private key")


def config_from_args(args: argparse.Namespace) -> MonitorConfig:
    """The :class:`MonitorConfig` the parsed options ask for."""
    keys = getattr(args, "key", None) or [DEFAULT_KEY]
    return MonitorConfig(
        key_expr=list(keys),
        connect=list(getattr(args, "connect", None) or [DEFAULT_ENDPOINT]),
        stale_after_s=getattr(args, "stale_after", 5.0),
        tls_root_ca=getattr(args, "tls_root_ca", None),
        tls_cert=getattr(args, "tls_cert", None),
        tls_key=getattr(args, "tls_key", None),
    )


def main(args: argparse.Namespace, out: TextIO | None = None) -> int:
    """``cvfd monitor``: raises :class:`ConfigError` for bad options and
    :class:`cvfd.bus.transport.BusError` when zenoh cannot be opened."""
    config = config_from_args(args)
    color = {"always": True, "never": False}.get(getattr(args, "color", "auto"))
    return run_monitor(
        config, once=bool(getattr(args, "once", False)), interval_s=getattr(args, "interval", 1.0), out=out, color=color
    )


#: The public names, as before the split (the view's re-exported).
__all__ = [
    "DEFAULT_KEY",
    "DEFAULT_ENDPOINT",
    "STATUS",
    "ALIVE",
    "MAX_TEXT",
    "MonitorConfig",
    "Health",
    "Row",
    "StatusBoard",
    "CLEAR_SCREEN",
    "display_width",
    "format_duration",
    "render",
    "Monitor",
    "run_monitor",
    "add_arguments",
    "config_from_args",
    "main",
]
