"""``cvfd sim --workstations N``: a farm of N simulated workstations behind one Zenoh router.

Each workstation is the whole ``cvfd sim`` run (:func:`cvfd.cli.sim.run_sim`: its own
simulated cell, daemon, conveyor, farmer and judge) on its own thread, with the prefix
``cvf/sim/ws<i>``, the seed ``seed + i`` and its files in ``OUT/ws<i>/``; the daemons and
conveyors are clients of one router on loopback (the farm's layout, see
``config/zenoh/README.md``). With ``--web PORT`` the dashboard watches them all. Each line
a workstation prints is tagged with its name; the exit status is 1 if any run had
something unexpected.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

from cvfd.config import CvfdConfig


#: The dashboard's health of a workstation that is up and reporting.
LIVE = ("OK", "ALERT", "FAULT", "ESTOP")


class _Tagged:
    """``print`` for one workstation's thread: each line tagged, whole lines at a time."""

    _lock = threading.Lock()

    def __init__(self, tag: str):
        self.tag = tag

    def __call__(self, *args, **kwargs) -> None:
        text = kwargs.get("sep", " ").join(str(a) for a in args)
        with self._lock:
            for line in text.splitlines() or [""]:
                sys.stdout.write(f"[{self.tag}] {line}\n")
            sys.stdout.flush()


def run_fleet(
    out_dir: Path,
    workstations: int,
    seed: int = 0,
    config: CvfdConfig = CvfdConfig(),
    max_slots: int = 0,
    keep_store: bool = False,
    real_time_factor: float = 0.0,
    panel: Path | None = None,
    web_port: int | None = None,
) -> int:
    """Run ``workstations`` simulated workstations at once behind one router; returns the
    worst exit status of their runs."""
    from cvfd.bus.transport import free_loopback_port, open_router
    from cvfd.cli.sim import run_sim

    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = open_router([endpoint])
    dashboard = None
    codes: dict[str, int] = {}
    t0 = time.perf_counter()
    try:
        if web_port is not None:
            from cvfd.web import Dashboard, WebConfig

            dashboard = Dashboard(WebConfig(port=web_port, connect=[endpoint], key=["cvf/sim/*"])).start()
            print(f"cvfd sim: the farm's dashboard (read-only) is at {dashboard.url}", flush=True)
        print(f"cvfd sim: {workstations} workstations behind the router {endpoint}", flush=True)

        def one(i: int) -> None:
            name = f"ws{i}"
            try:
                codes[name] = run_sim(
                    Path(out_dir) / name,
                    seed=seed + i,
                    config=replace(config),
                    max_slots=max_slots,
                    keep_store=keep_store,
                    real_time_factor=real_time_factor,
                    panel=panel,
                    prefix=f"cvf/sim/{name}",
                    router=endpoint,
                    say=_Tagged(name),
                )
            except Exception as e:  # noqa: BLE001 - one workstation's crash is reported, the others go on
                _Tagged(name)(f"cvfd sim: this workstation's run failed: {type(e).__name__}: {e}")
                codes[name] = 1

        threads = [threading.Thread(target=one, args=(i,), name=f"cvfd-sim-ws{i}") for i in range(workstations)]
        for t in threads:
            t.start()
        live_peak, seen = 0, set()
        while any(t.is_alive() for t in threads):
            for t in threads:
                t.join(timeout=1.0 / len(threads))
            if dashboard is not None:  # what the dashboard shows while the farm works
                farm = dashboard.hub.view.snapshot()["workstations"]
                seen |= {w["prefix"] for w in farm}
                live_peak = max(live_peak, sum(w["health"] in LIVE for w in farm))
        if dashboard is not None:
            print(
                f"cvfd sim: the dashboard saw {len(seen)} workstation(s), at most {live_peak} live at once",
                flush=True,
            )
    finally:
        if dashboard is not None:
            dashboard.stop()
        router.close()
    wall_s = time.perf_counter() - t0
    worst = max(codes.values(), default=1)
    print(
        f"cvfd sim: {workstations} workstations in {wall_s:.0f} s: "
        + ", ".join(f"{k} {'ok' if v == 0 else 'UNEXPECTED'}" for k, v in sorted(codes.items())),
        flush=True,
    )
    return worst
