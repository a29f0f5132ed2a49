"""The daemon's Zenoh bus: commands in, status and events out.

Keys (all under ``BusConfig.prefix``, default ``cvf/site0/ws0``):

| key | kind | payload |
| --- | --- | --- |
| ``<prefix>/cmd/<name>`` | queryable | request: JSON object (see :mod:`cvfd.bus.protocol`); reply: ``{"ok": true, ...}`` or ``{"ok": false, "error": {"code", "message"}}`` |
| ``<prefix>/status`` | publisher + queryable | the latest status JSON object, published on every change and every ``heartbeat_s``; a get answers it (late joiners) |
| ``<prefix>/events`` | publisher | event JSON objects (task results, "panel done", ...) |
| ``<prefix>/alive`` | liveliness token | present while the daemon's session is open |

Every command query gets exactly one reply; no payload and no handler failure can
raise out of the query callback (it is logged and answered with code ``internal``).
Replies are normal (put) replies with encoding ``application/json`` even for errors,
so that a client reads one JSON shape.

Zenoh configuration built by :func:`zenoh_config`:

- ``mode``: ``peer`` (embedded default: listens on ``listen``, connects to ``connect``
  and ``router_endpoints``, multicast and gossip scouting disabled, so only explicit
  endpoints are used) or ``client`` (connects to ``router_endpoints`` + ``connect``).
- TLS (``transport/link/tls``): ``root_ca_certificate`` = ``tls_root_ca``;
  ``listen_certificate``/``listen_private_key`` and
  ``connect_certificate``/``connect_private_key`` = ``tls_cert``/``tls_key``;
  ``enable_mtls`` is true when a CA, a certificate and a key are all given (mutual TLS:
  the peer must present a certificate signed by the CA). Endpoints must then use the
  ``tls/host:port`` scheme.
- Memory (``transport``): zenoh's shared-memory transport is off. With it on (zenoh 1.x's
  default) every client session on the same host that sends a message over 3 KB makes
  the daemon map and lock that session's 16 MiB pool, and never unmap it (zenoh issues
  #1700, #2787): 40 sessions took a daemon from 0.5 to 1 GB. ``link/rx/max_message_size``
  = ``max_message_bytes`` (256 KiB): a larger message is dropped by the transport before
  it is buffered (the querier gets no reply and times out); with zenoh's default (1 GiB)
  one 50 MB request grew the process by about 100 MB for as long as it was read.
- ``access_control_file``: a JSON5 file holding the value of zenoh's
  ``access_control`` section (``enabled``, ``default_permission``, ``rules``,
  ``subjects``, ``policies``), inserted verbatim under ``access_control``.
"""

from __future__ import annotations

import json
import logging
import re
import socket
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import zenoh

from cvfd.logs import RateLimitedLog
from cvfd.bus.protocol import MAX_PAYLOAD_BYTES, Command, ProtocolError, error_reply, ok_reply, parse_command
from cvfd.errors import ConfigError, CvfdError
from cvfd.typed_config import check_int, check_number

log = logging.getLogger(__name__)

_CHUNK = re.compile(r"[^*$?#/\s]+")  # fullmatch
MODES = ("peer", "client")
#: Bounds of ``BusConfig.max_message_bytes``: a command's payload and its headers must
#: fit; more than 64 MiB is no longer a bound on what a stranger can make us buffer.
MIN_MESSAGE_BYTES = MAX_PAYLOAD_BYTES + 4096
MAX_MESSAGE_BYTES = 64 * 1024 * 1024


class BusError(CvfdError):
    """The bus could not be opened, or a request got no answer."""

    def __init__(self, message: str, code: str = "bus"):
        super().__init__(message)
        self.code = code


class _InternalError(CvfdError):
    code = "internal"


