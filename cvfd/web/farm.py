"""What the dashboard knows of the farm, pure (no Zenoh, no web inside).

:class:`FarmView` gathers, per workstation prefix, what :class:`~cvfd.watch.session.Monitor`
and the workstation's read-only commands bring: the status (on the shared
:class:`~cvfd.watch.board.StatusBoard`), the events, the panel's slot registry, the task
history and the demonstrations. :meth:`FarmView.snapshot` makes one JSON-ready dict of
it all for the page; :meth:`FarmView.wants` says which commands are due again (the
registry after a slot changed, the history after a task, ...), so that the Zenoh side
(:mod:`cvfd.web.hub`) knows what to ask.

Slot states as shown (:data:`SLOT_SHOWN`): the registry's ``empty``, ``planted``,
``harvested``, ``needs_attention``, ``unknown``, and ``skipped`` for the slots the last
job on the panel skipped (``panel_done``'s ``skipped``) that are still in the state they
were. Times are Unix seconds; durations seconds.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from cvfd.watch.board import Row, StatusBoard

#: Events kept per workstation (the page lists the newest).
EVENTS_KEPT = 100
#: Tasks of the history the page lists, and asked for per refresh.
HISTORY_SHOWN = 20
HISTORY_ASKED = 100
#: Slot states the panel picture colours.
SLOT_SHOWN = ("empty", "planted", "harvested", "needs_attention", "unknown", "skipped")
#: Events after which a workstation's registry / history / demonstrations are asked again.
_REFRESH = {
    "task_result": ("registry", "tasks"),
    "slot_needs_attention": ("registry",),
    "slot_cleared": ("registry", "tasks"),
    "panel_done": ("registry", "tasks"),
    "panel_registered": ("registry",),
    "task_interrupted": ("registry", "tasks"),
    "demonstration_saved": ("demonstrations",),
    "demonstration_activated": ("demonstrations",),
}


def _slot_key(slot: Any) -> str | None:
    """``[1, 2]`` -> ``"1,2"``; None for anything that is not two integers."""
    if isinstance(slot, (list, tuple)) and len(slot) == 2 and all(isinstance(v, int) for v in slot):
        return f"{slot[0]},{slot[1]}"
    return None


def event_summary(event: dict) -> str:
    """One line a farmer can read for an event."""
    kind = str(event.get("event", "event"))
    slot = _slot_key(event.get("slot"))
    where = (
        f" {event.get('panel_id')} slot {slot}" if slot else (f" {event['panel_id']}" if "panel_id" in event else "")
    )
    if kind == "task_result":
        seen = "succeeded" if event.get("succeeded") else "did not succeed"
        return f"{event.get('kind', 'task')}{where} {seen} ({event.get('verdict') or event.get('reason') or '?'})"
    if kind == "panel_done":
        done, skipped = event.get("done"), event.get("skipped")
        n_done = len(done) if isinstance(done, list) else "?"
        n_skipped = len(skipped) if isinstance(skipped, dict) else "?"
        return f"panel{where} released: {n_done} done, {n_skipped} skipped ({event.get('ended_by', '?')})"
    if kind in ("alert", "fault", "slot_needs_attention", "teach_failed"):
        return f"{kind}{where}: {event.get('message') or event.get('reason') or ''}".strip()
    if kind == "estop":
        return f"e-stop: {event.get('reason') or 'no reason given'}"
    return f"{kind}{where}"


@dataclass
class _Station:
    events: deque = field(default_factory=lambda: deque(maxlen=EVENTS_KEPT))
    #: the panel shown and its registry reply (``slot_registry``), or None
    panel_id: str | None = None
    registry: dict | None = None
    #: the last job's skipped slots of each panel: {"tube,slot": reason}
    skipped: dict[str, dict[str, str]] = field(default_factory=dict)
    tasks: list[dict] = field(default_factory=list)
    #: the ``tasks`` reply's counts (today, last hour), or None
    throughput: dict | None = None
    demonstrations: list[dict] | None = None
    #: what is due to be asked again
    due: set[str] = field(default_factory=lambda: {"tasks", "demonstrations"})


class FarmView:
    """The dashboard's model of every workstation seen. Thread-safe: Zenoh's callbacks
    feed it while the web server reads :meth:`snapshot`."""

    def __init__(self, board: StatusBoard, clock=time.time):
        self.board = board
        self._clock = clock
        self._lock = threading.Lock()
        self._stations: dict[str, _Station] = {}
        self._changes = 0

    @property
    def changes(self) -> int:
        """Grows with every event, reply or liveliness change (not with heartbeats)."""
        with self._lock:
            return self._changes

    def _station(self, prefix: str) -> _Station:
        s = self._stations.get(prefix)
        if s is None:
            s = self._stations[prefix] = _Station()
        return s

    # -- input ------------------------------------------------------------------------
    def on_event(self, prefix: str, event: dict) -> None:
        """An event published by ``prefix``'s daemon."""
        with self._lock:
            s = self._station(prefix)
            s.events.appendleft({"time": event.get("time"), "event": event.get("event"), "text": event_summary(event)})
            kind = event.get("event")
            panel = event.get("panel_id")
            if kind == "panel_done" and isinstance(panel, str) and isinstance(event.get("skipped"), dict):
                s.skipped[panel] = {str(k): str(v) for k, v in event["skipped"].items()}
            if isinstance(panel, str) and kind in ("task_result", "panel_registered", "panel_done"):
                s.panel_id = panel
            s.due.update(_REFRESH.get(str(kind), ()))
            self._changes += 1

    def on_action(self, prefix: str, command: str, reply: dict) -> None:
        """The farmer sent ``command`` from the page; ``reply`` is the daemon's answer.
        Listed among the events; what it may have changed is asked again."""
        error = reply["error"] if isinstance(reply.get("error"), dict) else {}
        text = f"farmer: {command} " + ("accepted" if reply.get("ok") else f"refused: {error.get('message', '?')}")
        with self._lock:
            s = self._station(prefix)
            s.events.appendleft({"time": self._clock(), "event": "action", "text": text})
            s.due.update(("registry", "tasks", "demonstrations"))
            self._changes += 1

    def on_alive(self, prefix: str, alive: bool) -> None:
        """The workstation's token came (everything is asked again) or went."""
        with self._lock:
            s = self._station(prefix)
            if alive:
                s.due.update(("registry", "tasks", "demonstrations"))
            self._changes += 1

    def on_reply(self, prefix: str, what: str, reply: dict) -> None:
        """The reply to what :meth:`wants` asked: ``registry`` (``slot_registry``),
        ``tasks`` or ``demonstrations``. A refusal leaves what was known."""
        with self._lock:
            s = self._station(prefix)
            s.due.discard(what)
            if reply.get("ok"):
                if what == "registry":
                    s.registry = reply
                elif what == "tasks" and isinstance(reply.get("tasks"), list):
                    s.tasks, s.throughput = reply["tasks"], reply.get("throughput")
                elif what == "demonstrations" and isinstance(reply.get("demonstrations"), list):
                    s.demonstrations = reply["demonstrations"]
            self._changes += 1

    def wants(self) -> list[tuple[str, str, str, dict[str, Any]]]:
        """The commands due: ``(prefix, what, command, payload)`` (and forgets them: a
        failed ask is asked again after the next event)."""
        out: list[tuple[str, str, str, dict[str, Any]]] = []
        prefixes = self.board.prefixes()
        with self._lock:
            for prefix in prefixes:
                self._station(prefix)
            for prefix, s in self._stations.items():
                status = self.board.status(prefix) or {}
                panel = status.get("panel") if isinstance(status.get("panel"), str) else s.panel_id
                if panel and panel != s.panel_id:
                    s.panel_id, s.due = panel, s.due | {"registry"}
                for what in sorted(s.due):
                    if what == "registry" and s.panel_id:
                        out.append((prefix, what, "slot_registry", {"panel_id": s.panel_id}))
                    elif what == "tasks":
                        out.append((prefix, what, "tasks", {"limit": HISTORY_ASKED}))
                    elif what == "demonstrations":
                        out.append((prefix, what, "demonstrations", {}))
                s.due = {w for w in s.due if w == "registry" and not s.panel_id}
        return out

    # -- output -----------------------------------------------------------------------
    def snapshot(self) -> dict:
        """The whole farm for the page: ``{"time", "workstations": [...]}``, each
        workstation with its status fields, health, alerts, panel picture, history,
        demonstrations, events and throughput."""
        now = self._clock()
        rows = {r.prefix: r for r in self.board.rows(now)}
        with self._lock:
            for prefix in rows:
                self._station(prefix)
            stations = [self._workstation(p, s, rows.get(p), now) for p, s in sorted(self._stations.items())]
        return {"time": now, "workstations": stations}

    def _workstation(self, prefix: str, s: _Station, row: Row | None, now: float) -> dict:
        status = self.board.status(prefix) or {}
        progress = status.get("progress") if isinstance(status.get("progress"), dict) else None
        return {
            "prefix": prefix,
            "health": str(row.health) if row else "WAITING",
            "alive": row.alive if row else None,
            "age_s": row.age_s if row else None,
            "state": status.get("state"),
            "since": status.get("since"),
            "status_time": status.get("time"),
            "panel": status.get("panel"),
            "job": status.get("job"),
            "slot": status.get("slot"),
            "progress": progress,
            "pause_pending": bool(status.get("pause_pending")),
            "alerts": list(row.alerts) if row else [],
            "last_error": status.get("last_error"),
            "estop_reason": status.get("estop_reason"),
            "needs_attention": status.get("needs_attention"),
            "teach": status.get("teach"),
            "panel_view": self._panel_view(s, status),
            "history": s.tasks[:HISTORY_SHOWN],
            "demonstrations": s.demonstrations,
            "events": list(s.events)[:30],
            "throughput": s.throughput,
        }

    def _panel_view(self, s: _Station, status: dict) -> dict | None:
        reg = s.registry
        if not reg or not isinstance(reg.get("slots"), list):
            return None
        panel = reg.get("panel_id")
        skipped = s.skipped.get(panel, {}) if isinstance(panel, str) else {}
        last: dict[str, dict] = {}
        for task in s.tasks:  # newest first: the first seen is the last outcome
            key = _slot_key(task.get("slot"))
            if key and task.get("panel_id") == panel and key not in last:
                last[key] = task
        current = _slot_key(status.get("slot")) if status.get("panel") == panel else None
        tubes: dict[int, list[dict]] = {}
        for r in reg["slots"]:
            key = _slot_key(r.get("slot"))
            if key is None:
                continue
            state = r.get("state") if r.get("state") in SLOT_SHOWN else "unknown"
            if key in skipped and state in ("empty", "planted"):
                state = "skipped"
            tubes.setdefault(r["slot"][0], []).append(
                {
                    "slot": r["slot"],
                    "state": state,
                    "note": r.get("note") or skipped.get(key),
                    "current": key == current,
                    "last": last.get(key),
                }
            )
        return {
            "panel_id": panel,
            "spec": reg.get("spec"),
            "tubes": [{"tube": t, "slots": sorted(v, key=lambda x: x["slot"][1])} for t, v in sorted(tubes.items())],
        }
