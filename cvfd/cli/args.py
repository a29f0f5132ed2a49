"""What every command shares: the exit status of a typed error, the configuration the
``--config`` option names, JSON on stdout, ``TUBE,SLOT`` arguments, the log setup."""

from __future__ import annotations

import json
import logging
import sys
from typing import Any

from cvfd.errors import DataError

#: Exit status of a command that failed with a typed error (bad usage exits with 2).
EXIT_ERROR = 3


def load_args_config(args: Any):
    """The :class:`~cvfd.daemon.settings.CvfdConfig` that ``args.config`` names (the
    shipped default where it names none)."""
    from cvfd.config import load_config

    return load_config(args.config)


def print_json(obj: Any) -> None:
    """``obj`` as indented JSON on stdout."""
    json.dump(obj, sys.stdout, indent=2)
    sys.stdout.write("\n")


def parse_slot(text: str) -> tuple[int, int]:
    """``"TUBE,SLOT"`` -> (tube, slot); a :class:`~cvfd.errors.DataError` naming
    ``--slot`` otherwise."""
    try:
        tube, slot = (int(v) for v in text.split(","))
    except ValueError as e:
        raise DataError(f"--slot: expected TUBE,SLOT (two integers), got {text!r}") from e
    return tube, slot


def setup_logging(verbose: bool = False) -> str:
    """cvfd's log handler (journal or plain, :func:`cvfd.logs.setup_logging`) at INFO
    (DEBUG when ``verbose``); the chosen format's name."""
    from cvfd.logs import setup_logging as setup

    chosen = setup("DEBUG" if verbose else "INFO")
    logging.getLogger("transitions").setLevel(logging.WARNING)
    return chosen


def bus_client(args: Any):
    """A :class:`~cvfd.bus.transport.BusClient` to the daemon ``args`` name: ``--connect``
    endpoints (default: the configuration's listen and router endpoints), ``--prefix``
    where the command has it (default: the configuration's), the configuration's TLS."""
    from cvfd.bus.transport import BusClient, BusConfig

    cfg = load_args_config(args).zenoh
    endpoints = list(getattr(args, "connect", None) or []) or list(cfg.listen) + list(cfg.router_endpoints)
    return BusClient(
        BusConfig(
            prefix=getattr(args, "prefix", None) or cfg.prefix,
            listen=[],
            connect=endpoints,
            tls_root_ca=cfg.tls_root_ca,
            tls_cert=cfg.tls_cert,
            tls_key=cfg.tls_key,
        )
    )