@dataclass(frozen=True)
class BusConfig:
    prefix: str = "cvf/site0/ws0"
    mode: str = "peer"
    listen: list[str] = field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    connect: list[str] = field(default_factory=list)
    router_endpoints: list[str] = field(default_factory=list)
    tls_root_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    access_control_file: str | None = None
    heartbeat_s: float = 1.0
    #: Largest message the transport takes (bytes): above it zenoh drops the message
    #: unread. At least the command limit (64 KiB) and room for an oversized e-stop.
    max_message_bytes: int = 256 * 1024
    #: Refused requests logged in full per interval; the rest are counted in one line.
    log_refusals_burst: int = 10
    log_refusals_interval_s: float = 60.0

    def __post_init__(self) -> None:
        if not isinstance(self.prefix, str) or not self.prefix:
            raise ConfigError("zenoh.prefix: expected a non-empty key expression such as 'cvf/site0/ws0'")
        bad = [c for c in self.prefix.split("/") if not _CHUNK.fullmatch(c)]
        if bad:
            raise ConfigError(
                f"zenoh.prefix {self.prefix!r}: chunks must be non-empty and free of "
                f"'*', '$', '?', '#' and white space (bad: {bad})"
            )
        if self.mode not in MODES:
            raise ConfigError(f"zenoh.mode: expected one of {list(MODES)}, got {self.mode!r}")
        for name in ("listen", "connect", "router_endpoints"):
            value = getattr(self, name)
            if not isinstance(value, (list, tuple)) or not all(isinstance(e, str) and "/" in e for e in value):
                raise ConfigError(
                    f"zenoh.{name}: expected a list of endpoints such as 'tcp/127.0.0.1:7447', got {value!r}"
                )
        for name in ("tls_root_ca", "tls_cert", "tls_key", "access_control_file"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, (str, Path)) or not str(value)):
                raise ConfigError(f"zenoh.{name}: expected a file path, got {value!r}")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ConfigError("zenoh.tls_cert and zenoh.tls_key: give both or neither")
        if (
            isinstance(self.heartbeat_s, bool)
            or not isinstance(self.heartbeat_s, (int, float))
            or not 0.01 <= self.heartbeat_s <= 3600
        ):
            raise ConfigError(f"zenoh.heartbeat_s: expected seconds in [0.01, 3600], got {self.heartbeat_s!r}")
        check_int("zenoh.max_message_bytes", self.max_message_bytes, MIN_MESSAGE_BYTES, MAX_MESSAGE_BYTES)
        check_int("zenoh.log_refusals_burst", self.log_refusals_burst, 0, 10_000)
        check_number("zenoh.log_refusals_interval_s", self.log_refusals_interval_s, 1.0, 86_400.0)
        if self.mode == "client" and not (self.router_endpoints or self.connect):
            raise ConfigError("zenoh.mode 'client' needs router_endpoints (or connect)")

    def key(self, *chunks: str) -> str:
        return "/".join((self.prefix, *chunks))


def zenoh_config_dict(cfg: BusConfig) -> dict[str, Any]:
    """The zenoh configuration (without the access-control section) as a plain dict."""
    connect = list(cfg.router_endpoints) + [e for e in cfg.connect if e not in cfg.router_endpoints]
    doc: dict[str, Any] = {
        "mode": cfg.mode,
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    if cfg.mode == "peer":
        doc["listen"] = {"endpoints": list(cfg.listen)}
    link: dict[str, Any] = {"rx": {"max_message_size": cfg.max_message_bytes}}
    doc["transport"] = {"shared_memory": {"enabled": False}, "link": link}
    tls: dict[str, Any] = {}
    if cfg.tls_root_ca:
        tls["root_ca_certificate"] = str(cfg.tls_root_ca)
    if cfg.tls_cert and cfg.tls_key:
        tls.update(
            listen_certificate=str(cfg.tls_cert),
            listen_private_key=str(cfg.tls_key),
            connect_certificate=str(cfg.tls_cert),
            connect_private_key=str(cfg.tls_key),
        )
        if cfg.tls_root_ca:
            tls["enable_mtls"] = True
    if tls:
        link["tls"] = tls
    return doc


def zenoh_config(cfg: BusConfig) -> zenoh.Config:
    """The :class:`zenoh.Config` for ``cfg``; raises :class:`ConfigError` for an unreadable
    or invalid access-control file."""
    try:
        config = zenoh.Config.from_json5(json.dumps(zenoh_config_dict(cfg)))
    except zenoh.ZError as e:
        raise ConfigError(f"zenoh configuration rejected: {e}") from None
    if cfg.access_control_file:
        path = Path(cfg.access_control_file)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise ConfigError(f"zenoh.access_control_file {str(path)!r}: cannot read ({e})") from None
        try:
            config.insert_json5("access_control", text)
        except (zenoh.ZError, ValueError, TypeError) as e:
            raise ConfigError(
                f"zenoh.access_control_file {str(path)!r}: not a valid access_control section ({e})"
            ) from None
    return config


def _open(cfg: BusConfig) -> zenoh.Session:
    try:
        return zenoh.open(zenoh_config(cfg))
    except zenoh.ZError as e:
        raise BusError(
            f"cannot open the zenoh session ({cfg.mode}, listen {cfg.listen}, "
            f"connect {cfg.router_endpoints + cfg.connect}): {e}"
        ) from None


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (for a router or a daemon on loopback)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_router(listen: list[str], access_control_file: str | None = None) -> zenoh.Session:
    """A Zenoh router in this process, listening on ``listen`` (e.g.
    ``["tcp/127.0.0.1:7447"]``), without scouting: the farm's router for ``cvfd sim
    --workstations N`` and the tests (a real farm runs zenohd with
    ``config/zenoh/router.json5``). Close the returned session to stop it."""
    doc = {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"shared_memory": {"enabled": False}},
    }
    try:
        config = zenoh.Config.from_json5(json.dumps(doc))
        if access_control_file:
            config.insert_json5("access_control", Path(access_control_file).read_text(encoding="utf-8"))
        return zenoh.open(config)
    except (zenoh.ZError, OSError, UnicodeDecodeError) as e:
        raise BusError(f"cannot open a zenoh router on {list(listen)}: {e}") from None


