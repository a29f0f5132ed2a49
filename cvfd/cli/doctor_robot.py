"""``cvfd doctor``'s checks of the robot link: the controller's ports, the round trip,
the route and link to it, and the server version libfranka's Connect reads."""

from __future__ import annotations

import dataclasses
import ipaddress
import statistics

from cvfd.cli.doctor_probes import DOCS, INSTALL_FRANKA, Check, Context, Status, _try_connect

#: libfranka's command port on the controller (research_interface::robot::kCommandPort),
#: the Franka Hand's (research_interface::gripper::kCommandPort), Desk's https.
FCI_PORT = 1337
HAND_PORT = 1338
DESK_PORT = 443
#: Timed connects for the round trip, and what libfranka's 1 kHz loop tolerates: the
#: whole cycle (state in, command out) must fit in 1 ms; cvfd's margin gives the link
#: at most half of it.
RTT_SAMPLES = 5
RTT_GOOD_S = 0.5e-3
RTT_MAX_S = 1.0e-3
#: A gigabit link to the controller (Franka recommends 1000BASE-T for the FCI).
LINK_SPEED_MIN_MBPS = 1000
#: The libfranka handshake (a Connect, no motion) runs in a child process, killed after
#: this: on a direct link it takes well under a second, the interpreter's start included.
HANDSHAKE_TIMEOUT_S = 5.0


# --- the robot ----------------------------------------------------------------------------------
def _robot_ip(ctx: Context) -> str | None:
    return ctx.config.hal.franka.robot_ip if ctx.real else None


def check_robot_ports(ctx: Context) -> list[Check]:
    ip = _robot_ip(ctx)
    if ip is None:
        return [Check("robot", "skip", "the simulator has no robot to reach")]
    lines = []
    answered = {}
    for name, port, role in (
        ("robot fci", FCI_PORT, "libfranka's command port"),
        ("robot hand", HAND_PORT, "the Franka Hand's command port"),
        ("robot desk", DESK_PORT, "Desk (https)"),
    ):
        seconds, error = _try_connect(ctx, ip, port)
        answered[port] = seconds is not None
        if seconds is not None:
            lines.append(Check(name, "ok", f"{ip}:{port} ({role}) accepts TCP in {seconds * 1e3:.2f} ms"))
        else:
            lines.append(Check(name, "fail", f"{ip}:{port} ({role}): {error}", ""))
    ctx.facts["robot_ports"] = answered
    fci, hand, desk = (lines[0], lines[1], lines[2])
    if not answered[FCI_PORT]:
        advice = (
            "Desk answers but FCI does not: unlock the brakes and activate FCI in Desk"
            if answered[DESK_PORT]
            else f"nothing answers at {ip}: cable to the Control box's LAN port, this PC's static address in "
            f"its subnet (172.16.0.x/24), hal.franka.robot_ip as set in Desk ({DOCS})"
        )
        lines[0] = dataclasses.replace(fci, advice=advice)
    if not answered[HAND_PORT]:
        lines[1] = dataclasses.replace(
            hand, advice="is the Franka Hand mounted and enabled in Desk (Settings, End effector)?"
        )
    if not answered[DESK_PORT]:
        lines[2] = dataclasses.replace(
            desk,
            status="warn",
            advice=f"Desk is where FCI is activated and the brakes unlocked: open https://{ip} from this PC",
        )
    return lines


def check_robot_latency(ctx: Context) -> list[Check]:
    ip = _robot_ip(ctx)
    ports = ctx.facts.get("robot_ports", {})
    # Desk's port first: a bare connect to libfranka's command port is a client that never says hello.
    port = next((p for p in (DESK_PORT, FCI_PORT) if ports.get(p)), None)
    if ip is None:
        return []
    if port is None:
        return [Check("robot latency", "skip", "no robot port answers")]
    samples = []
    for _ in range(RTT_SAMPLES):
        seconds, error = _try_connect(ctx, ip, port)
        if seconds is None:
            return [
                Check(
                    "robot latency",
                    "warn",
                    f"a connect to {ip}:{port} failed midway: {error}",
                    "a flaky link: check the cable and that no switch sits between PC and Control",
                )
            ]
        samples.append(seconds)
    median, worst = statistics.median(samples), max(samples)
    found = f"TCP connect to {ip}:{port}: median {median * 1e3:.3f} ms, worst {worst * 1e3:.3f} ms of {RTT_SAMPLES}"
    if worst <= RTT_GOOD_S:
        return [Check("robot latency", "ok", found)]
    status: Status = "warn" if median <= RTT_MAX_S else "fail"
    return [
        Check(
            "robot latency",
            status,
            found + ": libfranka's cycle is 1 ms",
            "a direct cable on a dedicated NIC (no switch, no Wi-Fi, no USB adapter); measure with "
            "panda-py's examples/communication_test.py",
        )
    ]


