import os
import socket

from cvfd.daemon.notify import SystemdNotifier


def _listener(tmp_path):
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(2.0)
    return s, path


def test_ready_status_watchdog_stopping_reach_the_socket(tmp_path):
    sock, path = _listener(tmp_path)
    n = SystemdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "10000000", "WATCHDOG_PID": str(os.getpid())})
    assert n.enabled and n.watchdog_period_s() == 5.0
    assert n.ready("idle, no panel")
    assert sock.recv(4096) == b"READY=1\nSTATUS=idle, no panel"
    n.status("planning slot (1, 2)\nsecond line")
    assert sock.recv(4096) == b"STATUS=planning slot (1, 2) second line"
    n.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"
    n.stopping()
    assert sock.recv(4096) == b"STOPPING=1"
    n.close()
    sock.close()


def test_abstract_socket_names(tmp_path):
    name = f"cvfd-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(2.0)
    assert SystemdNotifier({"NOTIFY_SOCKET": "@" + name}).watchdog()
    assert s.recv(64) == b"WATCHDOG=1"
    s.close()


def test_outside_systemd_nothing_happens_and_nothing_breaks(tmp_path):
    n = SystemdNotifier({})
    assert not n.enabled and not n.ready() and n.watchdog_period_s() is None
    gone = SystemdNotifier({"NOTIFY_SOCKET": str(tmp_path / "nobody.sock")})
    assert gone.enabled and not gone.status("x")  # vanished socket: reported, not raised
    other = SystemdNotifier({"NOTIFY_SOCKET": str(tmp_path / "s"), "WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"})
    assert other.watchdog_period_s() is None  # the watchdog is meant for another process


def test_the_daemon_speaks_the_notify_protocol(tmp_path):
    """READY once started, STATUS on every state change, WATCHDOG from the watchdog
    thread while everything is alive, STOPPING on close."""
    from dataclasses import replace

    from cvfd.config import load_config
    from cvfd.bus.protocol import Command
    from cvfd.daemon.workstation import Workstation
    from cvfd.hal.factory import Devices
    from cvfd.perception.segmenters import build_segmenter
    from sim_backend.session import SimSession

    sock, path = _listener(tmp_path)
    cfg = load_config()
    st = cfg
    st = replace(
        st,
        daemon=replace(
            st.daemon, store_path=str(tmp_path / "s.sqlite"), data_dir=str(tmp_path), watchdog_period_s=0.05
        ),
    )
    session = SimSession.build(seed=0)
    ws = Workstation(
        st,
        Devices(session.robot, session.gripper, session.camera, session),
        build_segmenter(),
        session.model,
        notifier=SystemdNotifier({"NOTIFY_SOCKET": path}),
    )
    messages: list[bytes] = []

    def receive_until(pred, n_max=200):
        for _ in range(n_max):
            messages.append(sock.recv(4096))
            if pred(messages[-1]):
                return messages[-1]
        raise AssertionError(f"not received; got {messages[-5:]}")

    try:
        ws.start(bus=False)
        ready = receive_until(lambda m: m.startswith(b"READY=1"))
        assert b"STATUS=" in ready
        receive_until(lambda m: m == b"WATCHDOG=1")
        ws.handle_command(Command("estop", {}))
        receive_until(lambda m: m.startswith(b"STATUS=estopped"))
    finally:
        ws.close()
    receive_until(lambda m: m == b"STOPPING=1")
    sock.close()
