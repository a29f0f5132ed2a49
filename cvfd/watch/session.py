"""Watching workstations over Zenoh: :class:`MonitorConfig` (which, where) and
:class:`Monitor` (the session feeding a :class:`~cvfd.watch.board.StatusBoard`), used by
``cvfd monitor`` and ``cvfd web``.

Every daemon (see :mod:`cvfd.bus.transport`)

- publishes its status JSON object on ``<prefix>/status`` on every state change and as a
  heartbeat every ``heartbeat_s``, and its events on ``<prefix>/events``,
- answers a get on ``<prefix>/status`` with the latest one (late joiners),
- holds the liveliness token ``<prefix>/alive`` while its session is open,

with prefixes such as ``cvf/<site>/<workstation>``. A monitor only watches: it
subscribes and queries status keys, never a ``cmd/`` key (the dashboard's actions go
through :meth:`Monitor.command`, which only the dashboard's logged-in user reaches).
Units: times are Unix seconds (``time.time()``), durations seconds.
"""

from __future__ import annotations

import json
import logging
import queue
import re
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import zenoh

from cvfd.bus.transport import BusConfig, BusError, MODES, zenoh_config
from cvfd.errors import ConfigError
from cvfd.watch.board import Row, StatusBoard, _seconds

log = logging.getLogger(__name__)

DEFAULT_KEY = "cvf/**"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
STATUS = "status"
ALIVE = "alive"
EVENTS = "events"
CMD = "cmd"

_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
_HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_ENDPOINT = re.compile(r"^(?P<proto>[a-z][a-z0-9-]*)/(?P<addr>[^?#]+)(\?[^#]*)?(#.*)?$")
_HOST_PORT = re.compile(r"^(?:\[[0-9A-Fa-f:.]+\]|[^\s:\[\]/]+):(?P<port>\d{1,5})$")
_ZENOH_LOCATION = re.compile(r"\s+at\s+\S+\.rs:\d+\.?$")


# --- input --------------------------------------------------------------------------
def _zenoh_message(e: Exception) -> str:
    """zenoh's error text without the Rust source location it appends."""
    return _ZENOH_LOCATION.sub("", str(e)).strip()


def _normalize_key(key: Any) -> str:
    if not isinstance(key, str) or not key.strip():
        raise ConfigError(
            f"monitor key: expected a prefix such as 'cvf/site0/ws0' or a pattern such as 'cvf/**', got {key!r}"
        )
    k = key.strip()
    for suffix in ("/" + STATUS, "/" + ALIVE):  # 'cvf/site0/ws0/status' means the workstation
        if k.endswith(suffix) and len(k) > len(suffix):
            k = k[: -len(suffix)]
    try:
        zenoh.KeyExpr(k)
    except zenoh.ZError as e:
        raise ConfigError(
            f"monitor key {key!r}: not a valid zenoh key expression ({_zenoh_message(e)}); "
            f"use e.g. 'cvf/**' (all), 'cvf/site0/*' (one site) or 'cvf/site0/ws0'"
        ) from None
    return k


def _check_endpoint(endpoint: Any) -> str:
    if not isinstance(endpoint, str):
        raise ConfigError(f"monitor endpoint: expected a string such as '{DEFAULT_ENDPOINT}', got {endpoint!r}")
    m = _ENDPOINT.match(endpoint.strip())
    if m is None:
        raise ConfigError(
            f"monitor endpoint {endpoint!r}: expected <protocol>/<address>, "
            f"e.g. '{DEFAULT_ENDPOINT}' or 'tls/router.farm:7447'"
        )
    proto, addr = m["proto"], m["addr"]
    if proto not in _PROTOCOLS:
        raise ConfigError(f"monitor endpoint {endpoint!r}: unknown protocol {proto!r} (one of {', '.join(_PROTOCOLS)})")
    if proto in _HOST_PORT_PROTOCOLS:
        hp = _HOST_PORT.match(addr)
        if hp is None or not 1 <= int(hp["port"]) <= 65535:
            raise ConfigError(
                f"monitor endpoint {endpoint!r}: expected {proto}/<host>:<port> with a port "
                f"in 1..65535, e.g. '{proto}/127.0.0.1:7447'"
            )
    return endpoint.strip()


