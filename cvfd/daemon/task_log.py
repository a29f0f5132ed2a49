"""Task logs: one MCAP file per task for Foxglove (``[daemon] task_logs``; on in ``cvfd sim``).

What the arm was commanded (the joint stream of every motion since the last task, up to
where it stopped), the TCP path that makes, the task's pictures and the slot pose, on
the wall clock, in ``data_dir/task_logs/<panel>/<task_id>.mcap``. Channels (JSON, Foxglove's
well-known schemas, :mod:`cvfd.skill.mcap_layout`):

=========================  ===========================  =====================================
``/cvfd/joint_states``     ``foxglove.JointStates``     the commanded arm joints, at :data:`LOG_RATE_HZ`
``/tf``                    ``foxglove.FrameTransform``  base -> TCP at the same times, base -> slot
``/cvfd/tcp_path``         ``foxglove.PosesInFrame``    one per motion, at its start: its TCP path
``/cvfd/camera``           ``foxglove.CompressedImage`` each evidence picture (JPEG), when taken
``/cvfd/slot_pose``        ``foxglove.PoseInFrame``     the slot pose the task used
=========================  ===========================  =====================================

and the metadata record ``cvfd.task_log``: ``task_id``, ``panel_id``, ``slot``, ``kind``,
``succeeded``, ``verdict``. The commanded stream is what cvfd sent at 1 kHz, thinned to
:data:`LOG_RATE_HZ`; the robot followed it within its tracking error.
"""

from __future__ import annotations

import base64
import json
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pinocchio as pin

from cvfd.hal.types import JointTrajectory
from cvfd.skill.demo_io import atomic_write, seconds_to_ns, write_json_mcap
from cvfd.skill.demonstration import TCP_FRAME
from cvfd.skill.mcap_layout import (
    pose_message,
    stamp_message,
    transform_message,
    BASE_FRAME,
    TOPIC_CAMERA,
    TOPIC_JOINT_STATES,
    TOPIC_SLOT_POSE,
    TOPIC_TCP_PATH,
    TOPIC_TF,
    joint_states_message,
    thinned,
)

#: Rate of the logged joint states (Hz): enough for the 3D view and the plots, far
#: smaller than the 1 kHz stream.
LOG_RATE_HZ = 50.0
METADATA_RECORD = "cvfd.task_log"
#: Motions kept between two tasks at most (a task has a handful; a bound for safety).
MAX_MOTIONS = 32


@dataclass(frozen=True)
class RecordedMotion:
    """One commanded motion: ``started_at`` (Unix s) and ``robot_t0_s`` (the robot's
    clock, s) when it was sent, the trajectory, and how much of it ran (s)."""

    started_at: float
    robot_t0_s: float
    trajectory: JointTrajectory
    executed_s: float


class MotionRecorder:
    """Keeps the motions sent to the robot until the next :meth:`take` (thread-safe)."""

    def __init__(self, clock: Callable[[], float] = time.time):
        self._clock = clock
        self._lock = threading.Lock()
        self._motions: list[RecordedMotion] = []

    def started(self) -> float:
        return self._clock()

    def record(self, started_at: float, robot_t0_s: float, trajectory: JointTrajectory, executed_s: float) -> None:
        motion = RecordedMotion(started_at, robot_t0_s, trajectory, executed_s)
        with self._lock:
            self._motions = [*self._motions[-(MAX_MOTIONS - 1) :], motion]

    def take(self) -> list[RecordedMotion]:
        """The motions since the last take (and forgets them)."""
        with self._lock:
            motions, self._motions = self._motions, []
        return motions


def _stamp(t: float) -> dict[str, int]:
    """A Foxglove time of float seconds ``t``."""
    return stamp_message(seconds_to_ns(t))


def _messages(
    motions: list[RecordedMotion], fk: Callable[[np.ndarray], pin.SE3], pictures, T_base_slot, t0: float
) -> list[tuple[str, float, dict[str, Any]]]:
    out: list[tuple[str, float, dict[str, Any]]] = []
    # The robot's clock orders the motions (a simulator may run faster than the wall):
    # the log's timeline is the robot's, put at the wall-clock time of the first motion.
    offset = motions[0].started_at - motions[0].robot_t0_s if motions else 0.0
    ends = [(m.started_at, offset + m.robot_t0_s + m.executed_s) for m in motions]
    if T_base_slot is not None:
        out.append(
            (TOPIC_SLOT_POSE, t0, {"timestamp": _stamp(t0), "frame_id": BASE_FRAME, "pose": pose_message(T_base_slot)})
        )
        out.append((TOPIC_TF, t0, transform_message(seconds_to_ns(t0), "slot", T_base_slot)))
    for m in motions:
        traj, start = m.trajectory, offset + m.robot_t0_s
        ran = np.flatnonzero(traj.times <= m.executed_s + 1e-9)
        step = max(1, int(round(1.0 / (LOG_RATE_HZ * traj.period_s))))
        keep = ran[::step]
        if len(keep) == 0:
            continue
        tcp = [fk(traj.q[k]) for k in keep]
        path = [pose_message(tcp[i]) for i in thinned(len(tcp))]
        out.append((TOPIC_TCP_PATH, start, {"timestamp": _stamp(start), "frame_id": BASE_FRAME, "poses": path}))
        for k, T in zip(keep, tcp, strict=True):
            t = start + float(traj.times[k])
            out.append((TOPIC_JOINT_STATES, t, joint_states_message(_stamp(t), traj.q[k])))
            out.append((TOPIC_TF, t, transform_message(seconds_to_ns(t), TCP_FRAME, T)))
    for taken_at, role, data in pictures:
        # shown when the motion before it ended (the camera waits for the arm to stop)
        t = max((end for sent, end in ends if sent <= taken_at), default=t0)
        message = {"timestamp": _stamp(t), "frame_id": role, "data": base64.b64encode(data).decode(), "format": "jpeg"}
        out.append((TOPIC_CAMERA, t, message))
    out.sort(key=lambda item: item[1])
    return out


def write_task_log(
    path: str | os.PathLike,
    info: dict[str, Any],
    motions: list[RecordedMotion],
    fk: Callable[[np.ndarray], pin.SE3],
    pictures: list[str] = (),  # type: ignore[assignment]
    T_base_slot: pin.SE3 | None = None,
) -> Path:
    """Write one task's log (atomically). ``info``: the metadata (task id, slot, kind,
    outcome); ``fk``: joint angles (7,) rad -> ``T_base_tcp``; ``pictures``: evidence JPEG
    paths (their modification time is when they were taken)."""
    loaded = []
    for p in pictures:
        try:
            loaded.append((os.path.getmtime(p), Path(p).stem.rsplit("_", 1)[-1], Path(p).read_bytes()))
        except OSError:
            continue  # a picture removed since: the rest of the log is still worth having
    starts = [m.started_at for m in motions] + [t for t, _, _ in loaded]
    t0 = min(starts) if starts else time.time()
    messages = _messages(motions, fk, loaded, T_base_slot, t0)

    timed = [(topic, seconds_to_ns(t), message) for topic, t, message in messages]
    header = {k: json.dumps(v) for k, v in info.items()}
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(target, lambda stream: write_json_mcap(stream, timed, METADATA_RECORD, header))
