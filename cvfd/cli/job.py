"""``cvfd job``: every command of the bus protocol (``docs/protocol.md``) from the shell.

What a conveyor's PLC gateway or an integrator sends, without writing a Zenoh client::

    cvfd job arrive --panel P1 --spec default --job transplant [--slots 0,1 2,3]
    cvfd job pause | resume | abort | reset | recover | tray-refilled | teach-stop
    cvfd job estop [--reason TEXT]
    cvfd job status | health
    cvfd job slots P1
    cvfd job clear --panel P1 --slot 1,2 --state empty [--note TEXT]
    cvfd job teach-start --task transplant --panel P1 --spec default --slot 1,2
    cvfd job demonstrations | activate ID [--alongside]
    cvfd job tasks [--panel P1] [--limit N]
    cvfd job evidence TASK_ID [-o FOLDER]     (the task's pictures, as JPEG files)
    cvfd job events [--follow] [--count N]   (JSON lines)
    cvfd job schema [-o FILE]                 (the protocol as JSON Schema; no daemon needed)

Every command takes ``--connect ENDPOINT`` (default: the configuration's), ``--prefix``
(the workstation's key prefix, default the configuration's), ``--timeout`` (s) and
``--json`` (the daemon's whole reply on stdout). Exit status: :data:`EXIT_OK` the daemon
accepted, :data:`EXIT_REFUSED` it refused (or the arguments were bad: the message says
which), :data:`EXIT_NO_ANSWER` no daemon answered; 2 for bad usage (argparse).
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time
from pathlib import Path
from typing import Any

from cvfd.bus.protocol import CLEARED, JOBS, NO_FIELDS
from cvfd.cli.args import EXIT_ERROR, bus_client, parse_slot

EXIT_OK = 0
#: The daemon refused the command (its error code and message on stderr).
EXIT_REFUSED = EXIT_ERROR
#: No daemon answered within ``--timeout``.
EXIT_NO_ANSWER = 4

#: The commands without fields: CLI name (dashes) -> protocol name (underscores).
PLAIN = {name.replace("_", "-"): name for name in NO_FIELDS}


def _payload(args: argparse.Namespace) -> tuple[str, dict[str, Any]]:
    """The protocol command and its payload for the parsed arguments (typed
    :class:`~cvfd.errors.DataError` for a bad ``--slot``)."""
    what = args.job_command
    if what in PLAIN:
        return PLAIN[what], {}
    if what == "arrive":
        slots: Any = "all" if not args.slots else [list(parse_slot(s)) for s in args.slots]
        return "panel_arrival", {"panel_id": args.panel, "spec": args.spec, "job": args.job, "slots": slots}
    if what == "estop":
        return "estop", {} if args.reason is None else {"reason": args.reason}
    if what == "slots":
        return "slot_registry", {"panel_id": args.panel}
    if what == "clear":
        doc = {"panel_id": args.panel, "slot": list(parse_slot(args.slot)), "state": args.state}
        return "slot_clear", doc if args.note is None else {**doc, "note": args.note}
    if what == "activate":
        doc = {"demonstration_id": args.demonstration_id}
        return "demonstration_activate", {**doc, "alongside": True} if args.alongside else doc
    if what == "tasks":
        doc = {"limit": args.limit}
        return "tasks", doc if args.panel is None else {**doc, "panel_id": args.panel}
    if what == "evidence":
        return "task_evidence", {"task_id": args.task_id}
    assert what == "teach-start", what
    return "teach_start", {
        "task": args.task,
        "panel_id": args.panel,
        "spec": args.spec,
        "slot": list(parse_slot(args.slot)),
    }


def _summary(name: str, reply: dict) -> str:
    """One line for a person: what the daemon says it did."""
    if name == "status":
        s = reply["status"]
        progress = s.get("progress") or {}
        job = (
            f", panel {s['panel']} ({s['job']}) {progress.get('done', 0)}/{progress.get('total', 0)}"
            if s.get("panel")
            else ""
        )
        return f"{s['state']}{job}" + (f"; last error: {s['last_error']}" if s.get("last_error") else "")
    if name == "slot_registry":
        rows = [f"  {r['slot'][0]},{r['slot'][1]:<4} {r['state']}" for r in reply["slots"]]
        return "\n".join([f"panel {reply['panel_id']} ({reply['spec']}): {len(rows)} slot(s)", *rows])
    if name == "demonstrations":
        rows = [
            f"  {d['demonstration_id']:>4} {d['kind']:<10} {'active' if d['active'] else '      '} "
            f"{time.strftime('%Y-%m-%d %H:%M', time.localtime(d['created_at']))} {d['file']}"
            for d in reply["demonstrations"]
        ]
        return "\n".join([f"{len(rows)} demonstration(s)", *rows])
    if name == "tasks":
        rows = [
            f"  {r['task_id']:>6} {r['panel_id']} {r['slot'][0]},{r['slot'][1]:<3} {r['kind']:<10} {r['status']:<9} "
            f"{r['verdict'] or '-':<14} {r['metrics'].get('cycle_s', float('nan')):5.1f} s"
            for r in reply["tasks"]
        ]
        return "\n".join([f"{len(rows)} task(s), newest first", *rows])
    shown = {k: v for k, v in reply.items() if k != "ok"}
    state, note = shown.pop("state", None), shown.pop("note", None)
    parts = [p for p in (state, note) if p] + [f"{k} {json.dumps(v)}" for k, v in shown.items()]
    return "; ".join(parts) or "ok"


def cmd_job(args: argparse.Namespace) -> int:
    """Send one command, print the reply; the exit status says how it went."""
    from cvfd.bus.transport import BusError

    if args.job_command == "events":
        return _events(args)
    if args.job_command == "schema":
        return _schema(args)
    name, payload = _payload(args)
    try:
        with bus_client(args) as client:
            reply = client.request(name, payload, timeout_s=args.timeout)
    except BusError as e:
        print(f"cvfd job: {name}: no daemon answered ({e})", file=sys.stderr)
        return EXIT_NO_ANSWER
    if args.json:
        print(json.dumps(reply, indent=2))
    if not reply.get("ok"):
        error = reply.get("error", {})
        print(f"cvfd job: {name} refused ({error.get('code')}): {error.get('message')}", file=sys.stderr)
        return EXIT_REFUSED
    if name == "task_evidence":
        return _write_evidence(args, reply)
    if not args.json:
        print(_summary(name, reply))
    return EXIT_OK


def _write_evidence(args: argparse.Namespace, reply: dict) -> int:
    """The pictures of a ``task_evidence`` reply as files in ``--output`` (default .)."""
    import base64

    folder = args.output or Path(".")
    folder.mkdir(parents=True, exist_ok=True)
    for image in reply["images"]:
        path = folder / Path(image["file"]).name
        path.write_bytes(base64.b64decode(image["data_base64"]))
        if not args.json:
            print(f"{image['role']}: {path}")
    if not args.json and not reply["images"]:
        print(f"task {reply['task_id']} has no evidence pictures")
    for name in reply["missing"]:
        print(f"cvfd job: {name}: gone from the daemon's disk", file=sys.stderr)
    return EXIT_OK


def _schema(args: argparse.Namespace) -> int:
    """The protocol's JSON Schema (:func:`cvfd.bus.protocol.json_schema`) on stdout or
    into ``--output``."""
    from cvfd.bus.protocol import json_schema

    text = json.dumps(json_schema(), indent=2) + "\n"
    if args.output is None:
        sys.stdout.write(text)
    else:
        args.output.write_text(text)
        print(f"wrote {args.output}")
    return EXIT_OK


def _events(args: argparse.Namespace) -> int:
    """Print the workstation's events as JSON lines: ``--count`` of them, or what comes
    within ``--timeout`` seconds, or (``--follow``) until interrupted."""
    got: queue.Queue[dict] = queue.Queue()
    printed = 0
    deadline = None if args.follow else time.monotonic() + args.timeout
    with bus_client(args) as client:
        client.subscribe_events(got.put)
        try:
            while args.count is None or printed < args.count:
                wait = 0.5 if deadline is None else deadline - time.monotonic()
                if wait <= 0:
                    break
                try:
                    event = got.get(timeout=min(wait, 0.5))
                except queue.Empty:
                    continue
                print(json.dumps(event), flush=True)
                printed += 1
        except KeyboardInterrupt:
            pass
    return EXIT_OK


def add_job_command(sub: argparse._SubParsersAction) -> None:
    """The ``job`` subcommand and its commands."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="the daemon's (or the router's) endpoint, e.g. tcp/10.0.0.5:7447 (default: the config's)",
    )
    common.add_argument("--prefix", default=None, help="the workstation's key prefix (default: the config's)")
    common.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the reply (default 5)")
    common.add_argument("--json", action="store_true", help="print the daemon's whole reply as JSON")
    j = sub.add_parser(
        "job",
        help="send a command to a running workstation (the conveyor's and integrator's CLI)",
        description="Every command of docs/protocol.md. Exit status: 0 accepted, 3 refused (the "
        "daemon's error code and message on stderr), 4 no daemon answered.",
    )
    jsub = j.add_subparsers(dest="job_command", required=True, metavar="COMMAND")
    a = jsub.add_parser("arrive", parents=[common], help="a panel arrives: plant or harvest its slots")
    a.add_argument("--panel", required=True, help="the panel's id (1-64 of A-Z a-z 0-9 . _ -)")
    a.add_argument("--spec", required=True, help="its panel spec's name")
    a.add_argument("--job", required=True, choices=JOBS)
    a.add_argument("--slots", nargs="+", metavar="TUBE,SLOT", help="the slots to work (default: all)")
    for name in PLAIN:
        jsub.add_parser(name, parents=[common], help=f"the protocol's {PLAIN[name]}")
    e = jsub.add_parser(
        "estop", parents=[common], help="software e-stop (the cell's hardware e-stop is the safety-rated one)"
    )
    e.add_argument("--reason", default=None)
    s = jsub.add_parser("slots", parents=[common], help="a panel's slots as the daemon knows them")
    s.add_argument("panel")
    c = jsub.add_parser("clear", parents=[common], help="after mending a slot that needed attention: what it now is")
    c.add_argument("--panel", required=True)
    c.add_argument("--slot", required=True, metavar="TUBE,SLOT")
    c.add_argument("--state", required=True, choices=CLEARED)
    c.add_argument("--note", default=None)
    t = jsub.add_parser("teach-start", parents=[common], help="start teach mode on a slot of the panel at the cell")
    t.add_argument("--task", required=True, choices=JOBS)
    t.add_argument("--panel", required=True)
    t.add_argument("--spec", required=True)
    t.add_argument("--slot", required=True, metavar="TUBE,SLOT")
    act = jsub.add_parser("activate", parents=[common], help="make a registered demonstration the active one")
    act.add_argument("demonstration_id", type=int, metavar="ID")
    act.add_argument("--alongside", action="store_true", help="one more active demonstration, not instead")
    ts = jsub.add_parser("tasks", parents=[common], help="the task history, the newest first")
    ts.add_argument("--panel", default=None)
    ts.add_argument("--limit", type=int, default=20)
    evi = jsub.add_parser("evidence", parents=[common], help="a task's pictures (the fit, the look after)")
    evi.add_argument("task_id", type=int, metavar="TASK_ID")
    evi.add_argument("-o", "--output", type=Path, default=None, help="folder for the JPEG files (default .)")
    ev = jsub.add_parser("events", parents=[common], help="the workstation's events as JSON lines")
    ev.add_argument("--follow", action="store_true", help="until interrupted (else --timeout seconds)")
    ev.add_argument("--count", type=int, default=None, help="stop after N events")
    sc = jsub.add_parser("schema", help="the protocol as JSON Schema (docs/protocol.schema.json)")
    sc.add_argument("-o", "--output", type=Path, default=None, help="write it to this file")
    j.set_defaults(func=cmd_job)
