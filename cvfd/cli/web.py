"""``cvfd web``: serve the farmer's dashboard (:mod:`cvfd.web`).

    cvfd web [--config config/web.toml] [--host H] [--port P] [--connect EP ...] [--key K ...]

The options override the ``[web]`` table of ``--config`` (see ``config/web.toml``).
"""

from __future__ import annotations

import argparse
import logging


def add_web_command(sub: argparse._SubParsersAction) -> None:
    w = sub.add_parser(
        "web",
        help="the farmer's dashboard in a browser (live status, panels, evidence, actions)",
        description="Watches the workstations over Zenoh like cvfd monitor and serves a web page. "
        "Actions (pause, resume, abort, clear a slot, activate a demonstration) need the login "
        "token of [web] token_file; without one the page is read-only. It has no e-stop: the "
        "cell's e-stop is the hardware one.",
    )
    w.add_argument("--config", default=None, help="TOML file with a [web] table (config/web.toml)")
    w.add_argument("--host", default=None, help="listen address (default 127.0.0.1)")
    w.add_argument("--port", type=int, default=None, help="listen port (default 8080)")
    w.add_argument("--connect", action="append", metavar="ENDPOINT", help="zenoh endpoint(s): router or daemons")
    w.add_argument("--key", action="append", metavar="PREFIX_OR_PATTERN", help="workstations (default cvf/**)")
    w.add_argument("--token-file", default=None, help="file whose first line is the login token")
    w.set_defaults(func=cmd_web)


def cmd_web(args: argparse.Namespace) -> int:
    from cvfd.web import Dashboard, load_web_config

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    config = load_web_config(
        args.config,
        host=args.host,
        port=args.port,
        connect=args.connect,
        key=args.key,
        token_file=args.token_file,
    )
    dashboard = Dashboard(config)
    mode = "actions need the token" if config.login_token() else "read-only (no token configured)"
    print(f"cvfd web: {dashboard.url} watching {config.watch().describe()}; {mode}", flush=True)
    try:
        dashboard.run()
    except KeyboardInterrupt:
        pass
    return 0
