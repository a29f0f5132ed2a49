"""What the emulator's services share: a TCP server and a UDP socket on one loopback address, each served by a
thread of its own, and their closing (the robot's and the hand's); the loop that accepts connections (theirs and
the cell's)."""

from __future__ import annotations

import socket
import threading
from collections.abc import Callable, Iterator


def clients(server: socket.socket, closed: threading.Event, on_idle: Callable[[], None] = lambda: None) -> Iterator:
    """The connections ``server`` (its accept timing out every 0.1 s) accepts, until ``closed`` is set or the
    server is closed; ``on_idle()`` whenever 0.1 s passed without one."""
    while not closed.is_set():
        try:
            client, _ = server.accept()
        except TimeoutError:
            on_idle()
            continue
        except OSError:
            return
        yield client


class SocketService:
    """A TCP server on ``(host, port)`` (accepting every 0.1 s, so that a close is seen) and a UDP socket on
    ``host``, any port; :meth:`close` stops the threads and closes both."""

    def __init__(self) -> None:
        self._closed = threading.Event()
        self._tcp: socket.socket | None = None
        self._udp: socket.socket | None = None
        self._threads: list[threading.Thread] = []

    def _open(self, host: str, port: int, serve_tcp: Callable[[], None], serve_udp: Callable[[], None], name: str):
        tcp = socket.create_server((host, port))
        tcp.settimeout(0.1)
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        udp.bind((host, 0))
        self._tcp, self._udp = tcp, udp
        for target, what in ((serve_tcp, "tcp"), (serve_udp, "udp")):
            thread = threading.Thread(target=target, name=f"{name}-{what}", daemon=True)
            thread.start()
            self._threads.append(thread)

    def _sockets(self) -> tuple[socket.socket | None, ...]:
        return self._tcp, self._udp

    def close(self) -> None:
        self._closed.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        for s in self._sockets():
            if s is not None:
                s.close()

    @property
    def closed(self) -> bool:
        return self._closed.is_set()
