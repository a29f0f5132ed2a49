"""The rehearsal's camera and farmer: the simulated cell's D415 and farmer, reached over a socket.

In the rehearsal before a real cell (docs/real-cell.md) cvfd drives the arm and the hand through the real driver
stack (``[hal] robot = gripper = "franka"``) against the emulated controller, which runs with the simulated world
in a process of its own (``sim_backend.franka_emulator``); the wrist camera renders that world, so its frames come
from there too: ``[hal] camera = "sim-link"``, at ``[hal] sim_link_address``. The protocol (one JSON line per
request and answer, a frame's pixels as raw bytes after it) is the emulator's ``cell_service``. Nothing here imports
the simulator.
"""

from __future__ import annotations

import json
import socket
import threading
from collections.abc import Callable

import numpy as np
import pinocchio as pin

from cvfd.errors import CameraError, CommunicationError, ConfigError
from cvfd.hal.types import CameraIntrinsics, RgbdFrame
from cvfd.screw.se3 import pose_from_xyz_quat

#: How long (s) one request may take (a farmer's guided task takes tens of seconds).
REQUEST_TIMEOUT_S = 300.0


def parse_address(address: str) -> tuple[str, int]:
    """``"host:port"`` -> (host, port); raises :class:`~cvfd.errors.ConfigError` saying what is wrong."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"hal.sim_link_address: expected host:port (e.g. 127.0.0.1:1339), got {address!r}")
    return host, int(port)


class SimLink:
    """One connection to the emulated cell; requests are serialised (one in flight)."""

    def __init__(self, address: str, timeout_s: float = REQUEST_TIMEOUT_S):
        host, port = parse_address(address)
        try:
            self._socket = socket.create_connection((host, port), timeout=5.0)
        except OSError as e:
            raise CommunicationError(
                f"cannot reach the emulated cell at {address} ({e}): start it first "
                "(python -m sim_backend.franka_emulator, or cvfd sim --franka)"
            ) from e
        self._socket.settimeout(timeout_s)
        self._stream = self._socket.makefile("rwb")
        self._lock = threading.Lock()
        self.address = address

    def request(self, payload_bytes: Callable[[dict], int] | None = None, **request) -> tuple[dict, bytes]:
        """Send ``request``; the answer, and ``payload_bytes(answer)`` raw bytes after it."""
        with self._lock:
            try:
                self._stream.write(json.dumps(request).encode() + b"\n")
                self._stream.flush()
                answer = json.loads(self._stream.readline() or b"{}")
                size = payload_bytes(answer) if payload_bytes is not None and answer.get("ok") else 0
                payload = self._stream.read(size) if size else b""
            except (OSError, ValueError) as e:
                raise CommunicationError(
                    f"the emulated cell at {self.address} did not answer {request['op']!r}: {e}"
                ) from e
        if len(payload) != size:
            raise CommunicationError(f"the emulated cell at {self.address} closed the connection mid-frame")
        return answer, payload

    def close(self) -> None:
        self._stream.close()
        self._socket.close()


class SimLinkCamera:
    """The simulated D415 over :class:`SimLink` (a :class:`cvfd.hal.protocols.Camera`)."""

    def __init__(self, link: SimLink):
        self._link = link
        answer, _ = link.request(op="camera")
        k = answer["intrinsics"]
        self._intrinsics = CameraIntrinsics(
            int(k["width"]), int(k["height"]), k["fx"], k["fy"], k["cx"], k["cy"], tuple(k["distortion"])
        )
        self._T_hand_cam = pose_from_xyz_quat([*answer["position_m"], *answer["quaternion"]], "hand-eye")

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    @property
    def T_hand_cam(self) -> pin.SE3:
        return pin.SE3(self._T_hand_cam)

    def capture(self) -> RgbdFrame:
        def size(answer: dict) -> int:
            return int(answer["height"]) * int(answer["width"]) * (3 + 4)

        try:
            answer, payload = self._link.request(size, op="capture")
        except CommunicationError as e:
            raise CameraError(f"no frame from the emulated cell's camera: {e}") from e
        if not answer.get("ok"):
            raise CameraError(answer.get("error", "the emulated cell's camera gave no frame"))
        h, w = int(answer["height"]), int(answer["width"])
        color = np.frombuffer(payload[: h * w * 3], dtype=np.uint8).reshape(h, w, 3).copy()
        depth = np.frombuffer(payload[h * w * 3 :], dtype="<f4").reshape(h, w).astype(np.float32)
        return RgbdFrame(t_s=float(answer["t_s"]), color=color, depth_m=depth, intrinsics=self._intrinsics)


class SimLinkTeacher:
    """``teacher(kind, slot_id, pod_cell)`` for the daemon: the emulated cell's farmer guides the arm."""

    def __init__(self, link: SimLink):
        self._link = link

    def __call__(self, kind: str, slot_id, pod_cell: int | None) -> None:
        answer, _ = self._link.request(op="teach", kind=kind, slot=list(slot_id), pod_cell=pod_cell)
        if not answer.get("ok"):
            raise RuntimeError(f"the simulated farmer could not teach: {answer.get('error')}")
