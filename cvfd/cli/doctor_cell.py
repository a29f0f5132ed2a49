"""``cvfd doctor``'s checks of the configured cell: the configuration (loads, speed,
hand-eye), the camera, the store's folders and the Zenoh bus."""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

from cvfd.cli.doctor_probes import DOCS, Check, Context, Status, _bounded, _try_connect, _version_tuple
from cvfd.errors import CvfdError

#: The RealSense device query runs on a thread, abandoned after this.
DEVICE_QUERY_TIMEOUT_S = 5.0
#: Free space the store and captures should have (captures: a few MB per task).
FREE_SPACE_MIN_BYTES = 1 << 30


# --- configuration -----------------------------------------------------------------
def check_config(ctx: Context) -> list[Check]:
    from cvfd.config import DEFAULT_CONFIG_PATH, load_config

    shown = ctx.config_path or DEFAULT_CONFIG_PATH
    try:
        ctx.config = load_config(ctx.config_path)
    except CvfdError as e:
        return [
            Check(
                "config",
                "fail",
                f"{shown} does not load: {e}",
                "fix the file; cvfd config check FILE names each bad key",
            )
        ]
    hal = ctx.config.hal
    note = ""
    if ctx.config_path is None and ctx.probes.path("/etc/cvfd/cvfd.toml").is_file():
        note = "the service reads /etc/cvfd/cvfd.toml: cvfd doctor --config /etc/cvfd/cvfd.toml"
    what = {"sim": "the simulated workstation", "real": "the real cell"}[hal.cell]
    return [
        Check(
            "config",
            "ok",
            f"{shown} loads: {what} (robot {hal.robot}, gripper {hal.gripper}, camera {hal.camera})",
            note,
        )
    ]


def check_speed(ctx: Context) -> list[Check]:
    if not ctx.real:
        return []
    planned, ceiling = ctx.config.time_scaling.speed_factor, ctx.config.hal.franka.max_speed_factor
    found = f"motions planned at {planned:g} of the Panda's limits, the driver's ceiling {ceiling:g}"
    # A speed above the cap never gets here: load_config refuses it (check_config says why).
    return [Check("speed", "ok", found)]


def check_hand_eye(ctx: Context) -> list[Check]:
    from cvfd.hal.factory import HalConfig

    if not ctx.real:
        return []  # the simulator mounts its camera where the config says
    hal, default = ctx.config.hal, HalConfig()
    found = f"camera at {list(hal.hand_eye_position_m)} m in panda_hand"
    if (hal.hand_eye_position_m, hal.hand_eye_quaternion) == (default.hand_eye_position_m, default.hand_eye_quaternion):
        return [
            Check(
                "hand-eye",
                "warn",
                found + ": the shipped default, not this cell's",
                f"calibrate: cvfd calibrate hand-eye --config {ctx.config_path or 'FILE'} --write ({DOCS}, section 6)",
            )
        ]
    return [Check("hand-eye", "ok", found)]


# --- the camera ------------------------------------------------------------------------------------
def check_camera(ctx: Context) -> list[Check]:
    if not ctx.real:
        return [Check("camera", "skip", "the simulator renders its own images")]
    if not ctx.facts.get("pyrealsense2"):
        return [Check("camera", "skip", "pyrealsense2 does not import")]
    serial = ctx.config.hal.realsense.serial
    try:
        devices = _bounded(ctx.probes.realsense_devices, DEVICE_QUERY_TIMEOUT_S, "RealSense device query")
    except TimeoutError as e:
        return [Check("camera", "fail", str(e), "a camera stuck in a bad state: replug it (or power-cycle the hub)")]
    if not devices:
        return [
            Check(
                "camera",
                "fail",
                "librealsense sees no camera",
                "plug the D415 into a USB 3 port; install librealsense's udev rules "
                "(99-realsense-libusb.rules) and replug; lsusb -d 8086:0ad3 should list it",
            )
        ]
    listed = ", ".join(f"{d.get('name', '?')} {d.get('serial', '?')}" for d in devices)
    if serial:
        chosen = next((d for d in devices if d.get("serial") == serial), None)
        if chosen is None:
            return [
                Check(
                    "camera",
                    "fail",
                    f"serial {serial} is not among: {listed}",
                    "set hal.realsense.serial to the wrist camera's serial (rs-enumerate-devices -s)",
                )
            ]
    elif len(devices) > 1:
        return [
            Check(
                "camera",
                "fail",
                f"{len(devices)} cameras and no serial configured: {listed}",
                "set hal.realsense.serial to the wrist camera's",
            )
        ]
    else:
        chosen = devices[0]
    name = chosen.get("name", "?")
    lines = [
        Check(
            "camera",
            "ok" if "D415" in name else "warn",
            f"{name}, serial {chosen.get('serial', '?')}",
            "" if "D415" in name else "cvfd's noise model and depth settings are the D415's",
        )
    ]
    lines += _camera_usb(chosen) + _camera_firmware(chosen)
    return lines


def _camera_usb(dev: dict[str, str]) -> list[Check]:
    usb = dev.get("usb")
    if usb is None:
        return [Check("camera usb", "skip", "the camera does not report its USB type")]
    if usb.startswith("3"):
        return [Check("camera usb", "ok", f"USB {usb}")]
    return [
        Check(
            "camera usb",
            "fail",
            f"USB {usb}: USB 2 cuts the D415's modes and frame rates",
            "use a USB 3 port (blue) and a USB 3 cable, no hub",
        )
    ]