def _drop_included(keys: Sequence[str]) -> tuple[str, ...]:
    """The keys without duplicates and without those another key already covers."""
    out: list[str] = []
    for i, k in enumerate(keys):
        if k in out:
            continue
        if any(j != i and o != k and zenoh.KeyExpr(o).includes(zenoh.KeyExpr(k)) for j, o in enumerate(keys)):
            continue
        out.append(k)
    return tuple(out)


@dataclass(frozen=True)
class MonitorConfig:
    """What to watch and where.

    ``key_expr``: a workstation prefix (``cvf/site0/ws0``), a pattern over prefixes
    (``cvf/**``: every workstation; ``cvf/site0/*``: one site), or a list of them. A
    trailing ``/status`` or ``/alive`` is accepted and dropped.
    ``connect``: zenoh endpoints to connect to (daemons' listen endpoints or a router).
    ``stale_after_s``: a workstation with no status for longer is shown ``SILENT``.
    ``query_timeout_s``: how long a status get waits for its replies.
    ``mode``/``tls_*``: as in :class:`cvfd.bus.transport.BusConfig` (``tls/`` endpoints).
    """

    key_expr: str | Sequence[str] = DEFAULT_KEY
    connect: Sequence[str] = field(default_factory=lambda: [DEFAULT_ENDPOINT])
    stale_after_s: float = 5.0
    query_timeout_s: float = 1.0
    mode: str = "peer"
    tls_root_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None

    def __post_init__(self) -> None:
        self.keys  # noqa: B018 - validates
        if isinstance(self.connect, str) or not isinstance(self.connect, (list, tuple)) or not self.connect:
            raise ConfigError(
                f"monitor connect: expected a non-empty list of endpoints such as "
                f"['{DEFAULT_ENDPOINT}'], got {self.connect!r}"
            )
        for e in self.connect:
            _check_endpoint(e)
        _seconds("stale_after_s", self.stale_after_s, 0.01, 86400)
        _seconds("query_timeout_s", self.query_timeout_s, 0.01, 60)
        if self.mode not in MODES:
            raise ConfigError(f"monitor mode: expected one of {list(MODES)}, got {self.mode!r}")
        self.bus_config()  # TLS options checked as the daemon's are

    @property
    def keys(self) -> tuple[str, ...]:
        """The validated key expressions of the watched prefixes (no duplicates)."""
        raw = [self.key_expr] if isinstance(self.key_expr, str) else self.key_expr
        if not isinstance(raw, (list, tuple)) or not raw:
            raise ConfigError(
                f"monitor key: expected a key expression or a non-empty list of them, got {self.key_expr!r}"
            )
        return _drop_included([_normalize_key(k) for k in raw])

    @property
    def endpoints(self) -> tuple[str, ...]:
        return tuple(e.strip() for e in self.connect)

    def bus_config(self) -> BusConfig:
        """The client-side :class:`BusConfig` (listen nowhere, connect to ``connect``) whose
        :func:`zenoh_config` the monitor's session uses; the prefix is unused."""
        return BusConfig(
            prefix="cvf/monitor",
            mode=self.mode,
            listen=[],
            connect=list(self.endpoints),
            tls_root_ca=self.tls_root_ca,
            tls_cert=self.tls_cert,
            tls_key=self.tls_key,
        )

    def describe(self) -> str:
        return f"{', '.join(self.keys)} via {', '.join(self.endpoints)}"


# --- zenoh ----------------------------------------------------------------------------
def _strip(key: str, suffix: str) -> str | None:
    tail = "/" + suffix
    return key[: -len(tail)] if key.endswith(tail) and len(key) > len(tail) else None


