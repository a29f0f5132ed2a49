"""cvfd's Panda backend through the real driver stack (cvfd → panda-python → libfranka 0.9.2 → sockets) against
the emulated controller (``python -m sim_backend.franka_emulator``), which runs in a process of its own: libfranka
holds Python's GIL while it waits on the controller, so the two cannot share an interpreter."""

from __future__ import annotations

import gc
import itertools
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from cvfd.errors import CommunicationError, ConfigError, GripperError, ReflexError
from cvfd.hal.types import FaultKind, JointTrajectory, RobotMode

pytest.importorskip("panda_py")

_hosts = itertools.count(10)


class Emulator:
    """The emulator's process, its control channel (JSON lines on stdin / stdout), and its address."""

    def __init__(self, *args: str):
        # A loopback address of its own: libfranka's ports are fixed, and a closed one lingers.
        self.host = f"127.0.{os.getpid() % 250 + 1}.{next(_hosts) % 250 + 1}"
        command = [sys.executable, "-m", "sim_backend.franka_emulator", "--host", self.host, "--control"]
        # The idle timeout outlasts the module's longest test without a client of this
        # emulator (the rehearsal, about a minute, runs its own): at 60 s the module's
        # emulator stopped under it on a loaded machine and the tests after it failed.
        self.process = subprocess.Popen(
            [*command, "--idle-timeout", "180", "--max-seconds", "600", *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        ready = json.loads(self.process.stdout.readline())
        assert ready == {"ready": True, "host": self.host}

    def ask(self, **request) -> dict:
        self.process.stdin.write(json.dumps(request) + "\n")
        self.process.stdin.flush()
        answer = json.loads(self.process.stdout.readline())
        assert answer["ok"], answer
        return answer

    def close(self) -> None:
        try:
            self.ask(op="quit")
            self.process.wait(timeout=10)
        finally:
            if self.process.poll() is None:
                self.process.kill()


@pytest.fixture(scope="module")
def emulator():
    """One emulator for the module's tests (each leaves the arm idle: the ``panda`` fixture recovers it)."""
    emu = Emulator()
    yield emu
    emu.close()


@pytest.fixture
def panda(emulator):
    """cvfd's robot and hand connected through panda-python; closed before the emulator stops (libfranka
    aborts the process when its controller goes away under a connection that guided the arm)."""
    from cvfd.hal.franka import connect_franka
    from cvfd.hal.franka_config import FrankaConfig

    robot, hand = connect_franka(FrankaConfig(robot_ip=emulator.host))
    yield robot, hand
    if robot.mode is not RobotMode.OFFLINE:
        robot.recover()  # the next test finds the arm idle
    robot.close()  # even where a failed test's traceback still holds them
    gc.collect()


def _quintic(q0: np.ndarray, dq_total: np.ndarray, duration_s: float) -> JointTrajectory:
    """A rest-to-rest joint move by ``dq_total`` (7,) rad from ``q0`` over ``duration_s``, sampled at 1 kHz."""
    t = np.arange(0.0, duration_s + 1e-9, 0.001)
    u = t / duration_s
    shape = 10 * u**3 - 15 * u**4 + 6 * u**5
    rate = (30 * u**2 - 60 * u**3 + 30 * u**4) / duration_s
    return JointTrajectory(t, q0[None] + np.outer(shape, dq_total), np.outer(rate, dq_total))


def test_connect_reads_the_simulated_arm_through_libfranka(emulator, panda):
    robot, hand = panda
    state = robot.state()
    sim = emulator.ask(op="state")
    assert state.mode is RobotMode.IDLE and sim["mode"] == "idle"
    np.testing.assert_allclose(state.q, sim["q"], atol=1e-12)
    assert hand.width() == pytest.approx(sim["width_m"])


def test_a_planned_trajectory_runs_on_the_simulated_arm_and_its_tracking_error_is_small(emulator, panda):
    from cvfd.cell.panel import DEFAULT_PANEL_PATH, load_panel_spec
    from cvfd.perception.look import plan_view_move
    from cvfd.perception.prior import ViewConfig, slot_prior
    from cvfd.planning.robot_model import PandaModel
    from sim_backend.session import DEFAULT_T_HAND_CAM

    robot, _ = panda
    model = PandaModel()
    prior = slot_prior(load_panel_spec(DEFAULT_PANEL_PATH), (1, 2))
    move = plan_view_move(model, robot.state().q, prior, DEFAULT_T_HAND_CAM, ViewConfig())
    started = time.perf_counter()
    result = robot.execute(move.stream)
    wall_s = time.perf_counter() - started
    assert result.completed and result.fault is None
    sim = emulator.ask(op="state")
    last = sim["executions"][-1]
    # One record, as a direct execution: the arm's start, then every command (libfranka's last one repeated).
    assert last["completed"] and 0 <= last["commands"] - len(move.stream.q) <= 2
    # libfranka's rate limiter and 100 Hz filter shape the commands: the arm ends within 1e-4 rad of the plan,
    # and follows it within a few milliseconds' lag (the tracking error, sample by sample).
    assert np.abs(np.array(sim["q"]) - move.stream.q[-1]).max() < 1e-4
    path = np.array(emulator.ask(op="last_execution")["q"])[1:]  # the arm's start, then each command
    n = min(len(path), len(move.stream.q))
    tracking = np.abs(path[:n] - move.stream.q[:n]).max(axis=1)
    lag_rad = np.abs(move.stream.dq).max(axis=1)[:n] * 0.005  # 5 ms at each sample's speed
    assert np.all(tracking <= lag_rad + 1e-4), f"tracking error max {tracking.max():.2e} rad"
    print(f"tracking error: max {tracking.max():.2e} rad, p95 {np.percentile(tracking, 95):.2e} rad")
    np.testing.assert_allclose(robot.state().q, sim["q"], atol=1e-12)
    assert wall_s < 1.5 * move.stream.duration_s + 1.0, "the stream runs at about 1 kHz"


@pytest.mark.parametrize("kind", [FaultKind.COLLISION, FaultKind.JOINT_VELOCITY_LIMIT, FaultKind.JOINT_POSITION_LIMIT])
def test_a_reflex_mid_motion_arrives_as_its_fault_kind_and_recovery_clears_it(emulator, panda, kind):
    robot, _ = panda
    emulator.ask(op="reflex_in", after_s=0.25, kind=kind.value)
    q0 = robot.state().q
    result = robot.execute(_quintic(q0, np.array([0.1, 0, 0, 0, 0, 0, 0]), 0.6))
    assert not result.completed and isinstance(result.fault, ReflexError)
    assert result.fault.kind == kind.value
    assert 0.2 <= result.executed_s <= 0.3
    assert robot.state().mode is RobotMode.REFLEX and emulator.ask(op="state")["mode"] == "reflex"
    refused = robot.execute(_quintic(robot.state().q, np.zeros(7), 0.1))
    assert not refused.completed and refused.fault.kind == FaultKind.NOT_READY.value
    robot.recover()
    assert robot.state().mode is RobotMode.IDLE
    again = robot.execute(_quintic(robot.state().q, np.array([-0.05, 0, 0, 0, 0, 0, 0]), 0.4))
    assert again.completed


def test_late_commands_stop_the_motion_with_the_communication_reflex(emulator, panda):
    robot, _ = panda
    emulator.ask(op="delay_commands", n=25)  # more than the 20 in a row the controller tolerates
    result = robot.execute(_quintic(robot.state().q, np.array([0.1, 0, 0, 0, 0, 0, 0]), 0.5))
    assert not result.completed and isinstance(result.fault, CommunicationError)
    assert result.fault.kind == FaultKind.COMMUNICATION.value
    robot.recover()
    emulator.ask(op="delay_commands", n=10)  # fewer: the arm holds its command and goes on
    assert robot.execute(_quintic(robot.state().q, np.array([-0.1, 0, 0, 0, 0, 0, 0]), 0.5)).completed


def test_a_teach_session_records_what_the_person_guided(emulator, panda):
    robot, hand = panda
    q0 = robot.state().q
    goal = q0 + np.array([0.25, -0.1, 0.0, 0.1, 0.0, 0.0, 0.0])
    robot.start_guiding()
    assert robot.state().mode is RobotMode.GUIDING
    emulator.ask(op="guide_to", q=goal.tolist(), duration_s=1.0)
    deadline = time.monotonic() + 10.0
    while np.abs(robot.state().q - goal).max() > 1e-9 and time.monotonic() < deadline:
        time.sleep(0.05)
    recording = robot.stop_guiding()
    assert robot.state().mode is RobotMode.IDLE
    assert len(recording.q) >= 1000  # 1 kHz over at least the guided second
    np.testing.assert_allclose(recording.q[0], q0, atol=1e-9)
    np.testing.assert_allclose(recording.q[-1], goal, atol=1e-9)
    assert np.all(np.diff(recording.t) > 0)
    assert recording.gripper_width_m is not None and np.allclose(recording.gripper_width_m, hand.width(), atol=1e-6)


def test_the_hand_homes_moves_and_grasps_and_a_grasp_on_nothing_fails(emulator, panda):
    _, hand = panda
    hand.homing()
    assert hand.width() == pytest.approx(0.08)
    hand.move(0.05, 0.1)
    assert hand.width() == pytest.approx(0.05)
    emulator.ask(op="hold_object", width_m=0.03)
    held = hand.grasp(0.03, 0.05, 20.0, 0.005, 0.005)
    assert held.held and held.width_m == pytest.approx(0.03, abs=1e-6)
    assert emulator.ask(op="state")["held"] is not None
    driver = hand._hand  # libfranka's Gripper: what cvfd's HAL does not use of it
    assert driver.read_once().is_grasped and driver.stop()
    hand.move(0.06, 0.1)  # opening lets go
    assert emulator.ask(op="state")["held"] is None and not driver.read_once().is_grasped
    missed = hand.grasp(0.03, 0.05, 20.0, 0.005, 0.005)  # nothing between the fingers now
    assert not missed.held and missed.width_m < 0.03 - 0.005


_TWO_READERS = """
import sys, threading, time
from cvfd.hal.franka import connect_franka
from cvfd.hal.franka_config import FrankaConfig
robot, _ = connect_franka(FrankaConfig(robot_ip=sys.argv[1]))
reads = [0, 0]
def read(i):
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        robot.state()
        reads[i] += 1
threads = [threading.Thread(target=read, args=(i,)) for i in range(2)]
for t in threads:
    t.start()
for t in threads:
    t.join()
print(min(reads))
robot.close()
"""


def test_two_threads_read_the_state_at_once(emulator):
    """The daemon's watchdog and its worker both read the state; panda-python's reader never returned when two
    threads called it at once, holding the GIL (FrankaRobot serialises them). In a process of its own, so that
    a hang fails the test instead of the suite."""
    done = subprocess.run(
        [sys.executable, "-c", _TWO_READERS, emulator.host], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert int(done.stdout.split()[-1]) > 50, "each thread read many states"


def test_a_closed_backend_reports_a_lost_connection(emulator, panda):
    robot, hand = panda
    robot.close()
    with pytest.raises(CommunicationError, match="close"):
        robot.state()
    assert robot.mode is RobotMode.OFFLINE
    with pytest.raises(GripperError, match="close"):
        hand.width()


def test_the_emulator_serves_loopback_only():
    from sim_backend.franka_emulator import EmulatorConfig

    with pytest.raises(ConfigError, match="loopback"):
        EmulatorConfig(host="0.0.0.0")


@pytest.mark.slow
def test_the_rehearsal_gives_the_direct_simulators_outcomes(tmp_path, capsys):
    """``cvfd sim`` and ``cvfd sim --franka``, one slot a job, as fast as they go: the daemon in its own process
    is taught by the farmer guiding the arm in panda-python's teaching mode, transplants and harvests through
    libfranka, and the judge (who maps libfranka's clock onto the simulated one) finds what it found on the
    simulated devices."""
    from cvfd.cli.sim import run_sim

    def verdicts(summary: dict) -> dict:
        jobs = summary["jobs"]
        return {job: [(t["slot"], t["verdict"], t["judge"]) for t in jobs[job]["tasks"]] for job in jobs}

    assert run_sim(tmp_path / "direct", seed=0, max_slots=1) == 0
    direct = json.loads((tmp_path / "direct" / "summary.json").read_text())
    host = f"127.0.{os.getpid() % 250 + 1}.{next(_hosts) % 250 + 1}"
    code = run_sim(tmp_path / "franka", seed=0, max_slots=1, franka_host=host)
    out = capsys.readouterr().out
    assert code == 0, out
    assert "farmer taught a transplant" in out and "farmer taught a harvest" in out
    rehearsal = json.loads((tmp_path / "franka" / "summary.json").read_text())
    assert verdicts(rehearsal) == verdicts(direct) and set(verdicts(direct)) == {"transplant", "harvest"}
    for job in ("transplant", "harvest"):
        task = rehearsal["jobs"][job]["tasks"][0]
        assert task["judge"] == "success" and task["daemon_succeeded"], task
        assert task["metrics"]["motion_s"] > 1.0, "the task's motion ran (on libfranka's clock)"
    timing = rehearsal["emulated_controller"]
    assert timing["commands"] > 1000 and timing["state_rate_hz"] > 500
    assert sys.getswitchinterval() == pytest.approx(0.005), "the emulator gave Python's switch interval back"


def test_the_messages_have_libfrankas_sizes_and_offsets():
    from sim_backend.franka_emulator import wire

    assert (wire.ROBOT_STATE.itemsize, wire.ROBOT_COMMAND.itemsize, wire.GRIPPER_STATE.itemsize) == (2373, 370, 23)
    # Offsets libfranka 0.9.2's binary reads (the motion generator's and controller's modes, the joints).
    offsets = {name: wire.ROBOT_STATE.fields[name][1] for name in ("q", "motion_generator_mode", "robot_mode")}
    assert offsets == {"q": 1184, "motion_generator_mode": 2280, "robot_mode": 2364}
    assert wire.ROBOT_COMMAND.fields["tau_J_d"][1] == 314
    assert wire.ROBOT_REQUEST_SIZE[wire.RobotCommand.MOVE] == wire.ROBOT_HEADER.itemsize + wire.MOVE.itemsize


def test_a_client_of_another_protocol_version_is_refused(emulator):
    import socket

    from sim_backend.franka_emulator import wire

    with socket.create_connection((emulator.host, wire.ROBOT_PORT), timeout=5.0) as s:
        header = np.array((wire.RobotCommand.CONNECT, 0, 16), dtype=wire.ROBOT_HEADER).tobytes()
        s.sendall(header + np.array((4, 40000), dtype=wire.CONNECT).tobytes())  # libfranka 0.8's version
        answer = s.recv(64)
    assert len(answer) == 15 and answer[12] == 1, "kIncompatibleLibraryVersion"
    assert int.from_bytes(answer[13:15], "little") == wire.ROBOT_VERSION


def test_libfrankas_clock_maps_onto_the_simulated_one():
    """libfranka's clock is the state's message id (ms), which runs on while the simulated arm stands still;
    the judge finds a task's executions through this mapping."""
    from sim_backend.franka_emulator.clock_map import ClockMap

    clock, sim_s = ClockMap(), 0.0
    for tick in range(1, 2001):
        if 500 < tick <= 1500:
            sim_s += 0.001  # a motion: 1 ms a tick
        if tick == 1700:
            sim_s += 0.3  # a hand action: its simulated time at once
        clock.book(tick, sim_s)
    at = [clock.simulated_time_at(t, default_s=-1.0) for t in (0.2, 0.6, 1.0, 1.5, 1.6, 1.75, 2.0)]
    np.testing.assert_allclose(at, [0.0, 0.1, 0.5, 1.0, 1.0, 1.3, 1.3], atol=1e-9)
    assert len(clock) <= 6, "a motion's ticks are kept as the ends of their line"
    assert ClockMap().simulated_time_at(1.0, default_s=7.0) == 7.0
