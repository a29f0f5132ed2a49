"""The workstations' status model, pure (no Zenoh inside): :class:`StatusBoard` keeps
the latest status of every workstation (fed by :class:`cvfd.watch.session.Monitor`) and
gives :class:`Row` objects, for the terminal view (``cvfd monitor``) and the web
dashboard (``cvfd web``) alike.

Health of a row, first match wins:

| health | when |
| --- | --- |
| ``GONE`` | the liveliness token was dropped (and no status came since) |
| ``WAITING`` | seen (token) but no status yet, for less than ``stale_after_s`` |
| ``SILENT`` | no status for more than ``stale_after_s`` |
| ``ESTOP`` | state ``estopped`` |
| ``FAULT`` | state ``fault`` |
| ``ALERT`` | the status lists alerts |
| ``OK`` | otherwise |
"""

from __future__ import annotations

import enum
import json
import math
import threading
from dataclasses import dataclass
from typing import Any

from cvfd.errors import ConfigError

#: Longest text kept from a status field (before it is fitted into a column).
MAX_TEXT = 200


def _seconds(name: str, value: Any, lo: float, hi: float) -> float:
    """``value`` as seconds in ``[lo, hi]``, else ConfigError (also the command's options)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo <= value <= hi:
        raise ConfigError(f"monitor {name}: expected seconds in [{lo}, {hi}], got {value!r}")
    return float(value)


# --- model ----------------------------------------------------------------------------
class Health(str, enum.Enum):
    OK = "OK"
    WAITING = "WAITING"
    SILENT = "SILENT"
    GONE = "GONE"
    FAULT = "FAULT"
    ESTOP = "ESTOP"
    ALERT = "ALERT"

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class Row:
    """One workstation as shown (output of :meth:`StatusBoard.rows`). Text fields are
    display-ready: ``?`` for a missing or malformed field, ``-`` for an explicit null."""

    prefix: str
    health: Health
    state: str
    panel: str
    job: str
    slot: str
    #: e.g. ``"3/19 (1 skipped)"``
    progress: str
    #: seconds in the current state (daemon clock, advanced by the age), None if unknown
    time_in_state_s: float | None
    last_error: str | None
    alerts: tuple[str, ...]
    pause_pending: bool
    #: seconds since the last status arrived, None if none came yet
    age_s: float | None
    #: True: token present, False: token dropped, None: never seen a token
    alive: bool | None
    #: seconds since the token was dropped (only while ``alive`` is False)
    gone_for_s: float | None = None


def _clean(value: Any, limit: int = MAX_TEXT) -> str:
    """Text safe for a terminal: no control characters (no escape sequences), bounded."""
    s = value if isinstance(value, str) else str(value)
    s = s[:limit]
    return "".join(ch if ch.isprintable() else (" " if ch.isspace() else "?") for ch in s)


def _text(status: dict, key: str) -> str:
    if key not in status:
        return "?"
    v = status[key]
    if v is None:
        return "-"
    if isinstance(v, str) and v:
        return _clean(v)
    return "?"


def _int(v: Any) -> int | None:
    return v if isinstance(v, int) and not isinstance(v, bool) else None


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _slot(status: dict) -> str:
    if "slot" not in status:
        return "?"
    v = status["slot"]
    if v is None:
        return "-"
    if isinstance(v, (list, tuple)) and len(v) == 2 and all(_int(x) is not None for x in v):
        return f"{v[0]},{v[1]}"
    return "?"


def _progress(status: dict) -> str:
    if "progress" not in status:
        return "?"
    p = status["progress"]
    if p is None:
        return "-"
    if not isinstance(p, dict):
        return "?"
    done, total, skipped = _int(p.get("done")), _int(p.get("total")), _int(p.get("skipped"))
    if done is None or total is None:
        return "?"
    text = f"{done}/{total}"
    if skipped:
        text += f" ({skipped} skipped)"
    return text


def _last_error(status: dict) -> str | None:
    v = status.get("last_error")
    if v is None or v == "":
        return None
    return _clean(v) if isinstance(v, str) else "?"


def _alerts(status: dict) -> tuple[str, ...]:
    v = status.get("alerts")
    if v is None:
        return ()
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, (list, tuple)):
        return ("? (alerts field is not a list)",)
    return tuple(_clean(a) for a in v[:20] if a not in (None, ""))


def _time_in_state(status: dict, received_at: float, now: float) -> float | None:
    since = _num(status.get("since"))
    if since is None:
        return None
    sent = _num(status.get("time"))
    # the daemon's own clock for the part up to publishing (no clock skew), ours after
    t = (sent - since) + (now - received_at) if sent is not None else now - since
    return max(t, 0.0)


@dataclass
class _Entry:
    first_seen: float
    status: dict | None = None
    received_at: float | None = None
    alive: bool | None = None
    alive_changed_at: float | None = None


class StatusBoard:
    """The latest known status of every workstation seen. Thread-safe; the methods may be
    called from zenoh's callback threads while another thread reads :meth:`rows`.

    All times are Unix seconds from the caller (``received_at``, ``at``, ``now``) so
    that tests drive the clock."""

    def __init__(self, stale_after_s: float = 5.0):
        self.stale_after_s = _seconds("stale_after_s", stale_after_s, 0.01, 86400)
        self._lock = threading.Lock()
        self._entries: dict[str, _Entry] = {}
        self._ignored = 0

    @property
    def ignored(self) -> int:
        """How many payloads were not a JSON object (or came without a usable key)."""
        with self._lock:
            return self._ignored

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    def prefixes(self) -> list[str]:
        with self._lock:
            return sorted(self._entries)

    def _entry(self, prefix: str, at: float) -> _Entry:
        e = self._entries.get(prefix)
        if e is None:
            e = self._entries[prefix] = _Entry(first_seen=at)
        return e

    def count_ignored(self) -> None:
        with self._lock:
            self._ignored += 1

    def update(self, prefix: str, status: Any, received_at: float, *, requested_at: float | None = None) -> bool:
        """Record ``status`` (a dict) for workstation ``prefix``, received at
        ``received_at``. Anything but a dict is counted in :attr:`ignored` and ignored.
        ``requested_at``: for an answer to a get sent at that time; it is dropped when a
        status arrived since (a get answer must not replace a newer publication).
        Returns whether the status was recorded."""
        if not isinstance(prefix, str) or not prefix or not isinstance(status, dict) or _num(received_at) is None:
            self.count_ignored()
            return False
        with self._lock:
            e = self._entry(prefix, received_at)
            if requested_at is not None and e.received_at is not None and e.received_at >= requested_at:
                return False
            e.status = status
            e.received_at = received_at
            return True

    def update_payload(
        self, prefix: str, payload: bytes, received_at: float, *, requested_at: float | None = None
    ) -> bool:
        """:meth:`update` from raw bytes; bytes that are not UTF-8 JSON are counted and ignored."""
        try:
            status = json.loads(bytes(payload))
        except (ValueError, UnicodeDecodeError, TypeError, RecursionError):
            self.count_ignored()
            return False
        return self.update(prefix, status, received_at, requested_at=requested_at)

    def set_alive(self, prefix: str, alive: bool, at: float) -> None:
        """The liveliness token of ``prefix`` appeared (True) or was dropped (False) at ``at``."""
        if not isinstance(prefix, str) or not prefix or _num(at) is None:
            self.count_ignored()
            return
        with self._lock:
            e = self._entry(prefix, at)
            e.alive = bool(alive)
            e.alive_changed_at = at

    def status(self, prefix: str) -> dict | None:
        """The latest status of ``prefix`` as received (a copy), or None."""
        with self._lock:
            e = self._entries.get(prefix)
            return None if e is None or e.status is None else dict(e.status)

    def forget(self, prefix: str) -> None:
        with self._lock:
            self._entries.pop(prefix, None)

    def rows(self, now: float) -> list[Row]:
        """One :class:`Row` per workstation seen, sorted by prefix, as of ``now``."""
        with self._lock:
            items = sorted((p, _Entry(**vars(e))) for p, e in self._entries.items())
        return [self._row(p, e, now) for p, e in items]

    def _row(self, prefix: str, e: _Entry, now: float) -> Row:
        st = e.status if e.status is not None else {}
        has = e.status is not None
        age = None if e.received_at is None else max(now - e.received_at, 0.0)
        state = _text(st, "state") if has else "?"
        gone = e.alive is False and (
            e.received_at is None or e.alive_changed_at is None or e.received_at <= e.alive_changed_at
        )
        alerts = _alerts(st)
        if gone:
            health = Health.GONE
        elif not has:
            health = Health.SILENT if now - e.first_seen > self.stale_after_s else Health.WAITING
        elif age is not None and age > self.stale_after_s:
            health = Health.SILENT
        elif state == "estopped":
            health = Health.ESTOP
        elif state == "fault":
            health = Health.FAULT
        elif alerts:
            health = Health.ALERT
        else:
            health = Health.OK
        return Row(
            prefix=_clean(prefix),
            health=health,
            state=state,
            panel=_text(st, "panel") if has else "?",
            job=_text(st, "job") if has else "?",
            slot=_slot(st) if has else "?",
            progress=_progress(st) if has else "?",
            time_in_state_s=_time_in_state(st, e.received_at, now) if has and e.received_at is not None else None,
            last_error=_last_error(st),
            alerts=alerts,
            pause_pending=st.get("pause_pending") is True,
            age_s=age,
            alive=e.alive,
            gone_for_s=(
                max(now - e.alive_changed_at, 0.0) if e.alive is False and e.alive_changed_at is not None else None
            ),
        )
