"""``cvfd sim``: the daemon on the simulated workstation, driven over Zenoh.

The daemon (:class:`cvfd.daemon.workstation.Workstation`) runs on the simulated Panda,
hand and D415 exactly as it runs on a real cell; a simulated conveyor talks to it over
Zenoh like the real one (``docs/protocol.md``). The run:

1. if the store has no transplant demonstration, the simulated farmer teaches one
   (cvfd looks at the slot first, then guiding mode records the farmer's motion);
2. the conveyor brings panel P1: the daemon transplants every reachable empty slot
   (look, estimate, plan, execute, log) and releases the panel (``panel_done``);
3. the plants grow; the panel comes back (re-docked); if there is no harvest
   demonstration the farmer teaches one on a planted slot; the daemon harvests the rest;
4. a per-slot table: the daemon's outcome and reason beside the simulator's verdict,
   the slot-pose error against ground truth, planning and motion time; a summary with
   where the time goes and the throughput it implies.

Exit status 1 if anything failed unexpectedly: a task the judge failed, a task whose
observed outcome was not a success (whatever the judge says), an operator intervention,
or a slot skipped for a reason other than being out of the arm's reach.

The panel is ``config/panels/default.toml`` unless a spec file is given (``--panel FILE``,
or ``hal.sim_panel_spec``): the simulated world then holds that spec, the daemon resolves
it from the file's folder (``daemon.panels_dir``) and the conveyor announces it by the
file's name (its stem).
"""

from __future__ import annotations

import json
import shutil
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from cvfd.config import CvfdConfig
from cvfd.errors import ConfigError

SPEC = "default"
PANEL = "P1"
#: Where the farmer teaches on the default panel; on a spec without this slot, the
#: middle slot of the middle tube (:func:`_teach_slot`).
TEACH_SLOT = (1, 2)
#: How often the simulated operator frees the arm before the run gives up on a job.
MAX_OPERATOR_INTERVENTIONS = 5
#: Skip reasons a cell is expected to meet: the arm cannot reach the slot.
EXPECTED_SKIPS = ("not planned",)


def _say(*args, **kwargs) -> None:
    print(*args, **kwargs, flush=True)


def _row_text(j) -> str:
    e, m = j.event, j.event["metrics"]
    err = "   -    " if j.slot_error_m is None else f"{j.slot_error_m * 1e3:5.2f} mm"
    verdict = e.get("verdict") or ""
    daemon = (verdict or "ok") if e["succeeded"] else f"{verdict}: {e['reason']}"[:38]
    return (
        f"  {e['kind']:<10} {e['slot'][0]},{e['slot'][1]:<3} {err} {m.get('planning_s', 0) * 1e3:7.1f} "
        f"{m.get('motion_s', 0):7.2f} {m.get('cycle_s', 0):7.2f}  {daemon:<38} {j.verdict.reason[:40]}"
    )


HEADER = (
    f"  {'task':<10} {'slot':<5} {'slot err':>8} {'plan ms':>7} {'motion s':>7} {'cycle s':>7}  "
    f"{'daemon says':<38} judge (ground truth)"
)


