"""The daemon wired to the devices its configuration names."""

from __future__ import annotations

from cvfd.daemon.notify import SystemdNotifier
from cvfd.daemon.settings import CvfdConfig
from cvfd.daemon.teaching import Teacher
from cvfd.daemon.workstation import Workstation
from cvfd.perception.segmenters import build_segmenter
from cvfd.wiring import build_devices


def build_workstation(cfg: CvfdConfig, teacher: Teacher | None = None) -> Workstation:
    """The daemon for configuration ``cfg``, its devices built (:func:`build_devices`);
    with the simulator, the simulated farmer guides the arm in teach mode unless
    ``teacher`` says otherwise. Not started: the caller calls ``start()``."""
    devices = build_devices(cfg.hal)
    teacher = teacher if teacher is not None else devices.teacher
    if teacher is None and devices.sim is not None:
        from cvfd.wiring.conveyor import SimTeacher

        teacher = SimTeacher(devices.sim)
    model = devices.sim.model if devices.sim is not None else None
    return Workstation(
        cfg, devices, build_segmenter(cfg.perception), model, teacher=teacher, notifier=SystemdNotifier()
    )
