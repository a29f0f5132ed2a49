"""The Franka Hand's service as libfranka 0.9.2's ``Gripper`` sees it, served from a :class:`~sim_backend.gripper.SimGripper`.

TCP commands on ``(host, gripper_port)``: Connect (protocol version 3), Homing, Move, Grasp, Stop; each answered
when its action is done: the simulated hand's fingers take their travel time on the simulated clock, and the
answer waits as long on the wall clock (:func:`timed`). Stop does nothing (no action is left to stop by then). The hand's
state (width, the widest opening, ``is_grasped``) goes over UDP to the port named in Connect at
``EmulatorConfig.gripper_state_rate_hz``. A grasp is answered ``kSuccess`` when the fingers stop within the
epsilons of the width asked for (libfranka returns True), ``kUnsuccessful`` otherwise (False); a command the
simulated hand refuses (a width out of range, a move closing onto an object) is ``kFail``, which libfranka raises
as "Command failed!".
"""

from __future__ import annotations

import logging
import socket
import threading
import time

import numpy as np

from cvfd.errors import GripperError
import sim_backend.franka_emulator.wire as wire
from sim_backend.franka_emulator.robot_service import EmulatorConfig
from sim_backend.franka_emulator.service import SocketService, clients
from sim_backend.gripper import SimGripper

_log = logging.getLogger(__name__)

#: The longest (s) a hand action is let to take on the wall clock (homing the fingers both ways: 1.6 s).
MAX_ACTION_WALL_S = 3.0


def timed(gripper: SimGripper, lock, action, real_time_factor: float | None = 1.0):
    """``action()`` on the simulated hand under ``lock``, then as long on the wall clock as it took on the
    simulated one (the fingers' travel at their speed), divided by ``real_time_factor`` (None: no wait): the
    real hand answers when its fingers got there, and the arm's stream (teaching mode's log included) goes on
    meanwhile. An action that raises returns at once."""
    with lock:
        t0 = gripper.robot.clock.now_s
        result = action()
        took_s = gripper.robot.clock.now_s - t0
    if real_time_factor is not None:
        time.sleep(min(max(took_s, 0.0) / real_time_factor, MAX_ACTION_WALL_S))
    return result


class GripperService(SocketService):
    """The emulated hand (module doc); ``lock`` serialises it with the robot service (they share a world)."""

    def __init__(self, gripper: SimGripper, config: EmulatorConfig = EmulatorConfig(), lock=None):
        super().__init__()
        self.gripper = gripper
        self.config = config
        self._lock = lock if lock is not None else threading.RLock()
        self._udp_target: tuple[str, int] | None = None
        self._grasped = False

    def start(self) -> GripperService:
        self._open(self.config.host, self.config.gripper_port, self._serve_tcp, self._stream_states, "franka-hand")
        return self

    def _serve_tcp(self) -> None:
        assert self._tcp is not None
        for client in clients(self._tcp, self._closed):
            client.settimeout(0.1)
            try:
                self._serve_client(client)
            finally:
                self._udp_target = None
                client.close()

    def _serve_client(self, client: socket.socket) -> None:
        buffer = b""
        header_size = wire.GRIPPER_HEADER.itemsize
        while not self._closed.is_set():
            try:
                chunk = client.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            if not chunk:
                return
            buffer += chunk
            while len(buffer) >= header_size:
                header = np.frombuffer(buffer[:header_size], dtype=wire.GRIPPER_HEADER)[0]
                size = int(header["size"])
                if len(buffer) < size:
                    break
                request, buffer = buffer[:size], buffer[size:]
                command, command_id = int(header["command"]), int(header["command_id"])
                status: int
                if size != wire.GRIPPER_REQUEST_SIZE.get(command):  # unknown commands too
                    _log.warning("franka emulator: hand command %d of %d bytes rejected", command, size)
                    status, body = wire.GripperStatus.FAIL, b""
                else:
                    status, body = self._handle(client, command, request[header_size:])
                client.sendall(wire.gripper_response(command, command_id, status, body))

    def _handle(self, client: socket.socket, command: int, body: bytes) -> tuple[int, bytes]:
        """The status (and body) answering one request."""
        ok, fail = wire.GripperStatus.SUCCESS, wire.GripperStatus.FAIL
        if command == wire.GripperCommand.CONNECT:
            version = int(np.frombuffer(body, dtype=wire.CONNECT)[0]["version"])
            answer = wire.GRIPPER_VERSION.to_bytes(2, "little")
            if version != wire.GRIPPER_VERSION:
                return 1, answer
            self._udp_target = (client.getpeername()[0], int(np.frombuffer(body, dtype=wire.CONNECT)[0]["udp_port"]))
            return ok, answer
        g = self.gripper
        try:
            if command == wire.GripperCommand.HOMING:
                timed(g, self._lock, g.homing, self.config.real_time_factor)
                self._grasped = False
            elif command == wire.GripperCommand.MOVE:
                move = np.frombuffer(body, dtype=wire.GRIPPER_MOVE)[0]
                self._grasped = False
                timed(
                    g,
                    self._lock,
                    lambda: g.move(float(move["width"]), float(move["speed"])),
                    self.config.real_time_factor,
                )
            elif command == wire.GripperCommand.GRASP:
                r = np.frombuffer(body, dtype=wire.GRIPPER_GRASP)[0]
                width, inner, outer = float(r["width"]), float(r["epsilon_inner"]), float(r["epsilon_outer"])
                result = timed(
                    g,
                    self._lock,
                    lambda: g.grasp(width, float(r["speed"]), float(r["force"]), inner, outer),
                    self.config.real_time_factor,
                )
                self._grasped = result.held
                return (ok if result.held else wire.GripperStatus.UNSUCCESSFUL), b""
            elif command == wire.GripperCommand.STOP:
                pass  # the simulated hand's actions are over by the time a stop can come
            else:
                _log.warning("franka emulator: unknown hand command %d", command)
                return fail, b""
        except GripperError as e:
            _log.info("franka emulator: the hand refused a command: %s", e)
            return fail, b""
        except Exception:  # every request is answered: libfranka waits for its answer forever
            _log.exception("franka emulator: hand command %d failed", command)
            return fail, b""
        return ok, b""

    def _stream_states(self) -> None:
        assert self._udp is not None
        period = 1.0 / self.config.gripper_state_rate_hz
        message_id = 0
        while not self._closed.is_set():
            target = self._udp_target
            if target is not None:
                message_id += 1
                s = np.zeros((), dtype=wire.GRIPPER_STATE)
                with self._lock:
                    s["width"] = self.gripper.width()
                    s["max_width"] = self.gripper.max_width_m
                    s["is_grasped"] = self._grasped and self.gripper.held_object() is not None
                s["message_id"] = message_id
                s["temperature"] = 30
                try:
                    self._udp.sendto(s.tobytes(), target)
                except OSError:
                    pass
            time.sleep(period)
