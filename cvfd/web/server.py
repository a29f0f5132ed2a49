"""Running the dashboard: :class:`Dashboard` opens the hub and serves the app with
uvicorn, in the foreground (:meth:`Dashboard.run`) or on a thread (:meth:`Dashboard.start`,
for tests and ``cvfd sim --web``), and stops within :data:`SHUTDOWN_S`."""

from __future__ import annotations

import socket
import threading
import time

import uvicorn

from cvfd.errors import CvfdError
from cvfd.web.app import create_app
from cvfd.web.config import WebConfig
from cvfd.web.hub import FarmHub

#: Longest wait for open live feeds to close at shutdown (s).
SHUTDOWN_S = 2


class Dashboard:
    """The dashboard of ``config``: ``url`` once listening."""

    def __init__(self, config: WebConfig):
        self.config = config
        self.hub = FarmHub(config.watch())
        self._sock = socket.socket(socket.AF_INET6 if ":" in config.host else socket.AF_INET)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._sock.bind((config.host, config.port))
        except OSError as e:
            self.hub.close()
            raise CvfdError(f"cvfd web: cannot listen on {config.host}:{config.port} ({e.strerror})") from None
        self.port = self._sock.getsockname()[1]
        app = create_app(self.hub, config.login_token(), config.session_s)
        self._server = uvicorn.Server(
            uvicorn.Config(app, log_level="warning", timeout_graceful_shutdown=SHUTDOWN_S, lifespan="off")
        )
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host = f"[{self.config.host}]" if ":" in self.config.host else self.config.host
        return f"http://{host}:{self.port}/"

    def run(self) -> None:
        """Serve in this thread until :meth:`stop` (or Ctrl-C); then close the hub."""
        try:
            self._server.run(sockets=[self._sock])
        finally:
            self.hub.close()

    def start(self, timeout_s: float = 10.0) -> Dashboard:
        """Serve on a thread; returns once it answers."""
        self._thread = threading.Thread(target=self.run, name="cvfd-web", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self._server.started:
            if time.monotonic() > deadline or not self._thread.is_alive():
                raise CvfdError(f"cvfd web: the server did not start within {timeout_s} s")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        """Stop serving (open live feeds are cut after :data:`SHUTDOWN_S`). Idempotent."""
        self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=SHUTDOWN_S + 5.0)
        self.hub.close()
        self._sock.close()

    def __enter__(self) -> Dashboard:
        return self.start()

    def __exit__(self, *_exc) -> None:
        self.stop()