def _camera_firmware(dev: dict[str, str]) -> list[Check]:
    fw, recommended = dev.get("firmware"), dev.get("recommended_firmware")
    if fw is None:
        return [Check("camera firmware", "skip", "the camera does not report its firmware")]
    if recommended is None:
        return [Check("camera firmware", "ok", f"firmware {fw} (no recommendation from librealsense)")]
    if _version_tuple(fw) < _version_tuple(recommended):
        return [
            Check(
                "camera firmware",
                "warn",
                f"firmware {fw}, librealsense recommends {recommended}",
                "update it (realsense-viewer, or rs-fw-update with the image for this librealsense)",
            )
        ]
    return [Check("camera firmware", "ok", f"firmware {fw} (recommended {recommended})")]


# --- store and bus -------------------------------------------------------------------------------
def _writable(path: Path) -> tuple[bool, str]:
    """Whether ``path`` (a folder) is writable or could be created; in words."""
    if path.is_dir():
        return os.access(path, os.W_OK | os.X_OK), f"{path} exists"
    parent = next((p for p in path.parents if p.exists()), None)
    if parent is None or not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        return False, f"{path} does not exist and {parent} is not a writable folder"
    return True, f"{path} does not exist yet ({parent} is writable)"


def check_store(ctx: Context) -> list[Check]:
    if ctx.config is None:
        return []
    d = ctx.config.daemon
    lines = []
    for name, folder in (("store", Path(d.store_path).parent), ("data dir", Path(d.data_dir))):
        ok, found = _writable(folder)
        if not ok:
            lines.append(
                Check(
                    name,
                    "fail" if ctx.real else "warn",
                    found + " (not writable by this user)",
                    "the service's StateDirectory=cvfd makes /var/lib/cvfd for user cvfd: run the doctor "
                    f"as the service would ({DOCS}, section 5) or fix the ownership",
                )
            )
            continue
        existing = folder if folder.exists() else next(p for p in folder.parents if p.exists())
        free = shutil.disk_usage(existing).free
        status: Status = "ok" if free >= FREE_SPACE_MIN_BYTES else "warn"
        lines.append(
            Check(
                name,
                status,
                f"{found}, {free / 2**30:.1f} GiB free",
                "" if status == "ok" else "captures fill the disk: free some space",
            )
        )
    return lines


def check_zenoh(ctx: Context) -> list[Check]:
    if ctx.config is None:
        return []
    from cvfd.bus.transport import zenoh_config

    bus = ctx.config.zenoh
    lines = []
    for key, short in ZENOH_FILES.items():
        value = getattr(bus, key)
        if value is None:
            continue
        path = Path(value)
        try:
            with path.open("rb") as f:
                f.read(1)
            lines.append(Check(f"zenoh {short}", "ok", f"zenoh.{key} {path} readable"))
        except OSError as e:
            lines.append(
                Check(f"zenoh {short}", "fail", f"zenoh.{key} {path}: {e.strerror or e}", ZENOH_FILE_ADVICE[key])
            )
    if any(c.status == "fail" for c in lines):
        lines.append(Check("zenoh", "skip", "not built: a file above is missing"))
        return lines + [_router(ctx, endpoint, bus.mode == "client") for endpoint in bus.router_endpoints]
    try:
        zenoh_config(bus)
        summary = f"{bus.mode}, prefix {bus.prefix}, " + (
            "mutual TLS" if bus.tls_root_ca and bus.tls_cert else "TLS" if bus.tls_root_ca else "no TLS"
        )
        if ctx.real and not bus.tls_root_ca:
            lines.append(
                Check(
                    "zenoh",
                    "warn",
                    summary,
                    "production: a client of the farm router over mutual TLS (config/zenoh/cvfd-production-bus.toml)",
                )
            )
        else:
            lines.append(Check("zenoh", "ok", summary))
    except CvfdError as e:
        lines.append(Check("zenoh", "fail", str(e), "fix the [zenoh] section or the access-control file"))
    lines += [_router(ctx, endpoint, bus.mode == "client") for endpoint in bus.router_endpoints]
    return lines


#: The files of the [zenoh] section, and their short names in the report.
ZENOH_FILES = {"tls_root_ca": "ca", "tls_cert": "cert", "tls_key": "key", "access_control_file": "acl"}
_CERTIFICATES = "make and install it as in config/zenoh/README.md (certificates 0644, the key root:cvfd 0640)"
ZENOH_FILE_ADVICE = {
    "tls_root_ca": _CERTIFICATES,
    "tls_cert": _CERTIFICATES,
    "tls_key": _CERTIFICATES,
    "access_control_file": "copy config/zenoh/access_control_ws0.json5 there (config/zenoh/README.md, the workstation)",
}


def _router(ctx: Context, endpoint: str, needed: bool) -> Check:
    """A TCP connect to a ``tcp/HOST:PORT`` or ``tls/HOST:PORT`` endpoint."""
    name = "zenoh router"
    m = re.match(r"^(tcp|tls)/\[?([^\]]+?)\]?:(\d+)(#.*)?$", endpoint)
    if not m:
        return Check(name, "skip", f"{endpoint}: not a tcp/ or tls/ endpoint, not checked")
    host, port = m.group(2), int(m.group(3))
    seconds, error = _try_connect(ctx, host, port)
    if seconds is not None:
        return Check(name, "ok", f"{endpoint} accepts TCP in {seconds * 1e3:.2f} ms")
    return Check(
        name,
        "fail" if needed else "warn",
        f"{endpoint}: {error}",
        "is the router (zenohd) running and this name resolvable from here? "
        "a client-mode daemon cannot open its session without it"
        if needed
        else "",
    )