def _is_wild(key: str) -> bool:
    return "*" in key


class Monitor:
    """A zenoh session feeding a :class:`StatusBoard` (opened by the constructor, closed
    by :meth:`close`; a context manager).

    For each watched key ``K`` it subscribes to ``K/status`` (prefix = the sample's key
    without ``/status``) and to the liveliness tokens ``K/alive`` with history (tokens
    already present arrive at once). Each workstation whose token appears, and each
    watched key that is a plain prefix, gets one get on its exact ``<prefix>/status``, so
    that late joining shows the latest status at once. Gets never use a wildcard: a
    pattern such as ``cvf/**/status`` also matches the daemons' ``<prefix>/cmd/*``
    queryables and would run their ``status`` command.

    Raises :class:`cvfd.bus.transport.BusError` when the session cannot be opened and
    :class:`ConfigError` for an unusable zenoh configuration."""

    def __init__(
        self,
        config: MonitorConfig,
        board: StatusBoard | None = None,
        *,
        clock: Callable[[], float] = time.time,
        on_event: Callable[[str, dict], None] | None = None,
        on_alive: Callable[[str, bool], None] | None = None,
    ):
        self.config = config
        #: called on zenoh's threads (quick, never raising): an event of a workstation
        #: (also subscribes to ``<prefix>/events``), a liveliness token come or gone
        self._on_event_cb, self._on_alive_cb = on_event, on_alive
        self.board = board if board is not None else StatusBoard(config.stale_after_s)
        self._clock = clock
        self._closed = False
        self._lock = threading.Lock()
        self._declared: list[Any] = []
        self._fetches: queue.Queue[tuple[str, float] | None] = queue.Queue()
        self._pending: set[str] = set()
        zconf = zenoh_config(config.bus_config())
        try:
            self._session = zenoh.open(zconf)
        except zenoh.ZError as e:
            raise BusError(
                f"monitor: cannot open the zenoh session (connect {list(config.endpoints)}): {_zenoh_message(e)}"
            ) from None
        self._worker = threading.Thread(target=self._fetch_loop, name="cvfd-monitor-fetch", daemon=True)
        try:
            self._worker.start()
            s = self._session
            for key in config.keys:
                self._declared.append(s.declare_subscriber(f"{key}/{STATUS}", self._on_status))
                self._declared.append(s.liveliness().declare_subscriber(f"{key}/{ALIVE}", self._on_alive, history=True))
                if on_event is not None:
                    self._declared.append(s.declare_subscriber(f"{key}/{EVENTS}", self._on_event))
            for key in config.keys:
                if not _is_wild(key):
                    self.fetch(key)
        except zenoh.ZError as e:
            self.close()
            raise BusError(f"monitor: cannot subscribe to {config.describe()}: {_zenoh_message(e)}") from None
        except Exception:
            self.close()
            raise

    # -- zenoh callbacks (dispatch threads: quick, never raise) -------------------------
    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            if self._closed or sample.kind != zenoh.SampleKind.PUT:
                return
            prefix = _strip(str(sample.key_expr), STATUS)
            if prefix is None:
                self.board.count_ignored()
                return
            self.board.update_payload(prefix, sample.payload.to_bytes(), self._clock())
        except Exception:  # noqa: BLE001
            log.exception("monitor: could not read a status sample")

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            prefix = _strip(str(sample.key_expr), EVENTS)
            if self._closed or sample.kind != zenoh.SampleKind.PUT or prefix is None or self._on_event_cb is None:
                return
            try:
                event = json.loads(sample.payload.to_bytes())
            except (ValueError, UnicodeDecodeError):
                event = None
            if not isinstance(event, dict):
                self.board.count_ignored()
                return
            self._on_event_cb(prefix, event)
        except Exception:  # noqa: BLE001
            log.exception("monitor: could not read an event sample")

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            if self._closed:
                return
            prefix = _strip(str(sample.key_expr), ALIVE)
            if prefix is None:
                self.board.count_ignored()
                return
            alive = sample.kind == zenoh.SampleKind.PUT
            self.board.set_alive(prefix, alive, self._clock())
            if self._on_alive_cb is not None:
                self._on_alive_cb(prefix, alive)
            if alive:
                self.fetch(prefix)
        except Exception:  # noqa: BLE001
            log.exception("monitor: could not read a liveliness sample")

    # -- status gets (own thread: a get blocks until its replies or its timeout) --------
    def fetch(self, prefix: str) -> None:
        """Ask ``prefix``'s daemon for its latest status (asynchronously)."""
        with self._lock:
            if self._closed or prefix in self._pending:
                return
            self._pending.add(prefix)
        self._fetches.put((prefix, self._clock()))

    def _fetch_loop(self) -> None:
        while True:
            item = self._fetches.get()
            if item is None or self._closed:
                return
            prefix, requested_at = item
            with self._lock:
                self._pending.discard(prefix)
            try:
                self._get(prefix, requested_at)
            except Exception:  # noqa: BLE001 - e.g. the session closed under us
                if not self._closed:
                    log.warning("monitor: status get for %s failed", prefix[:200], exc_info=True)

    def _get(self, prefix: str, requested_at: float) -> None:
        for reply in self._session.get(f"{prefix}/{STATUS}", timeout=self.config.query_timeout_s):
            sample = reply.ok
            if sample is None:  # e.g. no_status: the daemon has not published yet
                continue
            got = _strip(str(sample.key_expr), STATUS)
            if got is None or _is_wild(got):
                self.board.count_ignored()
                continue
            self.board.update_payload(got, sample.payload.to_bytes(), self._clock(), requested_at=requested_at)

    # -- API -----------------------------------------------------------------------------
    def request(self, prefix: str, name: str, payload: dict | None = None, timeout_s: float = 3.0) -> dict:
        """Send command ``name`` to the workstation ``prefix`` (an exact prefix, never a
        pattern) and return its reply (``{"ok": ...}``). Only the dashboard's logged-in
        actions and its read-only queries (``slot_registry``, ``tasks``, ...) come here.
        Raises :class:`BusError` when no workstation answers within ``timeout_s``."""
        if _is_wild(prefix):
            raise BusError(f"monitor: a command goes to one workstation, not to the pattern {prefix!r}")
        for reply in self._session.get(
            f"{prefix}/{CMD}/{name}", payload=json.dumps(payload or {}).encode(), timeout=timeout_s
        ):
            sample = reply.ok
            if sample is None:
                err = reply.err
                detail = err.payload.to_bytes()[:200] if err is not None else b""
                raise BusError(f"{prefix}: {name}: error reply {detail!r}")
            answer = json.loads(sample.payload.to_bytes())
            if isinstance(answer, dict):
                return answer
        raise BusError(f"{prefix}: {name}: no workstation answered within {timeout_s:g} s")

    def rows(self) -> list[Row]:
        return self.board.rows(self._clock())

    def close(self) -> None:
        """Stop the fetch thread, undeclare the subscribers, close the session. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._fetches.put(None)
        for obj in reversed(self._declared):
            try:
                obj.undeclare()
            except Exception:  # noqa: BLE001
                log.debug("monitor: undeclare failed", exc_info=True)
        self._declared.clear()
        try:
            self._session.close()
        except Exception:  # noqa: BLE001
            log.warning("monitor: closing the zenoh session failed", exc_info=True)
        w = self._worker
        if w.is_alive() and w is not threading.current_thread():
            w.join(timeout=self.config.query_timeout_s + 2.0)

    def __enter__(self) -> Monitor:
        return self

    def __exit__(self, *_exc: Any) -> None:
        self.close()
