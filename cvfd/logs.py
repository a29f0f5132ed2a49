"""The daemon's logging: journald's format under systemd, timestamped lines otherwise.

Under systemd the service's stderr is a stream to journald, and systemd says so with
``$JOURNAL_STREAM`` (``<device>:<inode>`` of that stream, systemd.exec(5)). A program
must compare it with its own stderr (``fstat``): the variable is inherited by children
whose stderr may go elsewhere. When it matches, every line is written as::

    <6>cvfd.daemon: message

``<N>`` is the syslog priority that journald reads off the start of each line
(sd-daemon(3): 2 crit, 3 err, 4 warning, 6 info, 7 debug); journald adds the time,
the unit and the PID itself. journald stores every line as its own entry, so a
multi-line record (a traceback) gets the prefix on every line, its continuation lines
indented: each keeps the record's priority (``journalctl -p err`` shows the whole
traceback). Otherwise (a terminal, a file, a test) lines are::

    2026-12-12 21:30:00.123 INFO cvfd.daemon: message
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from typing import IO, Callable, Mapping

JOURNAL = "journal"
PLAIN = "plain"

#: Libraries that log a lot at INFO/DEBUG; kept at WARNING whatever the daemon's level.
#: "zenoh": the zenoh package's Python logger and, where the Rust log bridge is enabled,
#: its targets ("zenoh.net.runtime", ... children of "zenoh"); "transitions": one INFO
#: line per state-machine callback.
NOISY_LOGGERS = ("zenoh", "zenoh_ext", "transitions", "matplotlib", "PIL", "trimesh", "urllib3")

PLAIN_FORMAT = "%(asctime)s.%(msecs)03d %(levelname)s %(name)s: %(message)s"
PLAIN_DATEFMT = "%Y-%m-%d %H:%M:%S"
CONTINUATION_INDENT = "  "


def syslog_priority(levelno: int) -> int:
    """The sd-daemon(3) priority of a :mod:`logging` level (levels in between round down
    to the nearest standard one: 25 is info, 45 is err)."""
    if levelno >= logging.CRITICAL:
        return 2
    if levelno >= logging.ERROR:
        return 3
    if levelno >= logging.WARNING:
        return 4
    if levelno >= logging.INFO:
        return 6
    return 7


class JournalFormatter(logging.Formatter):
    """``<N>logger: message``, the prefix on every line, continuation lines indented."""

    def __init__(self) -> None:
        super().__init__("%(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record).rstrip("\n")  # the message plus any traceback / stack
        prefix = f"<{syslog_priority(record.levelno)}>"
        lines = text.split("\n")
        return "\n".join([prefix + lines[0]] + [prefix + CONTINUATION_INDENT + line for line in lines[1:]])


class _CvfdHandler(logging.StreamHandler):
    """The handler :func:`setup_logging` installs (recognised and replaced on a second call)."""


def journal_stream_matches(stream: IO, environ: Mapping[str, str]) -> bool:
    """True when ``environ["JOURNAL_STREAM"]`` names ``stream``'s file (same device and
    inode): systemd connected it to journald."""
    value = environ.get("JOURNAL_STREAM", "")
    dev, sep, ino = value.partition(":")
    if not sep:
        return False
    try:
        st = os.fstat(stream.fileno())
        return st.st_dev == int(dev) and st.st_ino == int(ino)
    except (AttributeError, OSError, ValueError):  # no fileno (StringIO), closed, junk
        return False


def setup_logging(level: str | int = "INFO", stream: IO | None = None, environ: Mapping[str, str] | None = None) -> str:
    """Send the root logger's records at ``level`` and above to ``stream`` (default
    stderr), in journald's format when systemd connected ``stream`` to the journal, else
    plain timestamped lines. Returns the format chosen, ``"journal"`` or ``"plain"``.

    Idempotent: a second call replaces the handler the first installed (other handlers,
    e.g. pytest's, are left alone). :data:`NOISY_LOGGERS` are held at WARNING unless
    ``level`` is stricter."""
    stream = sys.stderr if stream is None else stream
    environ = os.environ if environ is None else environ
    if isinstance(level, str):
        name = level.strip().upper()
        levelno = logging.getLevelName(name)
        if not isinstance(levelno, int):
            raise ValueError(f"log level: expected one of DEBUG, INFO, WARNING, ERROR, CRITICAL, got {level!r}")
    else:
        levelno = int(level)

    chosen = JOURNAL if journal_stream_matches(stream, environ) else PLAIN
    handler = _CvfdHandler(stream)
    if chosen == JOURNAL:
        handler.setFormatter(JournalFormatter())
    else:
        handler.setFormatter(logging.Formatter(PLAIN_FORMAT, PLAIN_DATEFMT))

    root = logging.getLogger()
    for old in [h for h in root.handlers if isinstance(h, _CvfdHandler)]:
        root.removeHandler(old)
        old.close()  # flushes; a StreamHandler never closes its stream
    root.addHandler(handler)
    root.setLevel(levelno)
    for name in NOISY_LOGGERS:
        logging.getLogger(name).setLevel(max(levelno, logging.WARNING))
    return chosen


class RateLimitedLog:
    """At most ``burst`` records per ``interval_s`` in full, then only a count.

    For what strangers can cause (refused requests): a flood must not fill the disk or
    drown a real fault in journald. Within each interval the first ``burst`` calls are
    logged as given; the rest are counted by ``kind`` and reported in one line when the
    interval is over (at the next call, or at :meth:`flush_due`, which a periodic thread
    calls so that the count of the last burst is not held back). Thread-safe."""

    def __init__(
        self,
        logger: logging.Logger,
        burst: int = 10,
        interval_s: float = 60.0,
        clock: Callable[[], float] | None = None,
    ):
        if isinstance(burst, bool) or not isinstance(burst, int) or burst < 0:
            raise ValueError(f"burst: expected a whole number >= 0, got {burst!r}")
        if not interval_s > 0:
            raise ValueError(f"interval_s: expected seconds > 0, got {interval_s!r}")
        self._log = logger
        self.burst = burst
        self.interval_s = float(interval_s)
        self._clock = clock or time.monotonic
        self._lock = threading.Lock()
        self._start = self._clock()
        self._logged = 0
        self._suppressed: dict[str, int] = {}

    def log(self, level: int, kind: str, msg: str, *args: object, exc_info: bool | BaseException | None = None) -> None:
        """Log ``msg % args`` at ``level``, or count it under ``kind`` if over the burst."""
        with self._lock:
            summary = self._roll()
            full = self._logged < self.burst
            if full:
                self._logged += 1
            else:
                self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
        if summary:
            self._log.warning(summary)
        if full:
            self._log.log(level, msg, *args, exc_info=exc_info)

    def flush_due(self) -> None:
        """Report the counts of an interval that is over (call it periodically)."""
        with self._lock:
            summary = self._roll()
        if summary:
            self._log.warning(summary)

    def _roll(self) -> str | None:
        now = self._clock()
        if now - self._start < self.interval_s:
            return None
        n, counts = sum(self._suppressed.values()), self._suppressed
        elapsed = now - self._start
        self._start, self._logged, self._suppressed = now, 0, {}
        if not n:
            return None
        by_kind = ", ".join(f"{k} {v}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1])[:8])
        return (
            f"{n} more like these not logged in the last {elapsed:.0f} s ({by_kind}); "
            f"at most {self.burst} logged per {self.interval_s:g} s"
        )