def _drop(query: zenoh.Query) -> None:
    # finalize the query now (Python finalizers are not reliable): the querier's get
    # completes as soon as every queryable has dropped its instance
    try:
        query.drop()
    except Exception:  # noqa: BLE001
        log.debug("bus: query drop failed", exc_info=True)


def _json(obj: Any) -> bytes:
    return json.dumps(obj).encode()


class Bus:
    """The daemon side. ``handler(command) -> dict`` must be quick (it runs on zenoh's
    dispatch thread); the dict is sent back as ``{"ok": true, **answer}``."""

    def __init__(self, cfg: BusConfig, handler: Callable[[Command], dict], initial_status: dict | None = None):
        self.cfg = cfg
        self._handler = handler
        self._lock = threading.Lock()
        self._latest: bytes | None = _json(initial_status) if initial_status is not None else None
        self._closed = False
        self._stop = threading.Event()
        self._declared: list[Any] = []
        #: Refusals are what strangers can cause: a flood is counted, not logged line by line.
        self._refusals = RateLimitedLog(log, cfg.log_refusals_burst, cfg.log_refusals_interval_s)
        self._session = _open(cfg)
        try:
            s = self._session
            self._status_pub = s.declare_publisher(cfg.key("status"), encoding=zenoh.Encoding.APPLICATION_JSON)
            self._events_pub = s.declare_publisher(cfg.key("events"), encoding=zenoh.Encoding.APPLICATION_JSON)
            self._declared += [self._status_pub, self._events_pub]
            self._declared.append(s.declare_queryable(cfg.key("cmd", "*"), self._on_command))
            self._declared.append(s.declare_queryable(cfg.key("status"), self._on_status_query))
            self._declared.append(s.liveliness().declare_token(cfg.key("alive")))
        except Exception:
            self.close()
            raise
        self._heartbeat = threading.Thread(target=self._beat, name="cvfd-bus-heartbeat", daemon=True)
        self._heartbeat.start()

    # -- callbacks (zenoh dispatch thread: never block, never raise) -------------------
    def _on_command(self, query: zenoh.Query) -> None:
        try:
            self._answer_command(query)
        except Exception:  # noqa: BLE001 - e.g. a wildcard reply key or a closed session
            log.exception("bus: could not reply to a command query")
        finally:
            _drop(query)

    def _answer_command(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        name = key.rsplit("/", 1)[-1]
        try:
            payload = query.payload
            command = parse_command(name, payload.to_bytes() if payload is not None else b"")
            answer = self._handler(command)
            if not isinstance(answer, dict):
                raise _InternalError(f"{name}: the daemon gave no answer")
            answer = {k: v for k, v in answer.items() if k != "ok"}
            reply = ok_reply(**answer)
        except ProtocolError as e:
            self._refusals.log(logging.WARNING, e.code, "bus: refused %s: %s: %s", key[:200], e.code, e)
            reply = error_reply(e)
        except CvfdError as e:
            self._refusals.log(
                logging.WARNING, type(e).__name__, "bus: %s failed: %s: %s", key[:200], type(e).__name__, e
            )
            reply = error_reply(e)
        except Exception as e:  # noqa: BLE001 - nothing may escape the callback
            self._refusals.log(logging.ERROR, "internal", "bus: internal error answering %s", key[:200], exc_info=True)
            reply = error_reply(_InternalError(f"internal error ({type(e).__name__}); see the daemon log"))
        query.reply(query.key_expr, reply, encoding=zenoh.Encoding.APPLICATION_JSON)

    def _on_status_query(self, query: zenoh.Query) -> None:
        try:
            with self._lock:
                latest = self._latest
            if latest is None:
                query.reply_err(error_reply(BusError("no status published yet", "no_status")))
            else:
                query.reply(self.cfg.key("status"), latest, encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception:  # noqa: BLE001
            log.exception("bus: could not answer a status query")
        finally:
            _drop(query)

    def _beat(self) -> None:
        while not self._stop.wait(self.cfg.heartbeat_s):
            self._refusals.flush_due()
            with self._lock:
                latest = None if self._closed else self._latest
                if latest is not None:
                    try:
                        self._status_pub.put(latest)
                    except Exception:  # noqa: BLE001
                        log.exception("bus: heartbeat publish failed")

    # -- API -----------------------------------------------------------------------------
    def publish_status(self, status: dict) -> None:
        """Store ``status`` as the latest (answered to late joiners) and publish it."""
        data = _json(status)
        with self._lock:
            if self._closed:
                raise BusError("the bus is closed")
            self._latest = data
            self._status_pub.put(data)

    def publish_event(self, event: dict) -> None:
        data = _json(event)
        with self._lock:
            if self._closed:
                raise BusError("the bus is closed")
            self._events_pub.put(data)

    @property
    def latest_status(self) -> dict | None:
        with self._lock:
            return None if self._latest is None else json.loads(self._latest)

    def close(self) -> None:
        """Stop the heartbeat, undeclare everything, close the session. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        hb = getattr(self, "_heartbeat", None)
        if hb is not None and hb is not threading.current_thread():
            hb.join(timeout=5)
        for obj in reversed(self._declared):
            try:
                obj.undeclare()
            except Exception:  # noqa: BLE001
                log.debug("bus: undeclare failed", exc_info=True)
        self._declared.clear()
        try:
            self._session.close()
        except Exception:  # noqa: BLE001
            log.warning("bus: closing the zenoh session failed", exc_info=True)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *_exc: Any) -> None:
        self.close()


class BusClient:
    """A small client for tests and tools (a conveyor, a monitor). ``cfg`` says where
    the daemon is (``connect`` endpoints, usually ``listen=[]``) and its ``prefix``."""

    def __init__(self, cfg: BusConfig):
        self.cfg = cfg
        self._closed = False
        self._subs: list[Any] = []
        self._session = _open(cfg)

    def request(self, name: str, payload: dict | bytes | None = None, timeout_s: float = 2.0) -> dict:
        """Send command ``name`` and return the reply as a dict (``ok`` true or false);
        :class:`BusError` (code ``timeout``) when no daemon answered in ``timeout_s``."""
        data = _json(payload) if isinstance(payload, dict) else bytes(payload or b"")
        replies = self._session.get(self.cfg.key("cmd", name), payload=data, timeout=timeout_s)
        for reply in replies:
            sample = reply.ok
            # zenoh's stubs type both ok and err optional; a reply without ok carries err.
            raw = sample.payload.to_bytes() if sample is not None else reply.err.payload.to_bytes()  # type: ignore[union-attr]
            try:
                return json.loads(raw)
            except (ValueError, UnicodeDecodeError):
                if sample is None:  # zenoh's own error reply, e.g. b"Timeout"
                    code = "timeout" if raw.strip().lower() == b"timeout" else "reply_error"
                    raise BusError(f"{name}: {raw[:80].decode('utf-8', 'replace')}", code) from None
                raise BusError(f"{name}: reply is not JSON: {raw[:80]!r}", "bad_reply") from None
        raise BusError(f"{name}: no reply within {timeout_s} s (is the daemon running?)", "timeout")

    def latest_status(self, timeout_s: float = 2.0) -> dict | None:
        """The daemon's current status (from its status queryable), or None."""
        for reply in self._session.get(self.cfg.key("status"), timeout=timeout_s):
            if reply.ok is not None:
                try:
                    return json.loads(reply.ok.payload.to_bytes())
                except (ValueError, UnicodeDecodeError):
                    log.warning("bus: status reply is not JSON")
        return None

    def subscribe_status(self, callback: Callable[[dict], None]) -> Any:
        """Call ``callback(status)`` for every published status (on zenoh's dispatch
        thread: keep it quick). Undeclared on :meth:`close`."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(json.loads(sample.payload.to_bytes()))
            except Exception:  # noqa: BLE001
                log.exception("bus: status callback failed")

        sub = self._session.declare_subscriber(self.cfg.key("status"), on_sample)
        self._subs.append(sub)
        return sub

    def subscribe_events(self, callback: Callable[[dict], None]) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(json.loads(sample.payload.to_bytes()))
            except Exception:  # noqa: BLE001
                log.exception("bus: event callback failed")

        sub = self._session.declare_subscriber(self.cfg.key("events"), on_sample)
        self._subs.append(sub)
        return sub

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001
                log.debug("bus: undeclare failed", exc_info=True)
        self._subs.clear()
        try:
            self._session.close()
        except Exception:  # noqa: BLE001
            log.warning("bus: closing the zenoh session failed", exc_info=True)

    def __enter__(self) -> BusClient:
        return self

    def __exit__(self, *_exc: Any) -> None:
        self.close()
