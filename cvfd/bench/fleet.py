"""``cvfd bench fleet``: what one Zenoh router and one dashboard carry.

For each farm size N: a router on loopback and the dashboard (``cvfd web``: its
:class:`~cvfd.web.hub.FarmHub` and HTTP server, with one live-feed client reading
``/api/stream`` as a browser would) in this process; in a second process, N workstations
on the daemon's own transport (:class:`cvfd.bus.transport.Bus`: status publisher and
heartbeat, liveliness token, command queryables answering the dashboard's queries), each
a client of the router, publishing a status every ``1 / rate_hz`` s for ``duration_s``
seconds (a daemon publishes on every state change and as a heartbeat: ``rate_hz`` stands
for a busy cell). No simulator: the bus load is the subject.

Figures per N (:class:`FleetFigures`): statuses offered and received per second, lost
share, the latency from publication to the dashboard's board (p50 / p99 / max, ms; one
clock: the same machine), the staleness of what the live feed shows (the newest status
time in a feed frame against the frame's arrival, p99), a snapshot's build time and
size, and the CPU share of the router + dashboard process (one core = 100 %).
"""

from __future__ import annotations

import json
import multiprocessing
import threading
import time
import urllib.request
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from cvfd.errors import ConfigError

PREFIX = "cvf/bench"


@dataclass(frozen=True)
class FleetConfig:
    """``workstations``: the farm sizes measured, one after the other; ``rate_hz``:
    statuses per second per workstation; ``duration_s``: measured time per size;
    ``warmup_s``: time for the sessions to meet before measuring."""

    workstations: tuple[int, ...] = (1, 10, 50, 100)
    rate_hz: float = 10.0
    duration_s: float = 10.0
    warmup_s: float = 3.0

    def __post_init__(self) -> None:
        if not self.workstations or any(not 1 <= n <= 500 for n in self.workstations):
            raise ConfigError(f"bench fleet: workstations must be 1..500 each, got {self.workstations}")
        if not 0.1 <= self.rate_hz <= 100.0:
            raise ConfigError(f"bench fleet: rate must be 0.1..100 Hz, got {self.rate_hz}")
        if not 1.0 <= self.duration_s <= 600.0:
            raise ConfigError(f"bench fleet: duration must be 1..600 s, got {self.duration_s}")


@dataclass(frozen=True)
class FleetFigures:
    workstations: int
    offered_per_s: float
    received_per_s: float
    lost_share: float
    latency_p50_ms: float
    latency_p99_ms: float
    latency_max_ms: float
    feed_staleness_p99_ms: float
    feed_frames: int
    snapshot_ms_p50: float
    snapshot_kb: float
    cpu_percent: float
    seen_by_dashboard: int


def _answer(command) -> dict:
    """The queries the dashboard asks of a workstation, answered as an idle one would."""
    if command.name == "tasks":
        return {"tasks": [], "throughput": {"today_succeeded": 0, "today_finished": 0, "last_hour_succeeded": 0}}
    if command.name == "demonstrations":
        return {"demonstrations": []}
    if command.name == "slot_registry":  # a 4-tube, 5-slot panel, nothing planted yet
        slots = [{"slot": [t, s], "state": "empty", "note": None} for t in range(4) for s in range(5)]
        return {"panel_id": command.args["panel_id"], "spec": "default", "slots": slots}
    from cvfd.errors import DataError

    raise DataError(f"{command.name}: not answered by a bench workstation")


def _workstations(endpoint: str, n: int, rate_hz: float, run_s: float, ready) -> None:
    """The second process: n workstations publishing statuses for ``run_s`` s."""
    from cvfd.bus.transport import Bus, BusConfig

    buses = [
        Bus(
            BusConfig(prefix=f"{PREFIX}/ws{i}", mode="client", router_endpoints=[endpoint], heartbeat_s=3600.0),
            _answer,
        )
        for i in range(n)
    ]
    ready.set()
    period, seq = 1.0 / (rate_hz * n), 0
    t_end = time.monotonic() + run_s
    next_at = time.monotonic()
    try:
        while time.monotonic() < t_end:
            i = seq % n
            buses[i].publish_status(
                {
                    "state": "job_executing",
                    "panel": "P1",
                    "job": "transplant",
                    "slot": [i % 4, seq % 5],
                    "time": time.time(),
                    "seq": seq,
                }
            )
            seq += 1
            next_at += period
            delay = next_at - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    finally:
        for b in buses:
            b.close()


def _feed(url: str, stop: threading.Event, frames: list[tuple[float, dict]]) -> None:
    """A browser's live feed: read ``/api/stream``, keep (arrival time, snapshot)."""
    with urllib.request.urlopen(url + "api/stream", timeout=30) as r:
        for raw in r:
            if stop.is_set():
                return
            line = raw.decode().strip()
            if line.startswith("data: "):
                frames.append((time.time(), json.loads(line[6:])))