def _teach_slot(spec) -> tuple[int, int]:
    """The slot the farmer teaches on: :data:`TEACH_SLOT` where the spec has it, else the
    middle slot of the middle tube."""
    if TEACH_SLOT in spec.slot_ids():
        return TEACH_SLOT
    tube = len(spec.tubes) // 2
    return (tube, spec.tubes[tube].n_slots // 2)


def _panel_spec(config: CvfdConfig, panel: Path | None) -> tuple[CvfdConfig, str]:
    """The configuration with the world and the daemon on the same panel spec, and the
    spec's name for the conveyor: ``panel`` (else ``hal.sim_panel_spec``) is the world's
    spec file, the daemon resolves its stem in the file's folder; neither: "default"."""
    from cvfd.bus.protocol import SPEC_NAME
    from cvfd.cell.panel import load_panel_spec

    given = panel if panel is not None else (Path(config.hal.sim_panel_spec) if config.hal.sim_panel_spec else None)
    if given is None:
        return config, SPEC
    path = Path(given).resolve()
    load_panel_spec(path)  # a missing or bad file: ConfigError naming it, before anything starts
    if not SPEC_NAME.fullmatch(path.stem):
        raise ConfigError(
            f"panel spec file {path}: the conveyor announces a panel by its file name, which must be "
            f"1-64 of [A-Za-z0-9._-]; rename the file (e.g. {path.stem[:64]!r} without other characters)"
        )
    config = replace(
        config,
        hal=replace(config.hal, sim_panel_spec=str(path)),
        daemon=replace(config.daemon, panels_dir=str(path.parent)),
    )
    return config, path.stem


def run_sim(
    out_dir: Path,
    seed: int = 0,
    config: CvfdConfig = CvfdConfig(),
    max_slots: int = 0,
    keep_store: bool = False,
    real_time_factor: float = 0.0,
    panel: Path | None = None,
    *,
    prefix: str = "cvf/sim/ws0",
    router: str | None = None,
    web_port: int | None = None,
    say: Callable[..., None] | None = None,
    franka_host: str | None = None,
) -> int:
    """``panel``: a panel spec file for the world and the daemon (None: the config's
    ``hal.sim_panel_spec``, else the default panel). ``prefix``: the workstation's keys;
    ``router``: the endpoint of a Zenoh router the daemon and the conveyor are clients of
    (None: the daemon listens on a free loopback port); ``web_port``: also serve the
    dashboard (``cvfd web``) there while the run lasts (0: any free port); ``say``: where
    the run's lines go (``print``'s signature; default: stdout, flushed); ``franka_host``: the
    rehearsal (:mod:`cvfd.wiring.rehearsal`): the emulated Franka controller on that loopback
    address, the daemon in a process of its own driving it through libfranka (None: the daemon
    in this process, on the simulated devices directly)."""
    say = _say if say is None else say
    from cvfd.bus.transport import BusConfig, free_loopback_port
    from cvfd.wiring.workstation import build_workstation
    from cvfd.wiring.conveyor import SimConveyor, SimJudge

    config, spec_name = _panel_spec(config, panel)

    out_dir = Path(out_dir)
    if not keep_store:
        for name in ("cvfd.sqlite", "cvfd.sqlite-wal", "cvfd.sqlite-shm", "demonstrations", "captures", "task_logs"):
            path = out_dir / name
            shutil.rmtree(path) if path.is_dir() else path.unlink(missing_ok=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    if router is None:
        endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
        bus = BusConfig(prefix=prefix, listen=[endpoint], heartbeat_s=1.0)
    else:
        endpoint = router
        bus = BusConfig(prefix=prefix, mode="client", router_endpoints=[router], heartbeat_s=1.0)
    config = replace(
        config,
        hal=replace(config.hal, sim_seed=seed, sim_real_time_factor=real_time_factor),
        # a Foxglove log per task: the simulator's run is there to be looked at
        daemon=replace(config.daemon, store_path=str(out_dir / "cvfd.sqlite"), data_dir=str(out_dir), task_logs=True),
        zenoh=bus,
    )
    t0 = time.perf_counter()
    emulator = None
    if franka_host is None:
        ws = build_workstation(config)
        session = ws.devices.sim  # ground truth: the conveyor, the farmer and the judge only
        judge = SimJudge(session)
        ws.add_event_listener(judge)
    else:
        ws, session, emulator = _rehearsal(config, franka_host, seed, real_time_factor)
        judge = SimJudge(session, sim_time_of=emulator.robot.simulated_time_at)

        def judged(event: dict) -> None:
            with emulator.lock:  # the world as the task left it, not half a step of the next
                judge(event)

        ws.add_event_listener(judged)
    ws.add_event_listener(lambda e: _progress(e, judge, say))
    try:
        ws.start()
    except BaseException:
        if emulator is not None:
            emulator.close()
        raise
    conveyor = SimConveyor(session, config.zenoh, seed=seed)
    teach_slot = _teach_slot(session.workcell.spec)
    summary: dict = {"seed": seed, "panel": PANEL, "spec": spec_name, "jobs": {}, "prefix": prefix}
    dashboard = None
    try:
        conveyor.wait_daemon()
        if web_port is not None:
            dashboard = _dashboard(endpoint, prefix, web_port)
            say(f"cvfd sim: the dashboard (read-only) is at {dashboard.url}")
        say(
            f"cvfd sim: daemon up on {endpoint} (prefix {prefix}), store {out_dir / 'cvfd.sqlite'}; "
            f"panel {PANEL} of spec {spec_name!r}, {len(session.workcell.slot_ids())} slots"
        )
        say(HEADER)
        slots = _slots(session, max_slots, teach_slot)
        if ws.store.active_demonstration("transplant") is None:
            saved = conveyor.teach("transplant", PANEL, spec_name, teach_slot)
            say(
                f"  farmer taught a transplant on slot {teach_slot}: {saved['duration_s']:.1f} s, "
                f"{saved['segments']} screw segments -> demonstration {saved['demonstration_id']}"
            )
        summary["jobs"]["transplant"] = _job(conveyor, "transplant", slots, spec_name, say)
        n_plants = conveyor.grow(1.0)
        conveyor.redock()
        say(f"  ... panel {PANEL} released; {n_plants} plants grew; the panel is back at the workstation")
        if ws.store.active_demonstration("harvest") is None:
            planted = [r.slot_id for r in ws.store.slots(PANEL) if r.state == "planted"]
            if not planted:
                say("  no planted slot to teach a harvest on")
                return 1
            teach_slot = teach_slot if teach_slot in planted else planted[0]
            saved = conveyor.teach("harvest", PANEL, spec_name, teach_slot)
            say(
                f"  farmer taught a harvest on slot {teach_slot}: {saved['duration_s']:.1f} s, "
                f"{saved['segments']} screw segments -> demonstration {saved['demonstration_id']}"
            )
        summary["jobs"]["harvest"] = _job(conveyor, "harvest", "all", spec_name, say)
    finally:
        ws.wait_until_settled()  # the arm's last way back to ready
        if dashboard is not None:
            dashboard.stop()
        conveyor.close()
        ws.close()
        if emulator is not None:
            emulator.close()
            summary["emulated_controller"] = timing = emulator.robot.timing()
            say(_timing_text(timing))
    wall_s = time.perf_counter() - t0
    return _report(judge, summary, wall_s, session.clock.now_s, out_dir, say)


def _rehearsal(config: CvfdConfig, host: str, seed: int, real_time_factor: float):
    """The simulated cell here behind the emulated Franka controller on ``host`` (its motions at
    ``real_time_factor``, 0: as fast as the daemon answers), and the daemon of the rehearsal's
    configuration in a child process (not started)."""
    from cvfd.wiring.rehearsal import DaemonProcess, rehearsal_config
    from cvfd.wiring.simulated import build_sim_devices
    from sim_backend.franka_emulator import EmulatorConfig, FrankaEmulator

    session = build_sim_devices(config.hal).sim
    pace = EmulatorConfig(host=host, real_time_factor=real_time_factor or None)
    emulator = FrankaEmulator.of_session(session, pace, farmer_seed=seed).start()
    return DaemonProcess(rehearsal_config(config, host, emulator.config.cell_port)), session, emulator


def _timing_text(t: dict) -> str:
    """The emulated controller's stream figures in a line (:meth:`RobotService.timing`)."""
    if "round_trip_p99_s" not in t:
        return f"  emulated controller: {t['states']} states sent, no command came"
    return (
        f"  emulated controller: {t['states']} states at {t['state_rate_hz']:.0f} Hz (gap p99 "
        f"{t['state_gap_p99_s'] * 1e3:.2f} ms, max {t['state_gap_max_s'] * 1e3:.1f} ms); {t['commands']} commands, "
        f"round trip p50 {t['round_trip_p50_s'] * 1e3:.2f} ms, p99 {t['round_trip_p99_s'] * 1e3:.2f} ms, "
        f"max {t['round_trip_max_s'] * 1e3:.1f} ms"
    )


def _dashboard(endpoint: str, prefix: str, port: int):
    """``cvfd web`` on the run's bus, read-only, on a thread."""
    from cvfd.web import Dashboard, WebConfig

    key = prefix.rsplit("/", 1)[0] + "/*"
    return Dashboard(WebConfig(port=port, connect=[endpoint], key=[key])).start()


def _job(conveyor, kind: str, slots, spec: str = SPEC, say: Callable[..., None] = _say) -> dict:
    """Run a job; when the daemon stops it for the operator (a reflex with something in
    the hand), the operator frees the arm and the conveyor brings the panel again for
    the slots left (each intervention is reported as unexpected)."""
    out: dict = {"panel_done": {"skipped": {}}, "operator_interventions": []}
    for _ in range(MAX_OPERATOR_INTERVENTIONS + 1):
        reply, done = conveyor.run_panel(PANEL, spec, kind, slots)
        out.setdefault("accepted", reply)
        out["panel_done"]["skipped"].update(done["skipped"])
        out["panel_done"]["ended_by"] = done["ended_by"]
        if done["completed"] or not done["not_started"]:
            break
        status = _settled_status(conveyor)
        if status.get("state") == "fault":
            taken = conveyor.operator_frees_arm()
            out["operator_interventions"].append(
                {"slot": done["interrupted"], "reason": status.get("last_error"), "taken_away": taken}
            )
            say(
                f"  ... operator freed the arm after slot {done['interrupted']} (took away {taken or 'nothing'}); "
                f"the conveyor brings panel {PANEL} again for the {len(done['not_started'])} slots left"
            )
        slots = [[int(v) for v in k.split(",")] for k in done["not_started"]]
    return out


#: States the daemon rests in after a panel job, and how long it may take to get there (s).
_AT_REST = ("idle", "fault", "estopped", "paused")
_SETTLE_S = 30.0


def _settled_status(conveyor) -> dict:
    """The daemon's status once it rests after a job: the panel_done event comes before
    the worker has finished its last transition (e.g. into fault after a reflex)."""
    deadline = time.monotonic() + _SETTLE_S
    status: dict = {}
    while time.monotonic() < deadline:
        status = conveyor.client.latest_status(timeout_s=1.0) or {}
        if status.get("state") in _AT_REST:
            return status
        time.sleep(0.05)
    return status


def _slots(session, max_slots: int, teach_slot=TEACH_SLOT):
    if not max_slots:
        return "all"
    others = [s for s in session.workcell.slot_ids() if s != teach_slot]
    return [list(s) for s in others[:max_slots]]


def _progress(event: dict, judge, say: Callable[..., None] = _say) -> None:
    if event.get("event") == "task_result" and judge.judged and judge.judged[-1].event is event:
        say(_row_text(judge.judged[-1]))
    elif event.get("event") == "panel_done":
        for slot, reason in event["skipped"].items():
            say(f"  {event['job']:<10} {slot:<5} skipped: {reason[:110]}")


def _report(judge, summary: dict, wall_s: float, sim_s: float, out_dir: Path, say: Callable[..., None] = _say) -> int:
    rows = judge.judged
    unexpected = []
    say("\nsummary")
    for kind in ("transplant", "harvest"):
        mine = [j for j in rows if j.event["kind"] == kind]
        job = summary["jobs"].get(kind, {}).get("panel_done", {})
        skipped = job.get("skipped", {})
        ok = sum(j.verdict.success for j in mine)
        errs = [j.slot_error_m for j in mine if j.slot_error_m is not None]
        cycles = [j.event["metrics"]["cycle_s"] for j in mine if j.verdict.success]
        line = f"  {kind:<10}: {ok}/{len(mine)} tasks succeeded (judge), {len(skipped)} slot(s) skipped"
        if errs:
            line += f"; slot error p50 {np.median(errs) * 1e3:.2f} mm, max {max(errs) * 1e3:.2f} mm"
        if cycles:
            line += f"; cycle {np.mean(cycles):.1f} s -> {3600 / np.mean(cycles):.0f} per hour"
        say(line)
        verdicts = Counter(j.event.get("verdict") or "none" for j in mine)
        if verdicts:
            say(
                "    observed: "
                + ", ".join(f"{n} {v}" for v, n in verdicts.most_common())
                + f"; daemon vs judge: {sum(j.agrees for j in mine)} agree, "
                f"{sum(j.event['succeeded'] and not j.verdict.success for j in mine)} silent failure(s), "
                f"{sum(not j.event['succeeded'] and j.verdict.success for j in mine)} false alarm(s)"
            )
        for j in mine:
            # Any task not seen to succeed, whatever the judge says, and any the judge failed.
            if not j.event["succeeded"] or not j.verdict.success:
                unexpected.append(
                    f"{kind} slot {j.event['slot']}: daemon "
                    f"{'ok' if j.event['succeeded'] else 'failed'} ({j.event.get('verdict')}), "
                    f"judge: {j.verdict.reason}"
                )
        for item in summary["jobs"].get(kind, {}).get("operator_interventions", []):
            unexpected.append(f"{kind}: operator had to free the arm after slot {item['slot']}")
        for slot, reason in skipped.items():
            if not reason.startswith(EXPECTED_SKIPS):
                unexpected.append(f"{kind} slot {slot} skipped: {reason}")
        phases = _phases([j.event["metrics"] for j in mine if j.verdict.success])
        if phases:
            say("    where the time goes (mean per task, s): " + ", ".join(f"{k} {v:.2f}" for k, v in phases.items()))
        waits = _cpu_waits([j.event["metrics"] for j in mine if j.verdict.success])
        if waits:
            summary["jobs"].setdefault(kind, {})["cpu_waits"] = waits
            say(
                f"    planning p50 {waits['planning_p50_s'] * 1e3:.0f} ms, p95 {waits['planning_p95_s'] * 1e3:.0f} ms; "
                f"the arm waits for the CPU {waits['share_of_cycle']:.1%} of the cycle (slot fit, planning, looking), "
                f"for camera frames {waits['frame_share_of_cycle']:.1%}"
            )
        summary["jobs"].setdefault(kind, {})["tasks"] = [
            {
                "slot": j.event["slot"],
                "daemon_succeeded": j.event["succeeded"],
                "daemon_reason": j.event["reason"],
                "verdict": j.event.get("verdict"),
                "observation": j.event.get("observation"),
                "judge": j.verdict.reason,
                "slot_error_m": j.slot_error_m,
                "slot_error_rad": j.slot_error_rad,
                "metrics": j.event["metrics"],
            }
            for j in mine
        ]
    say(f"  wall clock {wall_s:.0f} s for {sim_s:.0f} s of simulated robot time")
    summary.update({"wall_s": wall_s, "simulated_s": sim_s, "unexpected": unexpected})
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    for u in unexpected:
        say(f"  UNEXPECTED: {u}")
    say(f"files in {out_dir}/ (store cvfd.sqlite, demonstrations/, captures/, task_logs/, summary.json)")
    return 1 if unexpected else 0


def _phases(metrics: list[dict]) -> dict[str, float]:
    keys = (
        "view_motion_s",
        "view_planning_s",
        "capture_s",
        "slot_fit_s",
        "planning_s",
        "ready_motion_s",
        "motion_s",
        "gripper_s",
        "observe_motion_s",
        "observe_s",
        "observe_capture_s",
    )
    return {k.removesuffix("_s"): float(np.mean([m.get(k, 0.0) for m in metrics])) for k in keys} if metrics else {}


#: Phases in which the arm stands still while this computer works (wall clock).
CPU_PHASES = ("view_planning_s", "slot_fit_s", "planning_s", "observe_s")
#: Phases in which the arm stands still for a camera frame (wall clock; in the
#: simulator the frame is rendered on this computer, on a cell the D415 delivers it).
FRAME_PHASES = ("capture_s", "observe_capture_s")


def _cpu_waits(metrics: list[dict]) -> dict[str, float]:
    """Planning time per task (p50, p95, s), the share of the cycle the arm stands still
    for the CPU (:data:`CPU_PHASES` over ``cycle_s``, summed over the tasks) and for the
    camera's frames (:data:`FRAME_PHASES`)."""
    if not metrics:
        return {}
    planning = [m.get("planning_s", 0.0) for m in metrics]
    cycle = sum(m.get("cycle_s", 0.0) for m in metrics)

    def share(phases: tuple[str, ...]) -> float:
        waiting = sum(m.get(k, 0.0) for m in metrics for k in phases)
        return waiting / cycle if cycle > 0 else 0.0

    return {
        "planning_p50_s": float(np.percentile(planning, 50)),
        "planning_p95_s": float(np.percentile(planning, 95)),
        "share_of_cycle": share(CPU_PHASES),
        "frame_share_of_cycle": share(FRAME_PHASES),
    }
