"""The rest of the emulated cell for a daemon in another process: the wrist camera's frames and the farmer's hands.

With the arm and the hand behind libfranka (:class:`~sim_backend.franka_emulator.FrankaEmulator`), the daemon runs
in a process of its own, away from the simulated world; this service is its way to what else lives there, over
one TCP connection on ``(host, port)``. Requests are one JSON line; answers one JSON line with ``"ok"``:

- ``{"op": "camera"}``: the D415's intrinsics (pixels) and hand-eye (``position_m``, ``quaternion`` xyzw);
- ``{"op": "capture"}``: ``t_s``, ``height``, ``width``, then ``color`` (H * W * 3 bytes, RGB) and ``depth_m``
  (H * W float32, little-endian) follow the line as raw bytes;
- ``{"op": "teach", "kind": K, "slot": [tube, slot], "pod_cell": N or null}``: the simulated farmer guides the
  arm through the task (while the daemon holds it in teaching mode) and presses the hand's buttons; answered
  when done.

The client side is :mod:`cvfd.hal.sim_link`.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time

import numpy as np

from cvfd.errors import CameraError
from cvfd.hal.types import CONTROL_PERIOD_S, ExecutionResult
from cvfd.screw.se3 import pose_to_xyz_quat
from sim_backend.franka_emulator.gripper_service import timed
from sim_backend.franka_emulator.robot_service import RobotService
from sim_backend.franka_emulator.service import clients
from sim_backend.session import SimSession

_log = logging.getLogger(__name__)

#: How long (s) a guided stroke may take beyond its samples before the farmer gives up.
GUIDE_MARGIN_S = 5.0


class GuidedArm:
    """The arm as the farmer's hands meet it behind the emulator: torque controlled by the daemon's teaching
    mode, moved along the samples given (:meth:`RobotService.guide_along`). Has what
    :meth:`~sim_backend.farmer.Farmer.move_arm` uses of a robot."""

    def __init__(self, service: RobotService):
        self._service = service

    def state(self):
        return self._service.robot.state()

    def guide_along(self, q_samples: np.ndarray) -> ExecutionResult:
        samples = np.atleast_2d(np.asarray(q_samples, dtype=float))
        self._service.guide_along(samples)
        deadline = time.monotonic() + len(samples) * CONTROL_PERIOD_S * 4 + GUIDE_MARGIN_S
        while self._service.guiding_left and time.monotonic() < deadline:
            time.sleep(0.01)
        q = self._service.robot.state().q
        done = self._service.guiding_left == 0 and np.abs(q - samples[-1]).max() < 1e-9
        return ExecutionResult(done, len(samples) * CONTROL_PERIOD_S, q, None)

    def hold(self, duration_s: float) -> None:
        n = max(1, int(round(duration_s / CONTROL_PERIOD_S)))
        self.guide_along(np.repeat(self.state().q[None], n, axis=0))


class CellService:
    """Serves :class:`SimSession`'s camera and farmer (module doc); ``start()`` / ``close()``."""

    def __init__(self, session: SimSession, robot: RobotService, host: str, port: int, lock, seed: int = 0):
        self.session = session
        self._robot = robot
        self._address = (host, port)
        self._lock = lock
        self._seed = seed
        self._closed = threading.Event()
        self._server: socket.socket | None = None
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        assert self._server is not None
        return int(self._server.getsockname()[1])

    def start(self) -> CellService:
        self._server = socket.create_server(self._address)
        self._server.settimeout(0.1)
        self._thread = threading.Thread(target=self._serve, name="franka-emulator-cell", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._closed.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._server is not None:
            self._server.close()

    def _serve(self) -> None:
        assert self._server is not None
        for client in clients(self._server, self._closed):
            threading.Thread(target=self._serve_client, args=(client,), daemon=True).start()

    def _serve_client(self, client: socket.socket) -> None:
        with client, client.makefile("rwb") as stream:
            for line in stream:
                try:
                    request = json.loads(line)
                    answer, payload = self._answer(request)
                except Exception as e:  # noqa: BLE001 - the daemon gets the reason, the cell serves on
                    _log.warning("franka emulator: cell request failed: %s", e)
                    answer, payload = {"ok": False, "error": f"{type(e).__name__}: {e}"}, b""
                stream.write(json.dumps(answer).encode() + b"\n" + payload)
                stream.flush()

    def _answer(self, request: dict) -> tuple[dict, bytes]:
        op, camera = request.get("op"), self.session.camera
        if op == "camera":
            k = camera.intrinsics
            position, quaternion = np.split(pose_to_xyz_quat(camera.T_hand_cam), [3])
            intrinsics = {
                "width": k.width,
                "height": k.height,
                "fx": k.fx,
                "fy": k.fy,
                "cx": k.cx,
                "cy": k.cy,
                "distortion": list(k.distortion),
            }
            return {
                "ok": True,
                "intrinsics": intrinsics,
                "position_m": position.tolist(),
                "quaternion": quaternion.tolist(),
            }, b""
        if op == "capture":
            try:
                with self._lock:
                    frame = camera.capture()
            except CameraError as e:
                return {"ok": False, "error": str(e), "camera_error": True}, b""
            color = np.ascontiguousarray(frame.color, dtype=np.uint8).tobytes()
            depth = np.ascontiguousarray(frame.depth_m, dtype="<f4").tobytes()
            h, w = frame.depth_m.shape
            return {"ok": True, "t_s": frame.t_s, "height": h, "width": w}, color + depth
        if op == "teach":
            s = self.session
            farmer = s.farmer(seed=self._seed)
            slot = tuple(request["slot"])
            if request["kind"] == "transplant":
                strokes = farmer.transplant_strokes(s.pod_pose(int(request["pod_cell"])), s.workcell.slot_pose(slot))
            else:
                strokes = farmer.harvest_strokes(s.workcell.slot_pose(slot), s.workcell.T_base_collection_tray)
            hand = _LockedHand(s.gripper, self._lock, self._robot.config.real_time_factor)
            farmer.move_arm(GuidedArm(self._robot), hand, strokes)
            return {"ok": True}, b""
        return {"ok": False, "error": f"unknown op {op!r}"}, b""


class _LockedHand:
    """The simulated hand as the farmer presses its buttons: each action under the emulator's lock (the robot
    service steps the same world) and as long on the wall clock as the fingers take (:func:`timed`)."""

    def __init__(self, gripper, lock, real_time_factor: float | None):
        self._gripper, self._lock, self._factor = gripper, lock, real_time_factor

    def grasp(self, *args, **kwargs):
        return timed(self._gripper, self._lock, lambda: self._gripper.grasp(*args, **kwargs), self._factor)

    def move(self, *args, **kwargs):
        return timed(self._gripper, self._lock, lambda: self._gripper.move(*args, **kwargs), self._factor)
