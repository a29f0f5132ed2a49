"""The simulated cell's devices: a :class:`~sim_backend.session.SimSession` built from
the configuration's ``[hal]`` (panel spec, seed, camera noise, pacing, ``[hal.sim]``
conditions) behind the HAL protocols."""

from __future__ import annotations

from pathlib import Path

from cvfd.hal.factory import Devices, HalConfig
from sim_backend.camera import SimCameraConfig
from sim_backend.session import SimSession


def build_sim_devices(config: HalConfig = HalConfig()) -> Devices:
    """The simulated robot, hand and camera, with their session (ground truth for the
    entry points and the judge only)."""
    spec = Path(config.sim_panel_spec) if config.sim_panel_spec else None
    # The camera reports the configured hand-eye; it renders from it times the mount's
    # error ([hal.sim]), which cvfd is never told.
    session = SimSession.build(
        spec,
        seed=config.sim_seed,
        camera_config=SimCameraConfig(noise=config.sim_camera_noise),
        T_hand_cam=config.T_hand_cam,
        real_time_factor=config.sim_real_time_factor or None,
        conditions=config.sim,
    )
    return Devices(session.robot, session.gripper, session.camera, session)