def _routes(ctx: Context) -> list[tuple[str, int, int, int]]:
    """(interface, destination, gateway, mask) of each IPv4 route in /proc/net/route."""
    text = ctx.probes.path("/proc/net/route").read_text()
    routes = []
    for line in text.splitlines()[1:]:
        cols = line.split()
        if len(cols) >= 8:
            # the kernel writes addresses as host-order hex: little-endian on x86 and arm
            dest, gateway, mask = (int.from_bytes(bytes.fromhex(c), "little") for c in (cols[1], cols[2], cols[7]))
            routes.append((cols[0], dest, gateway, mask))
    return routes


def check_robot_route(ctx: Context) -> list[Check]:
    ip = _robot_ip(ctx)
    if ip is None:
        return []
    try:
        target = int(ipaddress.IPv4Address(ip))
    except ipaddress.AddressValueError:
        return [
            Check(
                "robot route",
                "skip",
                f"hal.franka.robot_ip {ip!r} is a name, not an IPv4 address",
                "give the controller's address (e.g. 172.16.0.2): no name lookup on the control path",
            )
        ]
    routes = [r for r in _routes(ctx) if target & r[3] == r[1]]
    if not routes:
        return [
            Check(
                "robot route",
                "fail",
                f"no route to {ip}",
                "give this PC's dedicated NIC a static address in the controller's subnet, e.g. 172.16.0.1/24",
            )
        ]
    iface, _, gateway, mask = max(routes, key=lambda r: bin(r[3]).count("1"))
    via = f" via {ipaddress.IPv4Address(gateway)}" if gateway else ""
    found = f"{ip} on {iface}{via}"
    speed = _link_speed(ctx, iface)
    if speed is not None:
        found += f", {speed} Mb/s"
    problems = []
    if gateway:
        problems.append("reached through a gateway, not a direct link")
    if mask == 0 or any(r[0] == iface and r[3] == 0 for r in _routes(ctx)):
        problems.append(f"{iface} also carries the default route (not a dedicated NIC)")
    if speed is not None and speed < LINK_SPEED_MIN_MBPS:
        problems.append(f"link below {LINK_SPEED_MIN_MBPS} Mb/s")
    if problems:
        return [
            Check(
                "robot route",
                "warn",
                found + ": " + "; ".join(problems),
                "libfranka wants a dedicated gigabit NIC cabled straight to the Control box",
            )
        ]
    return [Check("robot route", "ok", found)]


def _link_speed(ctx: Context, iface: str) -> int | None:
    try:
        speed = int(ctx.probes.path(f"/sys/class/net/{iface}/speed").read_text().strip())
    except (OSError, ValueError):  # virtual links have no speed (EINVAL on read)
        return None
    return speed if speed > 0 else None


def check_robot_version(ctx: Context) -> list[Check]:
    ip = _robot_ip(ctx)
    if ip is None:
        return []
    if not ctx.facts.get("robot_ports", {}).get(FCI_PORT):
        return [Check("robot version", "skip", "the FCI port does not answer: the server version cannot be read")]
    if ctx.config.hal.franka.driver != "panda-python":
        return [Check("robot version", "skip", "read through panda_py only")]
    if not ctx.facts.get("panda_py"):
        return [Check("robot version", "skip", "panda_py is not installed", INSTALL_FRANKA)]
    try:
        versions = ctx.probes.franka_handshake(ip, HANDSHAKE_TIMEOUT_S)
    except TimeoutError as e:
        return [
            Check(
                "robot version",
                "fail",
                f"libfranka {ctx.facts.get('libfranka', '?')}: {e}",
                "the port accepts TCP but no Franka controller answers libfranka's Connect: is "
                f"{ip} the controller (not a proxy or another host, see robot route)? is FCI active in Desk?",
            )
        ]
    except RuntimeError as e:
        incompatible = "incompatible" in str(e).lower()
        return [
            Check(
                "robot version",
                "fail",
                f"libfranka {ctx.facts.get('libfranka', '?')} cannot connect: {e}",
                "the robot's system version needs another libfranka (Franka's compatibility matrix; "
                "panda-python's release page has wheels per libfranka)"
                if incompatible
                else "is another program (the cvfd service, Desk's apps) connected? stop it and retry",
            )
        ]
    found = (
        f"robot server version {versions.get('robot')}, "
        f"gripper {versions.get('gripper', versions.get('gripper_error'))}"
    )
    expected = ctx.facts.get("server_versions")
    if expected and versions.get("robot") != expected[0]:
        return [
            Check(
                "robot version",
                "fail",
                found + f"; libfranka {ctx.facts['libfranka']} speaks {expected[0]}",
                "install the panda-python build for the robot's system version",
            )
        ]
    return [Check("robot version", "ok", found)]
