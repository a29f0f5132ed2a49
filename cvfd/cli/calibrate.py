"""``cvfd calibrate hand-eye``: the wrist camera's hand-eye calibration, on the cell the
configuration names.

On the simulator (``[hal]`` all ``"sim"``) a ChArUco board is placed in the simulated
cell (``sim_backend.calibration_board``), the camera first goes to the nominal view of
where it lies, and the calibration runs from there. On the real cell the same code
runs through the HAL; the board's position need not be known:

1. Print the board (``--board``, default ``7x5,0.030,0.022,DICT_4X4_50``: 7 x 5 squares
   of 30 mm with 22 mm markers), at 100 % scale; measure a square and give the
   measured size in ``--board``. Glue it flat on a stiff plate and fix the plate in
   front of the robot, face up, about 0.35 m below where the camera can be.
2. Guide the arm (or jog it) so that the camera sees the whole board from about
   0.35 m, looking roughly straight at it; keep the cell clear of people.
3. ``cvfd --config /etc/cvfd/cvfd.toml calibrate hand-eye``: the arm visits the views
   around the board (checked against cvfd's model of the cell: the panel's tubes at
   their nominal place, the trays, the table), prints the result and its residuals.
4. If the residuals look right (board spread well under a millimetre and a tenth of a
   degree, reprojection under a pixel), run it again with ``--write``: the new values
   go into the file's ``[hal]`` table, the old file is kept next to it as a backup.
   Restart the daemon to use them.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pinocchio as pin

from cvfd.errors import ConfigError

#: The settle time between a move and its capture on the simulator (its arm has no
#: vibrations and its camera no frame queue).
SIM_SETTLE_S = 0.0


def add_calibrate_commands(sub) -> None:
    """The ``calibrate`` command and its actions, on the top-level subparsers ``sub``."""
    from cvfd.calibration.hand_eye import HAND_EYE_METHODS, HandEyeConfig

    defaults = HandEyeConfig()
    c = sub.add_parser("calibrate", help="calibrate the cell: the wrist camera's hand-eye transform")
    csub = c.add_subparsers(dest="calibrate_command", required=True, metavar="ACTION")
    h = csub.add_parser(
        "hand-eye",
        help="hand-eye calibration from views of a ChArUco board",
        description="Moves the wrist camera around a ChArUco board fixed in the cell, detects the board in each view, "
        "and solves AX = XB (OpenCV: Tsai, Park, Horaud, Andreff, Daniilidis) for the camera's pose in the panda_hand "
        "frame. Prints the result (position m, quaternion [qx, qy, qz, qw]), the residuals (spread of the board's "
        "pose over the views, reprojection error) and every method's result. On the simulator a board is placed in "
        "the simulated cell; on the real cell, first put the arm where the camera sees the whole board from about "
        "0.35 m. --write stores the result in the configuration file's [hal] table (a backup of the old file is kept).",
    )
    h.add_argument(
        "--config",
        type=Path,
        default=argparse.SUPPRESS,
        help="configuration TOML (the cell to use; the file --write updates)",
    )
    h.add_argument(
        "--poses",
        type=int,
        default=defaults.n_poses,
        help=f"views to collect (default {defaults.n_poses}; at least {defaults.min_poses} must show the board)",
    )
    h.add_argument(
        "--board",
        default=None,
        help="the board: COLSxROWS,SQUARE_M,MARKER_M[,DICTIONARY] (default 7x5,0.030,0.022,DICT_4X4_50)",
    )
    h.add_argument(
        "--distance",
        type=float,
        default=defaults.distance_m,
        help=f"camera to board centre (m, default {defaults.distance_m})",
    )
    h.add_argument(
        "--method",
        choices=list(HAND_EYE_METHODS),
        default=defaults.method,
        help=f"the method whose result is used (default {defaults.method}; all are reported)",
    )
    h.add_argument(
        "--write",
        action="store_true",
        help="write the result into the configuration file's [hal] table (needs --config)",
    )
    h.add_argument("--force", action="store_true", help="with --write: write even if the residuals are too large")
    h.add_argument("--json", action="store_true", help="machine-readable output")
    h.add_argument(
        "--sim-mount-error",
        default=None,
        metavar="MM,DEG",
        help="simulator only: mount the simulated camera this far (mm, deg) from the configured "
        "hand-eye, to watch the calibration find it",
    )
    h.set_defaults(func=cmd_calibrate_hand_eye)

    k = csub.add_parser(
        "check",
        help="check the camera's mount on the fixed board ([mount_check]); print where the board is",
        description="Moves the wrist camera over the small board fixed in the cell ([mount_check]), finds it, and "
        "prints where it is (the board_centre_m and board_yaw_deg to commission, right after a hand-eye "
        "calibration) and how far that is from the commissioned pose (the daemon does the same at every job's start).",
    )
    k.add_argument("--config", type=Path, default=argparse.SUPPRESS, help="configuration TOML (the cell to use)")
    k.add_argument("--json", action="store_true", help="machine-readable output")
    k.add_argument(
        "--sim-mount-error",
        default=None,
        metavar="MM,DEG",
        help="simulator only: the simulated camera knocked this far (mm, deg) off its calibration",
    )
    k.set_defaults(func=cmd_calibrate_check)


def _mount_error(text: str) -> pin.SE3:
    """A pose ``MM`` mm and ``DEG`` degrees away from the identity, along fixed skew
    directions (every axis involved)."""
    try:
        mm, deg = (float(v) for v in text.split(","))
    except ValueError as e:
        raise ConfigError(f"--sim-mount-error: expected MM,DEG (two numbers), got {text!r}") from e
    direction = np.array([1.0, -1.0, 1.0]) / math.sqrt(3.0)
    return pin.SE3(pin.exp3(math.radians(deg) * direction), mm * 1e-3 * direction[[1, 2, 0]])


def _devices(cfg, args, board):
    """The devices, the pose where the board is expected (simulator only), the panel spec
    for the cell model."""
    from cvfd.wiring import build_devices
    from cvfd.cell.panel import DEFAULT_PANEL_PATH, load_panel_spec

    if cfg.hal.cell == "sim":
        from cvfd.screw.se3 import pose_to_xyz_quat
        from sim_backend.calibration_board import add_calibration_board

        hal = cfg.hal
        if args.sim_mount_error:
            xyzquat = pose_to_xyz_quat(cfg.hal.T_hand_cam * _mount_error(args.sim_mount_error))
            hal = replace(hal, hand_eye_position_m=tuple(xyzquat[:3]), hand_eye_quaternion=tuple(xyzquat[3:]))
        devices = build_devices(hal)
        T_expected = add_calibration_board(devices.sim.workcell.world, board)
        return devices, T_expected, devices.sim.workcell.spec
    if args.sim_mount_error:
        raise ConfigError("--sim-mount-error is for the simulator only; this configuration names the real cell")
    return build_devices(cfg.hal), None, load_panel_spec(DEFAULT_PANEL_PATH)


def cmd_calibrate_hand_eye(args) -> int:
    from cvfd.calibration.config_file import write_result
    from cvfd.calibration.hand_eye import HandEyeConfig, calibrate_hand_eye
    from cvfd.calibration.target import BoardSpec
    from cvfd.config import load_config
    from cvfd.planning.robot_model import PandaModel

    config_path = getattr(args, "config", None)
    if args.write and config_path is None:
        raise ConfigError("--write needs --config FILE: the configuration file to store the result in")
    cfg = load_config(config_path)
    board = BoardSpec.parse(args.board) if args.board else BoardSpec()
    min_poses = HandEyeConfig().min_poses
    if args.poses < min_poses:
        raise ConfigError(f"--poses {args.poses}: at least {min_poses} views are needed for a trustworthy calibration")
    hand_eye = HandEyeConfig(n_poses=args.poses, distance_m=args.distance, method=args.method)
    devices, T_expected, spec = _devices(cfg, args, board)
    if devices.sim is not None:
        hand_eye = replace(hand_eye, settle_s=SIM_SETTLE_S)
    model = PandaModel()
    cell = cfg.cell.cell_model(model, spec)

    def progress(i: int, label: str, outcome: str) -> None:
        print(f"  {label}: {outcome}", file=sys.stderr)

    result = calibrate_hand_eye(
        devices.robot,
        devices.camera,
        model,
        board,
        cfg.hal.T_hand_cam,
        hand_eye,
        cfg.planning,
        cfg.time_scaling,
        cell,
        T_expected,
        progress,
    )
    doc = result.to_json()
    problems = result.problems(hand_eye)
    doc["acceptable"] = not problems
    doc["problems"] = problems
    if args.write:
        assert config_path is not None, "--write without --config was refused above"
        backup = write_result(config_path, result, hand_eye, force=args.force, validate=load_config)
        doc["written"] = {"file": str(config_path), "backup": str(backup)}
    if args.json:
        json.dump(doc, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(render(doc, board))
    return 0


def _pose_text(pose: dict) -> str:
    p = ", ".join(f"{v:.6f}" for v in pose["position"])
    q = ", ".join(f"{v:.6f}" for v in pose["quaternion"])
    return f"position [{p}] m, quaternion [{q}]"


def render(doc: dict, board) -> str:
    """The result as text: what to copy, how good it is, the methods side by side."""
    r = doc["residuals"]
    lines = [
        f"hand-eye calibration: {doc['n_poses']} views of board {board} ({len(doc['skipped'])} skipped), "
        f"{doc['elapsed_s']:.1f} s",
        f"  T_hand_cam ({doc['method']}): {_pose_text(doc['hand_eye'])}",
        f"  board pose over the views: centre spread {r['translation_rms_mm']:.3f} mm RMS "
        f"(max {r['translation_max_mm']:.3f}), rotation {r['rotation_rms_deg']:.4f} deg RMS "
        f"(max {r['rotation_max_deg']:.4f}); reprojection {r['reprojection_rms_px']:.3f} px RMS "
        f"(max {r['reprojection_max_px']:.3f})",
        f"  hand rotations spread {', '.join(f'{v:.1f}' for v in doc['rotation_spread_deg'])} deg RMS "
        "along their principal axes",
    ]
    change = doc["change_from_configured"]
    if change is not None:
        lines.append(
            f"  change from the configured hand-eye: {change['translation_mm']:.2f} mm, "
            f"{change['rotation_deg']:.3f} deg"
        )
    lines.append(f"  {'method':<11} {'position [m]':<32} {'spread mm':>9} {'spread deg':>10} {'reproj px':>9}")
    for name, m in doc["methods"].items():
        if "error" in m:
            lines.append(f"  {name:<11} no solution: {m['error']}")
            continue
        pos = "[" + ", ".join(f"{v:.5f}" for v in m["hand_eye"]["position"]) + "]"
        mr = m["residuals"]
        lines.append(
            f"  {name:<11} {pos:<32} {mr['translation_rms_mm']:9.3f} {mr['rotation_rms_deg']:10.4f} "
            f"{mr['reprojection_rms_px']:9.3f}"
        )
    for s in doc["skipped"]:
        lines.append(f"  skipped {s}")
    if doc["problems"]:
        lines.append("  NOT good enough to write: " + "; ".join(doc["problems"]))
    if "written" in doc:
        lines.append(f"  written into {doc['written']['file']} [hal] (old file kept as {doc['written']['backup']})")
    elif not doc["problems"]:
        lines.append(
            "  to use it: run again with --config FILE --write, or put these values into [hal] "
            "hand_eye_position_m / hand_eye_quaternion"
        )
    return "\n".join(lines)


def cmd_calibrate_check(args) -> int:
    """The check of the camera's mount on the fixed board, and the board's measured pose."""
    from cvfd.calibration.drift import check_mount
    from cvfd.config import load_config
    from cvfd.wiring import build_devices
    from cvfd.planning.robot_model import PandaModel

    cfg = load_config(getattr(args, "config", None))
    hal = cfg.hal
    if args.sim_mount_error:
        if hal.cell != "sim":
            raise ConfigError("--sim-mount-error is for the simulator only; this configuration names the real cell")
        from cvfd.screw.se3 import pose_to_xyz_quat

        error = _mount_error(args.sim_mount_error)
        xyzquat = pose_to_xyz_quat(error)
        hal = replace(
            hal,
            sim=replace(
                hal.sim,
                camera_mount_error_m=tuple(xyzquat[:3]),
                camera_mount_error_deg=tuple(np.degrees(pin.log3(error.rotation))),
            ),
        )
    devices = build_devices(hal)
    reading = check_mount(devices.robot, devices.camera, PandaModel(), cfg.mount_check, cfg.planning, cfg.time_scaling)
    T_centre = reading.T_base_board * pin.SE3(np.eye(3), cfg.mount_check.board_spec.centre_board_m)
    x = reading.T_base_board.rotation[:, 0]
    measured = {
        "board_centre_m": [round(float(v), 5) for v in T_centre.translation],
        "board_yaw_deg": round(math.degrees(math.atan2(x[1], x[0])), 3),
    }
    doc = {**reading.to_json(), "message": reading.message(cfg.mount_check), "measured": measured}
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        print(doc["message"])
        print(f"  corners {reading.corners}, reprojection {reading.reprojection_rms_px:.3f} px")
        print(
            f"  measured: board_centre_m = {measured['board_centre_m']}, board_yaw_deg = {measured['board_yaw_deg']}"
            "  (to commission: put these in [mount_check] right after `cvfd calibrate hand-eye --write`)"
        )
    return 0 if reading.level == "ok" else 1
