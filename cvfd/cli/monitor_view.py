"""``cvfd monitor``'s text view: :func:`render` makes the rows of a
:class:`cvfd.watch.board.StatusBoard` a plain-text table."""

from __future__ import annotations

import math
import time
import unicodedata
from typing import Sequence

from cvfd.watch.board import _clean, Health, Row

# --- view -----------------------------------------------------------------------------
_COLOURS = {
    Health.OK: "\x1b[32m",
    Health.WAITING: "\x1b[36m",
    Health.SILENT: "\x1b[33m",
    Health.GONE: "\x1b[31m",
    Health.FAULT: "\x1b[1;31m",
    Health.ESTOP: "\x1b[1;41;37m",
    Health.ALERT: "\x1b[35m",
}
_RESET = "\x1b[0m"
CLEAR_SCREEN = "\x1b[H\x1b[2J"


def _char_width(ch: str) -> int:
    if unicodedata.combining(ch):
        return 0
    return 2 if unicodedata.east_asian_width(ch) in ("W", "F") else 1


def display_width(text: str) -> int:
    """Terminal columns ``text`` takes (wide East-Asian characters count two)."""
    return sum(_char_width(ch) for ch in text)


def _fit(text: str, width: int, pad: bool = True) -> str:
    """``text`` cut to ``width`` columns (ending in … when cut), padded with spaces."""
    if width <= 0:
        return ""
    if display_width(text) <= width:
        return text + " " * (width - display_width(text)) if pad else text
    out, used = [], 0
    for ch in text:
        w = _char_width(ch)
        if used + w > width - 1:
            break
        out.append(ch)
        used += w
    s = "".join(out) + "…"
    used += 1
    return s + " " * (width - used) if pad else s


def format_duration(seconds: float | None) -> str:
    """``42s``, ``5m03s``, ``2h05m``, ``3d04h``; ``?`` for None."""
    if seconds is None or not math.isfinite(seconds):
        return "?"
    s = int(max(seconds, 0.0))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    if s < 86400:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    return f"{s // 86400}d{s % 86400 // 3600:02d}h"


# (title, width); the workstation column is sized to the prefixes
_COLUMNS = (
    ("HEALTH", 7),
    ("WORKSTATION", 0),
    ("STATE", 14),
    ("PANEL", 8),
    ("JOB", 10),
    ("SLOT", 7),
    ("PROGRESS", 16),
    ("IN STATE", 8),
)
_WS_MIN, _WS_MAX = 11, 22
_INDENT = " " * 8


def render(
    rows: Sequence[Row],
    now: float,
    width: int = 100,
    *,
    color: bool = False,
    ignored: int = 0,
    source: str | None = None,
) -> str:
    """The rows as a plain-text table, every line at most ``width`` columns (long texts
    end in …). ``color``: ANSI colours on the health column (escape codes do not count
    towards the width). ``ignored``: unreadable payloads to mention; ``source``: what
    is watched (shown in the header). Ends without a newline."""
    width = max(int(width), 20)
    counts: dict[Health, int] = {}
    for r in rows:
        counts[r.health] = counts.get(r.health, 0) + 1
    summary = ", ".join(f"{n} {h.value}" for h in Health for n in [counts.get(h, 0)] if n)
    stamp = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(now))
    n = len(rows)
    header = f"cvfd monitor  {stamp}  {n} workstation{'s' if n != 1 else ''}"
    if summary:
        header += f": {summary}"
    lines = [_fit(header, width, pad=False)]
    second = [f"watching {_clean(source)}"] if source else []
    if ignored:
        second.append(f"{ignored} unreadable payload{'s' if ignored != 1 else ''} ignored")
    if second:
        lines.append(_fit("; ".join(second), width, pad=False))

    fixed = sum(w + 1 for t, w in _COLUMNS if w)
    ws_w = max([_WS_MIN] + [display_width(r.prefix) for r in rows])
    ws_w = max(min(ws_w, _WS_MAX, width - fixed), 8)
    widths = [w or ws_w for _, w in _COLUMNS]

    def line(cells: Sequence[str], health: Health | None = None) -> str:
        parts = [_fit(c, w) for c, w in zip(cells, widths)]
        text = _fit(" ".join(parts).rstrip(), width, pad=False)
        if color and health is not None and text.startswith(parts[0]):
            text = _COLOURS[health] + parts[0] + _RESET + text[len(parts[0]) :]
        return text

    lines.append(line([t for t, _ in _COLUMNS]))
    if not rows:
        lines.append("(no workstation seen yet)")
    for r in rows:
        lines.append(
            line(
                [
                    r.health.value,
                    r.prefix,
                    r.state,
                    r.panel,
                    r.job,
                    r.slot,
                    r.progress,
                    format_duration(r.time_in_state_s),
                ],
                r.health,
            )
        )
        notes = []
        if r.health is Health.GONE:
            notes.append(f"liveliness token dropped {format_duration(r.gone_for_s)} ago")
        if r.age_s is not None and r.health in (Health.SILENT, Health.GONE):
            notes.append(f"last status {format_duration(r.age_s)} ago")
        elif r.age_s is None and r.health is not Health.GONE:
            notes.append("no status received yet")
        if r.pause_pending:
            notes.append("pause pending")
        if notes:
            lines.append(_fit(_INDENT + "; ".join(notes), width, pad=False))
        if r.last_error:
            lines.append(_fit(f"{_INDENT}error: {r.last_error}", width, pad=False))
        for a in r.alerts:
            lines.append(_fit(f"{_INDENT}alert: {a}", width, pad=False))
    return "\n".join(lines)
