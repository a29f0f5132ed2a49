"""The two cells cvfd runs on, wired: the real one (the HAL's Franka and RealSense
backends) and the simulated one (``sim_backend``'s workstation, conveyor, farmer and
judge). The wiring sits above the layers it joins: the HAL never imports the
simulator, and the simulator imports nothing above the pipeline; this package and the
entry points may import both.

:func:`build_devices` builds the devices a configuration's ``[hal]`` names; the rest
of the simulated cell (the conveyor that talks to the daemon over Zenoh, the farmer's
hands in teach mode, the judge) is in :mod:`cvfd.wiring.conveyor`.
"""

from __future__ import annotations

from cvfd.hal.factory import Devices, HalConfig, connect_real_devices, connect_rehearsal_devices

__all__ = ["Devices", "build_devices", "connect_real_devices"]


def build_devices(config: HalConfig = HalConfig()) -> Devices:
    """The devices ``config`` names (``cell`` real, rehearsal or sim), connected and ready;
    a real device that cannot be reached raises a :class:`~cvfd.errors.CvfdError` saying
    which and why."""
    if config.cell == "real":
        return connect_real_devices(config)
    if config.cell == "rehearsal":
        return connect_rehearsal_devices(config)
    from cvfd.wiring.simulated import build_sim_devices

    return build_sim_devices(config)
