"""systemd's notify protocol: one datagram per message on ``$NOTIFY_SOCKET``.

``Type=notify`` services tell systemd they are ready (``READY=1``), what they are doing
(``STATUS=...``), that they are alive (``WATCHDOG=1``, at least every half of
``WatchdogSec``), and that they are stopping (``STOPPING=1``). The socket is a Unix
datagram socket path, or an abstract one when it starts with ``@``. Outside systemd
(no ``$NOTIFY_SOCKET``) every call does nothing, so the daemon runs the same in a
terminal. No dependency beyond the standard library.
"""

from __future__ import annotations

import os
import socket

#: systemd recommends pinging the watchdog at half its interval.
WATCHDOG_FRACTION = 0.5


class SystemdNotifier:
    """Sends notifications to the socket named by ``environ["NOTIFY_SOCKET"]``."""

    def __init__(self, environ: dict[str, str] | None = None):
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET", "")
        if address.startswith("@"):
            address = "\0" + address[1:]  # abstract namespace
        self._address = address or None
        self._watchdog_usec = int(env.get("WATCHDOG_USEC", "0") or 0)
        self._watchdog_pid = int(env.get("WATCHDOG_PID", "0") or 0)
        self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) if self._address else None

    @property
    def enabled(self) -> bool:
        return self._socket is not None

    def watchdog_period_s(self) -> float | None:
        """How often to call :meth:`watchdog` (s), or None if systemd set no watchdog
        (or set it for another process)."""
        if self._watchdog_usec <= 0 or (self._watchdog_pid and self._watchdog_pid != os.getpid()):
            return None
        return self._watchdog_usec * 1e-6 * WATCHDOG_FRACTION

    def send(self, **fields: str) -> bool:
        """Send ``KEY=value`` lines in one datagram; True if sent. A missing or vanished
        socket is not an error for the daemon: it only means nobody listens."""
        if self._socket is None or self._address is None:  # both None together: no $NOTIFY_SOCKET
            return False
        message = "\n".join(f"{k}={v}" for k, v in fields.items()).encode()
        try:
            self._socket.sendto(message, self._address)
        except OSError:
            return False
        return True

    def ready(self, status: str = "") -> bool:
        return self.send(READY="1", **({"STATUS": status} if status else {}))

    def status(self, text: str) -> bool:
        return self.send(STATUS=text.replace("\n", " "))

    def watchdog(self) -> bool:
        return self.send(WATCHDOG="1")

    def stopping(self) -> bool:
        return self.send(STOPPING="1")

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None
