"""What a panel job's steps use of the daemon around them.

:class:`JobHost` is the :class:`~cvfd.daemon.workstation.Workstation` as the job's
steps (:mod:`cvfd.daemon.job_runner`, :mod:`cvfd.daemon.job_start`) see it: they run on
its worker thread and reach the store, the bus and the machine only through it.
"""

from __future__ import annotations

import threading
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any, Callable, Protocol

from cvfd.daemon.machine import WorkstationMachine
from cvfd.daemon.sapling_tray import SaplingTray
from cvfd.daemon.settings import CvfdConfig
from cvfd.daemon.task_log import MotionRecorder
from cvfd.daemon.store import Store
from cvfd.hal.factory import Devices
from cvfd.hal.protocols import Robot
from cvfd.cell.panel import SlotId
from cvfd.perception.types import Segmenter
from cvfd.planning.robot_model import PandaModel


class JobHost(Protocol):
    """What the job's steps use of the daemon around them."""

    settings: CvfdConfig
    devices: Devices
    model: PandaModel
    segmenter: Segmenter
    machine: WorkstationMachine
    #: The robot behind the e-stop gate: every motion goes through it.
    robot: Robot
    data_dir: Path
    estop_seen: threading.Event
    closing: threading.Event
    #: The sapling tray's pods, booked in the store.
    tray: SaplingTray
    #: The motions sent since the last task (``[daemon] task_logs``), else None.
    motions: MotionRecorder | None

    def fire(self, trigger: Callable[..., Any], *args: Any) -> Any: ...
    def robot_fault(self, fault: Exception, holding: bool) -> None: ...
    def device_fault(self, message: str) -> None: ...
    def to_ready(self) -> float: ...
    def run_to_ready(self) -> None: ...
    def wait_runnable(self) -> str: ...
    def locked_store(self) -> AbstractContextManager[Store]: ...
    def publish_event(self, event: dict) -> None: ...
    def publish_status(self) -> None: ...
    def clock(self) -> float: ...
    def slot_needs_attention(self, panel_id: str, slot_id: SlotId, kind: str, reason: str, task_id: int) -> None: ...
    def mount_checked(self, reading: dict) -> None: ...
    def panel_registered(self, panel_id: str, doc: dict) -> None: ...
    def error(self, message: str) -> None: ...
