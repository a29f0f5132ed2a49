"""``cvfd web``'s options (:class:`WebConfig`), from the ``[web]`` table of a TOML file
(``config/web.toml`` documents them) and the command line.

The login token is the only secret: give it in a file only the dashboard's user reads
(``token_file``, one line) or inline (``token``, for a test bench). Without either the
dashboard is read-only: every action is refused with a message that says how to enable
them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

from cvfd.errors import ConfigError
from cvfd.typed_config import build_section, read_toml
from cvfd.watch.session import DEFAULT_ENDPOINT, DEFAULT_KEY, MonitorConfig

#: Shortest login token accepted (characters): a guessable one is refused at start-up.
MIN_TOKEN_CHARS = 12


@dataclass(frozen=True)
class WebConfig:
    """Where the dashboard listens, what it watches, who may act.

    ``host``/``port``: the HTTP listen address (default loopback only: put a TLS reverse
    proxy in front for the farm's network). ``key``: workstation prefixes or patterns
    (``cvf/**``: every workstation, found by liveliness). ``connect``: Zenoh endpoints
    (the farm's router or the daemons). ``stale_after_s``: a workstation without status
    this long is shown silent. ``token``/``token_file``: the login token (one of them;
    none: read-only). ``session_s``: how long a login lasts. ``tls_*``: as in
    :class:`~cvfd.watch.session.MonitorConfig`."""

    host: str = "127.0.0.1"
    port: int = 8080
    key: list[str] = field(default_factory=lambda: [DEFAULT_KEY])
    connect: list[str] = field(default_factory=lambda: [DEFAULT_ENDPOINT])
    stale_after_s: float = 5.0
    token: str | None = None
    token_file: str | None = None
    session_s: float = 12 * 3600.0
    tls_root_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not self.host.strip():
            raise ConfigError(f"web host: expected an address such as '127.0.0.1', got {self.host!r}")
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ConfigError(f"web port: expected 0..65535 (0: any free port), got {self.port!r}")
        if self.token is not None and self.token_file is not None:
            raise ConfigError("web: give the login token either inline (token) or in a file (token_file), not both")
        if isinstance(self.session_s, bool) or not isinstance(self.session_s, (int, float)) or self.session_s <= 0:
            raise ConfigError(f"web session_s: expected seconds > 0, got {self.session_s!r}")
        self.login_token()  # a token that is too short or unreadable fails at start-up
        self.watch()

    def watch(self) -> MonitorConfig:
        """The :class:`MonitorConfig` of what the dashboard watches (checked)."""
        return MonitorConfig(
            key_expr=list(self.key),
            connect=list(self.connect),
            stale_after_s=self.stale_after_s,
            tls_root_ca=self.tls_root_ca,
            tls_cert=self.tls_cert,
            tls_key=self.tls_key,
        )

    def login_token(self) -> str | None:
        """The login token (from ``token`` or the first line of ``token_file``), or None:
        read-only. A :class:`ConfigError` for a missing file or a short token."""
        token = self.token
        if self.token_file is not None:
            try:
                token = Path(self.token_file).read_text().strip().splitlines()[0].strip()
            except (OSError, IndexError, UnicodeDecodeError) as e:
                raise ConfigError(f"web token_file {self.token_file}: cannot read a token from it ({e})") from None
        if token is not None and len(token) < MIN_TOKEN_CHARS:
            raise ConfigError(
                f"web token: at least {MIN_TOKEN_CHARS} characters (e.g. python3 -c 'import secrets; "
                f"print(secrets.token_urlsafe(24))'), got {len(token)}"
            )
        return token


def load_web_config(path: str | os.PathLike | None = None, **overrides) -> WebConfig:
    """:class:`WebConfig` from the ``[web]`` table of ``path`` (None: the defaults), then
    the ``overrides`` that are not None (the command line's)."""
    cfg = WebConfig()
    if path is not None:
        doc = read_toml(Path(path), "web configuration")
        unknown = sorted(set(doc) - {"web"})
        if unknown:
            raise ConfigError(f"{path}: unknown section(s) {unknown}; the dashboard reads [web] only")
        cfg = build_section(WebConfig, doc.get("web", {}), f"{path}: [web]")
    given = {k: v for k, v in overrides.items() if v is not None}
    try:
        return replace(cfg, **given)
    except TypeError as e:
        raise ConfigError(f"web: {e}") from None