def measure(n: int, config: FleetConfig) -> FleetFigures:
    """One farm size: router + dashboard here, n workstations in a second process."""
    from cvfd.bus.transport import free_loopback_port, open_router
    from cvfd.web import Dashboard, WebConfig

    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    router = open_router([endpoint])
    dashboard = Dashboard(WebConfig(port=0, connect=[endpoint], key=[f"{PREFIX}/*"], stale_after_s=30.0)).start()
    board = dashboard.hub.view.board
    latencies: list[float] = []
    counted = threading.Event()
    original = board.update

    def recording(prefix, status, received_at, *, requested_at=None):
        if counted.is_set() and isinstance(status, dict) and requested_at is None:
            latencies.append(received_at - float(status.get("time", received_at)))
        return original(prefix, status, received_at, requested_at=requested_at)

    board.update = recording  # type: ignore[method-assign]
    ctx = multiprocessing.get_context("spawn")
    ready = ctx.Event()
    run_s = config.warmup_s + config.duration_s + 1.0
    proc = ctx.Process(target=_workstations, args=(endpoint, n, config.rate_hz, run_s, ready), daemon=True)
    stop, frames = threading.Event(), list[tuple[float, dict]]()
    feed = threading.Thread(target=_feed, args=(dashboard.url, stop, frames), daemon=True)
    try:
        proc.start()
        if not ready.wait(60.0):
            raise ConfigError(f"bench fleet: {n} workstations did not start within 60 s")
        feed.start()
        time.sleep(config.warmup_s)
        frames.clear()
        counted.set()
        cpu0, t0 = time.process_time(), time.monotonic()
        time.sleep(config.duration_s)
        counted.clear()
        cpu_s, wall_s = time.process_time() - cpu0, time.monotonic() - t0
        snaps = []
        for _ in range(20):
            s0 = time.perf_counter()
            snap = dashboard.hub.view.snapshot()
            snaps.append(time.perf_counter() - s0)
        size_kb = len(json.dumps(snap, default=str)) / 1024
        seen = sum(w["health"] == "OK" for w in snap["workstations"])
    finally:
        stop.set()
        proc.join(timeout=run_s + 30.0)
        if proc.is_alive():
            proc.kill()
        dashboard.stop()
        router.close()
    stale = [
        at - max((w.get("status_time") or 0.0) for w in f["workstations"]) for at, f in frames if f["workstations"]
    ]
    lat = np.array(latencies) * 1e3 if latencies else np.array([np.nan])
    offered = config.rate_hz * n
    return FleetFigures(
        workstations=n,
        offered_per_s=offered,
        received_per_s=len(latencies) / wall_s,
        lost_share=max(0.0, 1.0 - len(latencies) / (offered * wall_s)),
        latency_p50_ms=float(np.percentile(lat, 50)),
        latency_p99_ms=float(np.percentile(lat, 99)),
        latency_max_ms=float(np.max(lat)),
        feed_staleness_p99_ms=float(np.percentile(np.array(stale) * 1e3, 99)) if stale else float("nan"),
        feed_frames=len(stale),
        snapshot_ms_p50=float(np.median(snaps) * 1e3),
        snapshot_kb=size_kb,
        cpu_percent=100.0 * cpu_s / wall_s,
        seen_by_dashboard=seen,
    )


def run_fleet_bench(config: FleetConfig, json_out: Path | None = None) -> list[FleetFigures]:
    """Measure every farm size of ``config``; print a table; optionally write JSON."""
    print(
        f"cvfd bench fleet: one router + one dashboard (and one live-feed client) in this process, N "
        f"workstations in another, {config.rate_hz:g} statuses/s each, {config.duration_s:g} s per N"
    )
    head = (
        f"{'N':>4} {'offered/s':>9} {'received/s':>10} {'lost':>6} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} "
        f"{'feed p99 ms':>11} {'snap ms':>7} {'snap kB':>7} {'cpu %':>6} {'seen':>5}"
    )
    print(head)
    out = []
    for n in config.workstations:
        f = measure(n, config)
        out.append(f)
        print(
            f"{f.workstations:>4} {f.offered_per_s:>9.0f} {f.received_per_s:>10.0f} {f.lost_share:>6.1%} "
            f"{f.latency_p50_ms:>7.1f} {f.latency_p99_ms:>7.1f} {f.latency_max_ms:>7.1f} {f.feed_staleness_p99_ms:>11.0f} "
            f"{f.snapshot_ms_p50:>7.1f} {f.snapshot_kb:>7.1f} {f.cpu_percent:>6.0f} {f.seen_by_dashboard:>5}",
            flush=True,
        )
    if json_out is not None:
        json_out.write_text(json.dumps({"config": asdict(config), "figures": [asdict(f) for f in out]}, indent=2))
    return out
