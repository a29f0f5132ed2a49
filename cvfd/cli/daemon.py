"""The daemon's commands: ``cvfd run``, ``cvfd teach``, ``cvfd demo list|show|activate``.

``cvfd run`` is the service: it builds the configured devices and serves until SIGTERM
or SIGINT. ``cvfd teach`` talks to a running daemon over Zenoh like any other client;
``cvfd demo ...`` reads and changes the store directly (SQLite in WAL mode lets it do
so while the daemon runs; the daemon reads the active demonstration at every panel).
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
import time

from cvfd.cli.args import bus_client, load_args_config, parse_slot, setup_logging
from cvfd.errors import DataError

log = logging.getLogger("cvfd")


def cmd_run(args) -> int:
    """The daemon, in the foreground, until SIGTERM / SIGINT."""
    from cvfd.wiring.workstation import build_workstation

    fmt = setup_logging(args.verbose)
    cfg = load_args_config(args)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    ws = build_workstation(cfg)
    ws.start()  # closes what it opened and raises if it fails: no half-started daemon
    log.info(
        "cvfd daemon up (%s): prefix %s, listening on %s, store %s, speed factor %g (log format %s)",
        ws.machine.state,
        cfg.zenoh.prefix,
        cfg.zenoh.listen or cfg.zenoh.router_endpoints,
        cfg.daemon.store_path,
        cfg.time_scaling.speed_factor,
        fmt,
    )
    try:
        while not stop.wait(0.5):
            pass
    finally:
        log.info("cvfd daemon stopping")
        ws.close()
    return 0


def cmd_teach(args) -> int:
    """Teach mode through the running daemon: start, guide, stop, save."""
    slot = parse_slot(args.slot)
    events: list[dict] = []
    with bus_client(args) as client:
        client.subscribe_events(events.append)
        reply = client.request(
            "teach_start",
            {"task": args.task, "panel_id": args.panel, "spec": args.spec, "slot": list(slot)},
            timeout_s=5.0,
        )
        if not reply.get("ok"):
            raise DataError(f"the daemon refused teach_start: {reply['error']['message']}")
        print(f"teach mode: {reply.get('note', '')}")
        deadline = time.monotonic() + args.timeout
        if sys.stdin.isatty() and not args.no_wait_key:
            input("Guide the arm by hand through the task; press Enter when done. ")
        else:
            while time.monotonic() < deadline:  # the simulated farmer: wait until it is done
                status = client.latest_status(timeout_s=1.0) or {}
                if (status.get("teach") or {}).get("phase") == "guided" or status.get("state") != "teaching":
                    break
                time.sleep(0.1)
        client.request("teach_stop", {}, timeout_s=5.0)
        while time.monotonic() < deadline:
            done = [e for e in events if e.get("event") in ("demonstration_saved", "teach_failed")]
            if done:
                e = done[0]
                if e["event"] == "teach_failed":
                    raise DataError(f"teaching failed: {e.get('reason')}")
                print(
                    f"demonstration {e['demonstration_id']} saved and active: {e['path']} "
                    f"({e['duration_s']:.1f} s, {e['segments']} screw segments)"
                )
                return 0
            time.sleep(0.1)
    raise DataError(f"no demonstration_saved event within {args.timeout:.0f} s")


def _store(args):
    from cvfd.daemon.store import Store

    return Store(load_args_config(args).daemon.store_path)


def demonstration_path(args, demonstration_id: int) -> str:
    """The file of registered demonstration ``demonstration_id``; DataError if unknown."""
    with _store(args) as store:
        record = next((r for r in store.demonstrations() if r.id == demonstration_id), None)
    if record is None:
        raise DataError(f"no demonstration {demonstration_id} in the store (cvfd demo list shows them)")
    return record.path


def cmd_demo_list(args) -> int:
    with _store(args) as store:
        records = store.demonstrations(args.kind)
    if not records:
        print("no demonstrations registered (cvfd teach transplant|harvest makes one)")
        return 0
    print(f"{'id':>4} {'kind':<10} {'active':<6} {'created':<19} path")
    for r in records:
        created = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(r.created_at))
        print(f"{r.id:>4} {r.kind:<10} {'yes' if r.active else '':<6} {created:<19} {r.path}")
    return 0


def cmd_demo_show(args) -> int:
    from cvfd.skill.demo_io import read_demonstration
    from cvfd.skill.skill import learn_skill

    with _store(args) as store:
        record = next((r for r in store.demonstrations() if r.id == args.id), None)
        tasks = [t for t in store.tasks() if t.demonstration_id == args.id]
    if record is None:
        raise DataError(f"no demonstration {args.id} in the store (cvfd demo list shows them)")
    demo = read_demonstration(record.path)
    skill = learn_skill(demo, load_args_config(args).skill)
    ok = sum(t.status == "succeeded" for t in tasks)
    print(f"demonstration {record.id}: {record.kind}{' (active)' if record.active else ''}, {record.path}")
    print(
        f"  {demo.n_samples} samples over {demo.duration:.1f} s; objects {demo.task.names}; "
        f"{skill.segmentation.n_segments} screw segments; gripper "
        + ", ".join(f"{e.action.value}@{demo.t[e.index]:.1f}s" for e in skill.events)
    )
    print(f"  used by {len(tasks)} task(s), {ok} succeeded")
    return 0


def cmd_demo_activate(args) -> int:
    demonstration_path(args, args.id)  # a typed error for an unknown id
    with _store(args) as store:
        store.activate_demonstration(args.id, alongside=args.alongside)
        kind = next(r.kind for r in store.demonstrations() if r.id == args.id)
        active = [r.id for r in store.active_demonstrations(kind)]
    if len(active) == 1:
        print(f"demonstration {args.id} is now the active {kind} demonstration")
    else:
        print(
            f"the active {kind} demonstrations are now {', '.join(str(i) for i in active)}: each slot is "
            "planned with the one taught nearest to it first"
        )
    return 0


def cmd_demo_deactivate(args) -> int:
    demonstration_path(args, args.id)
    with _store(args) as store:
        kind = next(r.kind for r in store.demonstrations() if r.id == args.id)
        store.deactivate_demonstration(args.id)
        active = [r.id for r in store.active_demonstrations(kind)]
    left = ", ".join(str(i) for i in active) if active else "none (teach one, or activate a registered one)"
    print(f"demonstration {args.id} is no longer active; active {kind} demonstrations: {left}")
    return 0


def _panel_spec(cfg, spec: str):
    """A panel spec by file path or by the name the daemon resolves (``[daemon]``)."""
    from pathlib import Path

    from cvfd.cell.panel import load_panel_spec

    path = Path(spec)
    if path.suffix != ".toml" and not path.exists():
        path = cfg.daemon.panel_spec_path(spec)
    return load_panel_spec(path)


def cmd_panel_check(args) -> int:
    """The reachability map of a panel spec with the active (or the named) demonstrations."""
    import json

    from cvfd.daemon.store import TASK_KINDS
    from cvfd.daemon.task_planning import TaughtSkill, reachability_map, render_map, taught_skill
    from cvfd.skill.demo_io import read_demonstration

    cfg = load_args_config(args)
    spec = _panel_spec(cfg, args.spec)
    with _store(args) as store:
        records = store.demonstrations()
        if args.demo:
            chosen = []
            for demo_id in args.demo:
                record = next((r for r in records if r.id == demo_id), None)
                if record is None:
                    raise DataError(f"no demonstration {demo_id} in the store (cvfd demo list shows them)")
                chosen.append(record)
        else:
            chosen = [r for k in TASK_KINDS for r in store.active_demonstrations(k)]
    if args.kind:
        chosen = [r for r in chosen if r.kind == args.kind]
    if not chosen:
        raise DataError(
            "no demonstration to check: teach one (cvfd teach transplant|harvest), or name one with "
            "--demo ID (cvfd demo list)"
        )
    skills: dict[str, list[TaughtSkill]] = {}
    for r in chosen:
        skills.setdefault(r.kind, []).append(taught_skill(r.id, read_demonstration(r.path), cfg.skill))
    reach = reachability_map(spec, skills, cfg)
    if args.json:
        print(json.dumps({"panel": spec.name, "slots": [r.to_json() for r in reach]}, indent=1))
    else:
        print(render_map(spec, reach))
    return 0 if all(r.plannable for r in reach) else 1


def _reply(reply: dict, what: str) -> dict:
    if not reply.get("ok"):
        raise DataError(f"the daemon refused {what}: {reply['error']['message']}")
    return reply


def cmd_slot_list(args) -> int:
    """The panel's slots as the running daemon knows them (state, note, fit quality)."""
    with bus_client(args) as client:
        reply = _reply(client.request("slot_registry", {"panel_id": args.panel}, timeout_s=5.0), "slot_registry")
    slots = [s for s in reply["slots"] if not args.attention or s["state"] == "needs_attention"]
    print(
        f"panel {reply['panel_id']} ({reply['spec']}): {len(reply['slots'])} slot(s)"
        + (f", {len(slots)} need attention" if args.attention else "")
    )
    for s in slots:
        quality = "" if s["quality"] is None else f"{s['quality']:.2f}"
        print(f"  {s['slot'][0]},{s['slot'][1]:<4} {s['state']:<16} {quality:>5}  {s.get('note') or ''}")
    return 0


