"""``cvfd bench soak``: the daemon's memory under a flood from many new client sessions.

Starts ``cvfd run`` on the simulator as its own process (a store and data folder under
``out``, a free loopback port), waits until it is idle, then floods it: ``processes``
load processes run ``sessions`` concurrent client sessions in all, each reopened
``rounds`` times (new sessions are what used to grow the daemon), sending ``requests``
requests in all. The clients are plain zenoh sessions with zenoh's own defaults (shared
memory on), as a stranger on the loopback would open them, not cvfd's :class:`BusClient`.

The mix (seeded): valid ``status`` and ``health`` queries; valid commands an idle daemon
refuses (``pause``, ``reset``, an unknown panel's registry); commands with 5–30 KB of junk JSON; payloads over the 64 KiB command limit but under the transport's
``max_message_bytes``; a few over it (dropped unread by zenoh: the querier times out);
random bytes to known and unknown command names. No e-stop: the daemon stays idle.

The daemon's resident memory (``VmRSS`` of ``/proc/PID/status``, which includes mapped
shared memory) is sampled every ``sample_s``: before (idle), the peak, and after
``settle_s`` idle once the flood is over. The run passes when ``after - before`` is
within ``bound_mb`` and the daemon still answers; the exit status says so (0 / 1).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

from cvfd.errors import ConfigError


@dataclass(frozen=True)
class SoakConfig:
    """The flood. ``requests`` in all, from ``sessions`` concurrent sessions spread over
    ``processes`` processes, each session reopened ``rounds`` times; ``timeout_s`` per
    request (s); the bound on the daemon's growth ``bound_mb`` (MB, after - before)."""

    requests: int = 100_000
    sessions: int = 40
    processes: int = 4
    rounds: int = 10
    timeout_s: float = 2.0
    settle_s: float = 15.0
    sample_s: float = 0.2
    bound_mb: float = 50.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.sessions < self.processes or self.sessions % self.processes:
            raise ConfigError(f"soak: sessions ({self.sessions}) must be a multiple of processes ({self.processes})")
        if self.requests < self.sessions * self.rounds:
            raise ConfigError(f"soak: at least one request per session and round ({self.sessions * self.rounds})")


#: (share, what): the mix of requests; see :func:`_request`.
MIX = (
    (0.28, "status"),
    (0.08, "health"),
    (0.05, "refused_by_state"),
    (0.34, "junk_json"),
    (0.12, "random_bytes"),
    (0.125, "over_command_limit"),
    (0.005, "over_transport_limit"),
)
COMMANDS = ("panel_arrival", "pause", "teach_start", "slot_registry", "reset", "no_such_command")
#: Valid commands an idle daemon refuses (they reach its handler, not only the parser).
REFUSED_WHEN_IDLE = (
    ("pause", b"{}"),
    ("resume", b"{}"),
    ("reset", b"{}"),
    ("teach_stop", b""),
    ("slot_registry", b'{"panel_id": "no-such-panel"}'),
)


def _request(rng: random.Random, transport_limit: int) -> tuple[str, str, bytes]:
    """``(kind, command name, payload)`` of one request of the mix."""
    r, kind = rng.random(), MIX[-1][1]
    for share, what in MIX:
        if r < share:
            kind = what
            break
        r -= share
    if kind in ("status", "health"):
        return kind, kind, b"{}"
    if kind == "refused_by_state":
        return (kind, *rng.choice(REFUSED_WHEN_IDLE))
    name = rng.choice(COMMANDS)
    if kind == "junk_json":
        return kind, name, json.dumps({"panel_id": "P1", "junk": "j" * rng.randint(5_000, 30_000)}).encode()
    if kind == "random_bytes":
        return kind, name, os.urandom(rng.randint(1, 20_000))
    if kind == "over_command_limit":
        return kind, name, b"x" * rng.randint(65_537, transport_limit - 8_192)
    return kind, name, b"y" * rng.randint(transport_limit + 1, transport_limit + 150_000)


def _outcome(reply) -> str:
    if reply.ok is None:
        return "no_reply (" + reply.err.payload.to_bytes()[:20].decode("utf-8", "replace") + ")"
    doc = json.loads(reply.ok.payload.to_bytes())
    return "ok" if doc.get("ok") else doc["error"]["code"]


