"""The dashboard's Zenoh side: a :class:`~cvfd.watch.session.Monitor` feeding a
:class:`~cvfd.web.farm.FarmView`, a thread that asks the workstations' read-only
commands the view wants, and the farmer's actions.

:class:`FarmHub` is opened by its constructor and closed by :meth:`FarmHub.close`. Its
actions are the only commands the dashboard sends that change anything
(:data:`ACTIONS`); the web layer lets only a logged-in user reach them. The e-stop is not
one of them: the cell's e-stop is the hardware one.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from cvfd.bus.transport import BusError
from cvfd.errors import DataError
from cvfd.watch.board import StatusBoard
from cvfd.watch.session import Monitor, MonitorConfig
from cvfd.web.farm import FarmView

log = logging.getLogger(__name__)

#: What a logged-in farmer may do from the page (protocol command names).
ACTIONS = ("pause", "resume", "abort", "slot_clear", "demonstration_activate")
#: Read-only commands the page may ask of a workstation.
QUERIES = ("task_evidence", "slot_registry", "tasks", "demonstrations")
#: Seconds between the asking thread's rounds, and a command's reply timeout.
ASK_PERIOD_S = 0.2
REQUEST_TIMEOUT_S = 3.0


class FarmHub:
    """The farm as the dashboard sees it: ``hub.view.snapshot()`` for the page,
    :meth:`action` and :meth:`query` for what it sends."""

    def __init__(self, config: MonitorConfig):
        self.monitor: Monitor | None = None
        self.view = FarmView(board=StatusBoard(config.stale_after_s))
        self._stop = threading.Event()
        self.monitor = Monitor(config, self.view.board, on_event=self.view.on_event, on_alive=self.view.on_alive)
        self._asker = threading.Thread(target=self._ask_loop, name="cvfd-web-ask", daemon=True)
        self._asker.start()

    def _ask_loop(self) -> None:
        while not self._stop.wait(ASK_PERIOD_S):
            for prefix, what, command, payload in self.view.wants():
                if self._stop.is_set():
                    return
                try:
                    reply = self._request(prefix, command, payload)
                except BusError as e:
                    log.info("web: %s: %s not answered (%s); asked again after its next event", prefix, command, e)
                    continue
                self.view.on_reply(prefix, what, reply)

    def _request(self, prefix: str, command: str, payload: dict) -> dict:
        if prefix not in self.view.board.prefixes():
            raise DataError(f"no workstation {prefix!r} is known to this dashboard")
        assert self.monitor is not None
        return self.monitor.request(prefix, command, payload, timeout_s=REQUEST_TIMEOUT_S)

    def action(self, prefix: str, command: str, payload: dict[str, Any]) -> dict:
        """Send one of :data:`ACTIONS` to the workstation ``prefix``; its reply (``ok``
        or the daemon's refusal). :class:`DataError` for another command or an unknown
        workstation, :class:`BusError` when it does not answer."""
        if command not in ACTIONS:
            raise DataError(f"{command!r} is not an action of the dashboard; these are: {', '.join(ACTIONS)}")
        reply = self._request(prefix, command, payload)
        self.view.on_action(prefix, command, reply)
        return reply

    def query(self, prefix: str, command: str, payload: dict[str, Any]) -> dict:
        """One of :data:`QUERIES` (read-only) to ``prefix``; its reply."""
        if command not in QUERIES:
            raise DataError(f"{command!r} is not a query of the dashboard; these are: {', '.join(QUERIES)}")
        return self._request(prefix, command, payload)

    def close(self) -> None:
        """Stop asking, close the Zenoh session. Idempotent."""
        self._stop.set()
        if self.monitor is not None:
            self.monitor.close()
        if self._asker.is_alive() and self._asker is not threading.current_thread():
            self._asker.join(timeout=REQUEST_TIMEOUT_S + 1.0)
