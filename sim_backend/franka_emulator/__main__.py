"""``python -m sim_backend.franka_emulator``: the emulated Franka controller in front of a simulated cell.

Serves libfranka 0.9.2 on ``--host`` (loopback) until Ctrl-C, ``--idle-timeout`` seconds without a client, or
``--max-seconds``. With ``--control`` it reads one JSON request per line on stdin and answers one JSON line on
stdout (the tests' hooks; every answer has ``"ok"``):

- ``{"op": "state"}``: the simulated arm's ``q`` (rad), ``mode``, its executions (``completed``, ``fault_kind``,
  ``commands``), the hand's ``width_m`` and ``held``;
- ``{"op": "last_execution"}``: the path (n, 7) rad the simulated arm went through in its last motion;
- ``{"op": "delay_commands", "n": N}``: the next N commands count as late;
- ``{"op": "guide_to", "q": [7 rad], "duration_s": T}``: a person guides the arm there (smoothly, while it is
  torque controlled: panda-python's teaching mode);
- ``{"op": "hold_object", "width_m": W}``: a pod W wide appears between the fingers;
- ``{"op": "reflex_in", "after_s": S, "kind": K}``: a reflex of fault kind K (default ``collision``) S simulated
  seconds from now (in the next motion running then);
- ``{"op": "timing"}``: the state stream's rate (Hz) and the command round trips (p50, p99, max, s);
- ``{"op": "quit"}``.

The first line on stdout is ``{"ready": true, "host": ...}`` once both services listen.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from dataclasses import replace

import numpy as np
import pinocchio as pin
import trimesh

from cvfd.hal.types import FaultKind
from sim_backend.faults import FaultInjection, InjectedFault
from sim_backend.franka_emulator import EmulatorConfig, FrankaEmulator
from sim_backend.session import SimSession
from sim_backend.world import WorldObject

#: How long (s) a quit waits for a connected client to disconnect.
CLIENT_LET_GO_S = 5.0
#: The finger pads' middle, along the hand's z (m): where a held object's centre lies.
PAD_CENTRE_Z_M = 0.1034


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sim_backend.franka_emulator", description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default="127.0.0.1", help="loopback address to serve on (default 127.0.0.1)")
    p.add_argument("--seed", type=int, default=0, help="the simulated cell's seed")
    p.add_argument("--reflex-at", type=float, default=None, metavar="S", help="inject a reflex at simulated time S")
    p.add_argument("--reflex-kind", default=FaultKind.COLLISION.value, help="its kind (default collision)")
    p.add_argument("--failed-grasps", default="", metavar="N,N", help="0-based grasp calls that find nothing")
    p.add_argument("--no-lock-step", action="store_true", help="a command has one period, not up to 0.1 s")
    p.add_argument("--idle-timeout", type=float, default=60.0, help="stop after this long without a client (s)")
    p.add_argument("--max-seconds", type=float, default=3600.0, help="stop after this long in any case (s)")
    p.add_argument("--control", action="store_true", help="JSON requests on stdin (module doc)")
    return p


def _answer(session: SimSession, emulator: FrankaEmulator, request: dict) -> dict:
    op = request.get("op")
    robot, lock = session.robot, emulator.lock
    if op == "state":
        with lock:
            executions = [
                {
                    "completed": r.completed,
                    "fault_kind": getattr(r.fault, "kind", None),
                    "commands": len(r.q),
                    "contacts": [c.world_object for c in r.contacts],
                }
                for r in robot.executions
            ]
            return {
                "ok": True,
                "q": robot.state().q.tolist() if robot.mode.value != "offline" else None,
                "mode": robot.mode.value,
                "t_s": robot.clock.now_s,
                "executions": executions,
                "width_m": session.gripper.width(),
                "held": session.gripper.held_object(),
            }
    if op == "last_execution":
        with lock:
            record = robot.executions[-1]
            return {"ok": True, "q": np.asarray(record.q).tolist(), "t_start_s": record.t_start_s}
    if op == "delay_commands":
        emulator.robot.delay_commands(int(request["n"]))
        return {"ok": True}
    if op == "guide_to":
        q0, q1 = robot.state().q, np.asarray(request["q"], dtype=float)
        n = max(2, int(round(float(request.get("duration_s", 1.0)) * 1000)) + 1)
        u = np.linspace(0.0, 1.0, n)
        shape = 10 * u**3 - 15 * u**4 + 6 * u**5
        emulator.robot.guide_along(q0[None] + shape[:, None] * (q1 - q0)[None])
        return {"ok": True, "samples": n}
    if op == "hold_object":
        width = float(request["width_m"])
        with lock:
            T = robot.T_base_hand() * pin.SE3(np.eye(3), np.array([0.0, 0.0, PAD_CENTRE_Z_M]))
            name = f"pod_test{len(robot.world.objects)}"
            robot.world.add(WorldObject(name, "pod", trimesh.creation.box((0.012, width, 0.012)), T, collides=False))
        return {"ok": True, "name": name}
    if op == "reflex_in":
        with lock:
            faults = robot.faults
            at_s = robot.clock.now_s + float(request["after_s"])
            kind = FaultKind(request.get("kind", FaultKind.COLLISION.value))
            faults.config = replace(faults.config, reflex_at_s=at_s, reflex_kind=kind)
            faults.not_reached(InjectedFault(0.0, kind, "", "reflex"))  # armed afresh
        return {"ok": True, "at_s": at_s}
    if op == "timing":
        return {"ok": True, **emulator.robot.timing()}
    return {"ok": False, "error": f"unknown op {op!r}"}


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    failed = tuple(int(x) for x in args.failed_grasps.split(",") if x.strip())
    faults = FaultInjection(
        reflex_at_s=args.reflex_at, reflex_kind=FaultKind(args.reflex_kind), failed_grasp_calls=failed
    )
    session = SimSession.build(seed=args.seed, faults=faults)
    config = EmulatorConfig(host=args.host, lock_step=not args.no_lock_step, idle_timeout_s=args.idle_timeout)
    with FrankaEmulator.of_session(session, config, farmer_seed=args.seed) as emulator:
        print(json.dumps({"ready": True, "host": args.host}), flush=True)
        quit_ = threading.Event()
        if args.control:

            def serve_control() -> None:
                for line in sys.stdin:
                    if not line.strip():
                        continue
                    try:
                        request = json.loads(line)
                        if request.get("op") == "quit":
                            print(json.dumps({"ok": True}), flush=True)
                            break
                        answer = _answer(session, emulator, request)
                    except Exception as e:  # noqa: BLE001 - a bad request must not stop the controller
                        answer = {"ok": False, "error": f"{type(e).__name__}: {e}"}
                    print(json.dumps(answer), flush=True)
                quit_.set()

            threading.Thread(target=serve_control, name="emulator-control", daemon=True).start()
        deadline = time.monotonic() + args.max_seconds
        while not quit_.is_set() and not emulator.robot.closed and time.monotonic() < deadline:
            quit_.wait(0.1)
        # A client still connected gets a moment to let go: libfranka aborts its process when the
        # controller vanishes under some of its connections.
        let_go = time.monotonic() + CLIENT_LET_GO_S
        while emulator.robot.connected and time.monotonic() < let_go:
            time.sleep(0.05)
    return 0


if __name__ == "__main__":
    sys.exit(main())