def _load_process(
    endpoint: str, prefix: str, cfg: SoakConfig, index: int, transport_limit: int, results: "multiprocessing.Queue"
) -> None:
    """One load process: ``cfg.sessions / cfg.processes`` threads, each with its own
    session, reopened ``cfg.rounds`` times. Puts a Counter of outcomes by kind."""
    import zenoh

    threads_here = cfg.sessions // cfg.processes
    per_session_round = cfg.requests // (cfg.sessions * cfg.rounds)
    counts: Counter = Counter()
    lock = threading.Lock()

    def session_slot(slot: int) -> None:
        rng = random.Random(cfg.seed * 1_000_003 + index * 1000 + slot)
        for _ in range(cfg.rounds):
            conf = zenoh.Config.from_json5(
                json.dumps(
                    {
                        "mode": "peer",
                        "connect": {"endpoints": [endpoint]},
                        "listen": {"endpoints": []},
                        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                    }
                )
            )
            session = zenoh.open(conf)
            try:
                for _ in range(per_session_round):
                    kind, name, payload = _request(rng, transport_limit)
                    outcome = "no_reply"
                    try:
                        for reply in session.get(f"{prefix}/cmd/{name}", payload=payload, timeout=cfg.timeout_s):
                            outcome = _outcome(reply)
                            break
                    except Exception as e:  # noqa: BLE001 - counted, the flood goes on
                        outcome = f"client error {type(e).__name__}"
                    with lock:
                        counts[f"{kind}: {outcome}"] += 1
            finally:
                session.close()
            with lock:
                counts["sessions opened"] += 1

    threads = [threading.Thread(target=session_slot, args=(k,)) for k in range(threads_here)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    results.put(dict(counts))


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    """Resident memory of process ``pid`` (MB, mapped shared memory included)."""
    with open(f"/proc/{pid}/status", encoding="ascii") as f:
        kb = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    return kb / 1024.0


class _Sampler(threading.Thread):
    def __init__(self, pid: int, period_s: float):
        super().__init__(name="soak-rss", daemon=True)
        self.pid, self.period_s = pid, period_s
        self.peak_mb = 0.0
        self.samples: list[tuple[float, float]] = []
        self._done = threading.Event()

    def run(self) -> None:
        t0 = time.monotonic()
        while not self._done.wait(self.period_s):
            try:
                value = rss_mb(self.pid)
            except (OSError, StopIteration):
                return
            self.peak_mb = max(self.peak_mb, value)
            self.samples.append((round(time.monotonic() - t0, 2), round(value, 1)))

    def stop(self) -> None:
        self._done.set()
        self.join(5)


def _daemon_status(endpoint: str, prefix: str) -> dict | None:
    from cvfd.bus.transport import BusClient, BusConfig, BusError

    with BusClient(BusConfig(prefix=prefix, listen=[], connect=[endpoint])) as client:
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            try:
                reply = client.request("status", {}, timeout_s=1.0)
                return reply.get("status")
            except BusError:
                time.sleep(0.2)
    return None


def run_soak(out_dir: Path, cfg: SoakConfig = SoakConfig(), json_out: Path | None = None) -> int:
    """Run the soak against a fresh ``cvfd run`` (see the module docstring); print and
    return the exit status (0: within the bound and still answering)."""
    from cvfd.bus.transport import BusConfig

    out_dir.mkdir(parents=True, exist_ok=True)
    endpoint, prefix = f"tcp/127.0.0.1:{_free_port()}", f"cvf/soak/ws{os.getpid()}"
    transport_limit = BusConfig().max_message_bytes
    config = out_dir / "cvfd-soak.toml"
    config.write_text(
        f'[daemon]\nstore_path = "{out_dir / "cvfd.sqlite"}"\ndata_dir = "{out_dir}"\n'
        f'save_captures = false\n[zenoh]\nprefix = "{prefix}"\nlisten = ["{endpoint}"]\n'
    )
    log_path = out_dir / "daemon.log"
    if (out_dir / "cvfd.sqlite").exists():
        (out_dir / "cvfd.sqlite").unlink()
    with log_path.open("wb") as log:
        daemon = subprocess.Popen(
            [sys.executable, "-m", "cvfd", "--config", str(config), "run"], stdout=subprocess.DEVNULL, stderr=log
        )
    try:
        status: dict | None = None
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and (status or {}).get("state") != "idle":
            if daemon.poll() is not None:
                raise RuntimeError(f"cvfd run exited ({daemon.returncode}); see {log_path}")
            status = _daemon_status(endpoint, prefix)
        if (status or {}).get("state") != "idle":
            raise RuntimeError(f"cvfd run did not become idle within 120 s; see {log_path}")
        time.sleep(2.0)
        before = rss_mb(daemon.pid)
        log_before = log_path.stat().st_size
        print(
            f"cvfd bench soak: {cfg.requests} requests from {cfg.sessions} concurrent sessions "
            f"({cfg.sessions * cfg.rounds} new sessions, {cfg.processes} processes) against cvfd run "
            f"(pid {daemon.pid}); daemon idle at {before:.1f} MB",
            flush=True,
        )
        sampler = _Sampler(daemon.pid, cfg.sample_s)
        sampler.start()
        ctx = multiprocessing.get_context("spawn")
        results = ctx.Queue()
        t0 = time.monotonic()
        loads = [
            ctx.Process(target=_load_process, args=(endpoint, prefix, cfg, k, transport_limit, results))
            for k in range(cfg.processes)
        ]
        for p in loads:
            p.start()
        counts: Counter = Counter()
        for _ in loads:
            counts.update(results.get())
        for p in loads:
            p.join(30)
        flood_s = time.monotonic() - t0
        time.sleep(cfg.settle_s)
        sampler.stop()
        after = rss_mb(daemon.pid)
        answering = (_daemon_status(endpoint, prefix) or {}).get("state") == "idle"
        log_grew = log_path.stat().st_size - log_before
    finally:
        if daemon.poll() is None:
            daemon.send_signal(signal.SIGTERM)
            try:
                daemon.wait(30)
            except subprocess.TimeoutExpired:
                daemon.kill()
    sent = sum(v for k, v in counts.items() if k != "sessions opened")
    grown = after - before
    passed = grown <= cfg.bound_mb and answering and daemon.returncode == 0
    figures = {
        "config": asdict(cfg),
        "transport_limit_bytes": transport_limit,
        "rss_before_mb": round(before, 1),
        "rss_peak_mb": round(max(sampler.peak_mb, before, after), 1),
        "rss_after_mb": round(after, 1),
        "grown_mb": round(grown, 1),
        "within_bound": grown <= cfg.bound_mb,
        "answering_after": answering,
        "clean_stop": daemon.returncode == 0,
        "requests_sent": sent,
        "flood_s": round(flood_s, 1),
        "requests_per_s": round(sent / flood_s, 1),
        "outcomes": dict(sorted(counts.items())),
        "daemon_log_bytes_during_flood": log_grew,
        "rss_samples": sampler.samples,
    }
    print(
        f"daemon RSS: before {before:.1f} MB, peak {figures['rss_peak_mb']:.1f} MB, after {cfg.settle_s:g} s "
        f"idle {after:.1f} MB: {grown:+.1f} MB (bound +{cfg.bound_mb:g} MB): "
        f"{'within' if grown <= cfg.bound_mb else 'OVER'}"
    )
    print(
        f"requests: {sent} in {flood_s:.1f} s ({sent / flood_s:.0f}/s), {counts['sessions opened']} sessions "
        f"opened; the daemon {'still answers' if answering else 'DOES NOT ANSWER'}, stopped "
        f"{'cleanly' if daemon.returncode == 0 else f'with status {daemon.returncode}'}; its log grew by "
        f"{log_grew / 1024:.1f} KiB"
    )
    for outcome, n in sorted(counts.items(), key=lambda kv: -kv[1]):
        if outcome != "sessions opened":
            print(f"  {n:>7}  {outcome}")
    path = json_out or out_dir / "soak.json"
    Path(path).write_text(json.dumps(figures, indent=1))
    print(f"figures: {path}; the daemon's log: {log_path}")
    return 0 if passed else 1