def cmd_slot_clear(args) -> int:
    """Tell the daemon what a slot that needed attention now is, after mending it."""
    payload = {"panel_id": args.panel, "slot": list(parse_slot(args.slot)), "state": args.state}
    if args.note:
        payload["note"] = args.note
    with bus_client(args) as client:
        reply = _reply(client.request("slot_clear", payload, timeout_s=5.0), "slot_clear")
    print(
        f"slot {reply['slot'][0]},{reply['slot'][1]} of panel {reply['panel_id']} is now {reply['state']} "
        f"({reply['note']})"
    )
    return 0


def cmd_monitor(args) -> int:
    from cvfd.cli.monitor import main

    return main(args)


def add_commands(sub, demo_sub) -> None:
    """Add ``run``, ``teach``, ``monitor``, ``slot list|clear``, ``panel check`` to the top-level
    subparsers and ``list``, ``show``, ``activate`` to ``cvfd demo``."""
    r = sub.add_parser(
        "run",
        help="the workstation daemon (foreground; systemd runs it as a service)",
        description="Serves the conveyor and the farmer over Zenoh: panel jobs, teach mode, "
        "status. Logs to stderr (journald's format under systemd). Stops on SIGTERM/SIGINT.",
    )
    r.add_argument("--verbose", action="store_true", help="debug logging")
    r.set_defaults(func=cmd_run)

    t = sub.add_parser(
        "teach",
        help="teach a task through the running daemon (guiding mode)",
        description="cvfd first looks at the slot (transplant), then switches the arm to guiding; "
        "the farmer shows the task; the demonstration is saved and becomes the active one.",
    )
    t.add_argument("task", choices=["transplant", "harvest"])
    t.add_argument("--panel", required=True, help="id of the panel at the workstation")
    t.add_argument("--spec", default="default", help="its panel spec name (default: default)")
    t.add_argument("--slot", required=True, help="TUBE,SLOT the farmer works on")
    t.add_argument("--connect", action="append", help="daemon endpoint (default: the config's)")
    t.add_argument("--timeout", type=float, default=300.0, help="give up after this many seconds")
    t.add_argument("--no-wait-key", action="store_true", help="do not wait for Enter (simulator)")
    t.set_defaults(func=cmd_teach)

    m = sub.add_parser("monitor", help="live view of workstations' status over Zenoh (what the farmer sees)")
    from cvfd.cli.monitor import add_arguments

    add_arguments(m)
    m.set_defaults(func=cmd_monitor)

    sl = sub.add_parser(
        "slot",
        help="the slots of a panel through the running daemon: list them, clear one that needs attention",
        description="A task whose outcome cvfd saw fail (a pod on the rim, "
        "a slot not emptied, nothing to see) leaves its slot needing attention: no task begins "
        "on it until the farmer has looked, mended it and said what it now is.",
    )
    slsub = sl.add_subparsers(dest="slot_command", required=True, metavar="ACTION")
    ls = slsub.add_parser("list", help="every slot of a panel: state, fit quality, note")
    ls.add_argument("--panel", required=True, help="panel id")
    ls.add_argument("--attention", action="store_true", help="only the slots that need attention")
    ls.add_argument("--connect", action="append", help="daemon endpoint (default: the config's)")
    ls.set_defaults(func=cmd_slot_list)
    cl = slsub.add_parser("clear", help="after mending a slot: say what it now is")
    cl.add_argument("--panel", required=True, help="panel id")
    cl.add_argument("--slot", required=True, help="TUBE,SLOT")
    cl.add_argument(
        "--state",
        required=True,
        choices=["empty", "planted", "harvested"],
        help="what the slot now is: empty (pod taken out), planted (pod pushed into its seat), harvested",
    )
    cl.add_argument("--note", help="what was found and done (kept in the slot's history)")
    cl.add_argument("--connect", action="append", help="daemon endpoint (default: the config's)")
    cl.set_defaults(func=cmd_slot_clear)

    pn = sub.add_parser("panel", help="what the demonstrations can do on a panel spec, before the panel arrives")
    pnsub = pn.add_subparsers(dest="panel_command", required=True, metavar="ACTION")
    pk = pnsub.add_parser(
        "check",
        help="reachability map: which slots the active demonstrations serve",
        description="Plans every slot of SPEC at its nominal pose from the ready pose with "
        "the active transplant and harvest demonstrations (or the ones named; several of a kind: "
        "the one taught nearest to the slot first), exactly as a job plans them, and prints the map with each refusal's reason. Exit 1 if any slot is not "
        "served: teach a second demonstration nearer to those slots.",
    )
    pk.add_argument("spec", help="panel spec file, or a name the daemon resolves ([daemon] panels_dir)")
    pk.add_argument(
        "--demo",
        type=int,
        action="append",
        help="check this registered demonstration instead of the active ones (repeatable)",
    )
    pk.add_argument("--kind", choices=["transplant", "harvest"], help="only this task kind")
    pk.add_argument("--json", action="store_true", help="machine-readable map")
    pk.set_defaults(func=cmd_panel_check)

    dl = demo_sub.add_parser("list", help="registered demonstrations (from the store)")
    dl.add_argument("--kind", choices=["transplant", "harvest"])
    dl.set_defaults(func=cmd_demo_list)
    dsh = demo_sub.add_parser("show", help="one registered demonstration: file, segments, tasks that used it")
    dsh.add_argument("id", type=int)
    dsh.set_defaults(func=cmd_demo_show)
    da = demo_sub.add_parser("activate", help="make a registered demonstration the active one of its kind")
    da.add_argument("id", type=int)
    da.add_argument(
        "--alongside",
        action="store_true",
        help="keep the kind's other active demonstrations: a job plans each slot with the one taught "
        "nearest to it first, then the others (e.g. one taught high, one low)",
    )
    da.set_defaults(func=cmd_demo_activate)
    dd = demo_sub.add_parser("deactivate", help="take a demonstration out of the active ones (it stays registered)")
    dd.add_argument("id", type=int)
    dd.set_defaults(func=cmd_demo_deactivate)


__all__ = ["add_commands"]
