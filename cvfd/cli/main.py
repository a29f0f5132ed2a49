"""The ``cvfd`` command line.

Every command reads and writes the documented files (MCAP demonstrations, JSON task
instances and plans); a typed error prints one line saying what went wrong and exits
with status 3, bad usage exits with 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cvfd import __version__
from cvfd.cli.args import EXIT_ERROR, load_args_config, parse_slot, print_json
from cvfd.errors import ConfigError, CvfdError
from cvfd.screw.se3 import pose_to_json


# --- demo --------------------------------------------------------------------------
def cmd_demo_import(args) -> int:
    from cvfd.skill.demo_io import write_demonstration
    from cvfd.skill.demonstration import TaskInstance, TaskKind
    from cvfd.skill.importers import import_joint_csv, import_pose_csv, read_task_instance_json

    task = read_task_instance_json(args.objects) if args.objects else TaskInstance({})
    kind = TaskKind(args.kind)
    meta = {"imported_from": str(args.joints or args.poses)}
    if args.joints:
        from cvfd.planning.robot_model import PandaModel

        demo = import_joint_csv(args.joints, PandaModel(), task, kind, meta)
    else:
        demo = import_pose_csv(args.poses, task, kind, meta)
    out = write_demonstration(demo, args.output)
    print(
        f"wrote {out}: {demo.n_samples} samples over {demo.duration:.2f} s, "
        f"{'joints' if demo.q is not None else 'poses only'}, objects {task.names or 'none'}"
    )
    return 0


def _segmentation_json(demo, skill) -> dict:
    seg = skill.segmentation
    return {
        "n_samples": demo.n_samples,
        "key_poses": [
            {"index": i, "t_s": float(demo.t[i]), "pose": pose_to_json(T)} for i, T in zip(seg.indices, seg.poses)
        ],
        "segments": [
            {"from_index": i, "to_index": j, "screw": sc.to_json()}
            for i, j, sc in zip(seg.indices[:-1], seg.indices[1:], seg.screws())
        ],
        "gripper_events": [e.to_json() for e in skill.events],
        "phases": [
            {
                "object": p.object_name,
                "roi_radius_m": p.radius_m,
                "key_pose_indices": [k.sample_index for k in p.key_poses],
            }
            for p in skill.phases
        ],
    }


def _learn(args, demo, need_objects: bool):
    from cvfd.skill.segmentation import segment_poses
    from cvfd.skill.skill import Skill, learn_skill
    from cvfd.skill.gripper_events import detect_gripper_events

    cfg = load_args_config(args)
    if demo.task.objects or need_objects:
        return learn_skill(demo, cfg.skill)
    # No task objects: segmentation only (a tracker recording, say).
    events = detect_gripper_events(demo.gripper_width, cfg.skill.gripper) if demo.gripper_width is not None else []
    seg = segment_poses(demo.T_base_tcp, cfg.skill.segmentation, forced=[e.index for e in events])
    return Skill(kind=demo.kind, phases=(), segmentation=seg, events=tuple(events))


def cmd_demo_segment(args) -> int:
    from cvfd.skill.demo_io import read_demonstration

    demo = read_demonstration(args.demo)
    skill = _learn(args, demo, need_objects=False)
    doc = _segmentation_json(demo, skill)
    if args.json:
        print_json(doc)
        return 0
    print(f"{args.demo}: {demo.n_samples} samples, {demo.duration:.2f} s -> {len(doc['key_poses'])} key poses")
    for s in doc["segments"]:
        sc = s["screw"]
        pitch = "inf" if sc["pitch_m_per_rad"] is None else f"{sc['pitch_m_per_rad']:.4f}"
        print(
            f"  samples {s['from_index']:5d} -> {s['to_index']:5d}: {sc['kind']:<11} "
            f"angle {np.degrees(sc['angle_rad']):6.1f} deg, along axis {sc['translation_m'] * 1e3:7.1f} mm, "
            f"pitch {pitch} m/rad"
        )
    for e in doc["gripper_events"]:
        print(f"  {e['action']} at sample {e['index']} (width {e['width_m'] * 1e3:.1f} mm)")
    for p in doc["phases"]:
        print(f"  phase {p['object']}: key poses at samples {p['key_pose_indices']}")
    return 0


def cmd_demo_transfer(args) -> int:
    from cvfd.skill.demo_io import read_demonstration
    from cvfd.skill.importers import read_task_instance_json
    from cvfd.skill.skill import transfer

    demo = read_demonstration(args.demo)
    plan = transfer(_learn(args, demo, need_objects=True), read_task_instance_json(args.objects))
    doc = plan.to_json()
    if args.json:
        print_json(doc)
        return 0
    print(f"transferred plan: {len(plan.waypoints)} key poses")
    for w in doc["waypoints"]:
        p = np.round(w["pose"]["position"], 4).tolist()
        act = f"  then {w['action']}" if w["action"] else ""
        print(f"  {w['object']:<8} sample {w['sample_index']:5d}  position {p} m{act}")
    return 0


def cmd_demo_plot(args) -> int:
    from cvfd.bench.plots import plot_demonstration
    from cvfd.skill.demo_io import read_demonstration

    path = args.demo
    if not path.exists() and str(path).isdigit():  # a registered demonstration's id
        from cvfd.cli.daemon import demonstration_path

        path = demonstration_path(args, int(str(path)))
    demo = read_demonstration(path)
    out = plot_demonstration(demo, _learn(args, demo, need_objects=False), args.output)
    print(f"wrote {out}")
    return 0


def cmd_demo_simulate(args) -> int:
    from cvfd.skill.demo_io import write_demonstration
    from sim_backend.farmer import Farmer

    farmer = Farmer(seed=args.seed)
    L = farmer.layout
    slot = L.slot_pose(args.slot_y, args.slot_z)
    demo = farmer.transplant(L.pod_pose(), slot) if args.task == "transplant" else farmer.harvest(slot, L.tray_pose())
    out = write_demonstration(demo, args.output)
    print(f"wrote {out}: simulated {args.task} demonstration, {demo.n_samples} samples over {demo.duration:.1f} s")
    return 0


# --- plan ----------------------------------------------------------------------------
def _parse_q(text: str | None) -> np.ndarray:
    from cvfd.errors import DataError
    from cvfd.planning.robot_model import Q_READY

    if text is None:
        return Q_READY.copy()
    try:
        q = np.array([float(v) for v in text.split(",")])
    except ValueError as e:
        raise DataError(f"--q-start: expected 7 comma-separated angles in rad, got {text!r}") from e
    if q.shape != (7,) or not np.all(np.isfinite(q)):
        raise DataError(f"--q-start: expected 7 finite angles in rad, got {text!r}")
    return q


def cmd_plan(args) -> int:
    from cvfd.planning.planner import plan_motion
    from cvfd.planning.robot_model import PandaModel
    from cvfd.skill.demo_io import read_demonstration
    from cvfd.skill.importers import read_task_instance_json
    from cvfd.skill.skill import transfer

    cfg = load_args_config(args)
    demo = read_demonstration(args.demo)
    task_plan = transfer(_learn(args, demo, need_objects=True), read_task_instance_json(args.objects))
    model = PandaModel()
    motion = plan_motion(
        model, _parse_q(args.q_start), task_plan, cfg.planning, cfg.time_scaling, check_path_deviation=True
    )
    summary = motion.summary()
    if args.csv:
        times, q, dq, _ = motion.trajectory.sample_uniform()
        rows = np.column_stack([times, q, dq])
        header = "t," + ",".join(f"q{j}" for j in range(1, 8)) + "," + ",".join(f"dq{j}" for j in range(1, 8))
        np.savetxt(args.csv, rows, delimiter=",", header=header, comments="", fmt="%.9g")
        summary["csv"] = str(args.csv)
    if args.json:
        print_json({"plan": task_plan.to_json(), "motion": summary})
        return 0
    print(
        f"planned {summary['segments']} segments ({summary['constrained_segments']} keep demonstrated screws), "
        f"{summary['waypoints']} joint waypoints in {summary['planning_time_s'] * 1e3:.1f} ms"
    )
    print(f"trajectory: {summary['duration_s']:.2f} s (demonstration {demo.duration:.2f} s)")
    print(f"check at 1 kHz: {summary['check']}")
    for a in summary["gripper_actions"]:
        print(f"  after segment {a['after_segment']}: {a['action']} (width {a['width_m'] * 1e3:.1f} mm)")
    return 0


# --- config ---------------------------------------------------------------------------
def cmd_config_check(args) -> int:
    """Load and validate a configuration file without starting anything."""
    from cvfd.config import load_config
    from cvfd.cell.panel import load_panel_spec

    from cvfd.typed_config import read_toml

    cfg = load_config(args.file)
    if cfg.hal.sim_panel_spec:
        load_panel_spec(cfg.hal.sim_panel_spec)
    given = "speed_factor" in read_toml(args.file, "configuration").get("time_scaling", {})
    print(f"{args.file}: ok")
    print(
        f"  SPEED FACTOR {cfg.time_scaling.speed_factor:g}: motions use {cfg.time_scaling.speed_factor:.0%} of the "
        f"Panda's velocity, acceleration and jerk limits ([time_scaling] speed_factor"
        f"{'' if given else ', not set in this file: the default'})"
    )
    print(
        f"  backends: robot {cfg.hal.robot}, gripper {cfg.hal.gripper}, camera {cfg.hal.camera}; "
        f"segmenter {cfg.perception.segmenter}"
    )
    return 0


# --- sim & bench -------------------------------------------------------------------------
def cmd_sim(args) -> int:
    from cvfd.cli.sim import run_sim

    from cvfd.cli.args import setup_logging

    setup_logging()
    import logging

    logging.getLogger("cvfd").setLevel(logging.WARNING)  # the run prints its own progress
    common = dict(
        out_dir=Path(args.out),
        seed=args.seed,
        config=load_args_config(args),
        max_slots=args.slots,
        keep_store=args.keep_store,
        real_time_factor=args.real_time_factor,
        panel=Path(args.panel) if args.panel else None,
        web_port=args.web,
    )
    if args.workstations < 1:
        raise ConfigError(f"--workstations: expected 1 or more, got {args.workstations}")
    if args.workstations > 1:
        if args.franka:
            raise ConfigError("--franka rehearses one workstation: leave --workstations out")
        from cvfd.cli.sim_fleet import run_fleet

        return run_fleet(workstations=args.workstations, **common)
    return run_sim(**common, franka_host=args.franka)


def cmd_perceive(args) -> int:
    """On the simulated workstation: move the camera to the slot's view pose, capture,
    estimate the slot pose, write the pictures."""
    from dataclasses import replace

    from cvfd.wiring import build_devices
    from cvfd.errors import PerceptionError
    from cvfd.perception.captures import draw_overlay, save_capture, save_overlay
    from cvfd.perception.look import look_at_slot
    from cvfd.perception.segmenters import build_segmenter
    from cvfd.perception.prior import ViewConfig, slot_prior
    from cvfd.planning.robot_model import PandaModel

    cfg = load_args_config(args)
    devices = build_devices(replace(cfg.hal, sim_seed=args.seed))
    spec = devices.sim.workcell.spec  # the panel spec: what cvfd knows of the panel
    sid = parse_slot(args.slot)
    if sid not in spec.slot_ids():
        from cvfd.errors import DataError

        raise DataError(f"--slot {args.slot}: panel {spec.name!r} has slots {spec.slot_ids()}")
    model = PandaModel()
    distance = args.view_distance if args.view_distance is not None else cfg.perception.view_distance_m
    look = look_at_slot(
        devices.robot,
        devices.camera,
        model,
        slot_prior(spec, sid),
        build_segmenter(cfg.perception),
        ViewConfig(distance_m=distance),
        cfg.planning,
        cfg.time_scaling,
    )
    out = Path(args.out)
    name = f"slot{sid[0]}_{sid[1]}"
    est, frame, T_base_cam = look.estimate, look.frame, look.T_base_cam
    if est is None:
        if frame is not None:
            save_capture(out, name, frame)
            save_overlay(out, name, draw_overlay(frame, T_base_cam, text="refused"))
        raise PerceptionError(f"slot {sid}: no view gave a trustworthy estimate: " + " | ".join(look.refusals[-3:]))
    assert frame is not None and look.view is not None, "look_at_slot estimates only from a view's frame"
    save_capture(out, name, frame, est.mask)
    overlay = draw_overlay(
        frame,
        T_base_cam,
        est.prompt_uv,
        est.mask,
        est.T_base_slot,
        text=f"slot {sid}: quality {est.quality:.2f}, view {look.view.distance_m:.2f} m",
    )
    save_overlay(out, name, overlay)
    doc: dict[str, Any] = {
        "slot": list(sid),
        "pose": pose_to_json(est.T_base_slot),
        "position_sigma_m": est.position_sigma_m,
        "axis_sigma_rad": est.axis_sigma_rad,
        "quality": est.quality,
        "files": str(out / f"{name}_*.png"),
    }
    if args.json:
        print_json(doc)
    else:
        p = np.round(doc["pose"]["position"], 4).tolist()
        print(
            f"slot {sid}: position {p} m, axis {np.round(est.T_base_slot.rotation[:, 2], 4).tolist()}, "
            f"sigma {est.position_sigma_m * 1e3:.2f} mm / {np.degrees(est.axis_sigma_rad):.2f} deg, "
            f"quality {est.quality:.2f}; pictures in {out}/{name}_*.png"
        )
    return 0


# --- parser ------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cvfd",
        description=(
            "Workstation daemon of a containerized vertical farm. A farmer shows a task once by "
            "guiding the Panda by hand; cvfd segments that demonstration into constant screw motions, "
            "ties them to the task objects (pod, slot, tray) and replays them for every other slot "
            "with ScLERP and the Jacobian pseudo-inverse, time-scaled within the robot's limits."
        ),
        epilog="Files: demonstrations are MCAP (open them in Foxglove); task instances and plans are JSON "
        "(see README). Units: m, rad, s.",
    )
    p.add_argument("--version", action="version", version=f"cvfd {__version__}")
    p.add_argument("--config", type=Path, default=None, help="configuration TOML (default: config/cvfd.toml)")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser(
        "sim",
        help="the daemon on the simulated workstation, a conveyor over Zenoh (the main job)",
        description="Starts the daemon on the simulated workstation and a simulated conveyor that "
        "talks to it over Zenoh. The simulated farmer teaches both tasks (if the store has no "
        "demonstrations), the daemon transplants every reachable slot of a panel, the plants grow, the "
        "panel comes back and the daemon harvests them. Prints a row per task as it goes, then a "
        "per-slot table (estimated vs. true slot pose, plan and motion time, outcome and the judge's "
        "verdict) and a summary; exits 1 if anything failed unexpectedly.",
    )
    s.add_argument("--out", default="out/sim", help="output folder: store, demonstrations, captures, summary.json")
    s.add_argument("--slots", type=int, default=0, help="at most this many slots per job (default: all)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument(
        "--keep-store",
        action="store_true",
        help="keep the store of the last run (its demonstrations are reused; default: start afresh)",
    )
    s.add_argument(
        "--real-time-factor",
        type=float,
        default=0.0,
        help="pace the simulated arm to the wall clock (1.0: real speed; default 0: as fast as possible)",
    )
    s.add_argument(
        "--panel",
        metavar="FILE",
        default=None,
        help="panel spec file the conveyor brings (default: the config's hal.sim_panel_spec, else "
        "config/panels/default.toml); the daemon reads it from the file's folder, by the file's name",
    )
    s.add_argument(
        "--workstations",
        type=int,
        default=1,
        metavar="N",
        help="a farm: N simulated workstations at once behind one Zenoh router (files in OUT/ws<i>/)",
    )
    s.add_argument(
        "--web",
        type=int,
        default=None,
        metavar="PORT",
        help="also serve the dashboard (read-only) on 127.0.0.1:PORT while the run lasts (0: any free port)",
    )
    s.add_argument(
        "--franka",
        nargs="?",
        const="127.0.0.1",
        default=None,
        metavar="HOST",
        help="the rehearsal before a real cell (docs/real-cell.md): the daemon in a process of its own drives "
        "the arm and the hand through panda-python and libfranka against the emulated Franka controller on "
        "loopback HOST (default 127.0.0.1; ports 1337-1339)",
    )
    s.set_defaults(func=cmd_sim)

    d = sub.add_parser("demo", help="import, inspect, segment, transfer and plot demonstrations")
    dsub = d.add_subparsers(dest="demo_command", required=True, metavar="ACTION")
    di = dsub.add_parser(
        "import",
        help="make a demonstration file from CSV",
        description="CSV of joints: t,q1..q7[,width] (s, rad, m). CSV of poses: "
        "t,x,y,z,qx,qy,qz,qw (s, m, unit quaternion), e.g. from a motion tracker.",
    )
    src = di.add_mutually_exclusive_group(required=True)
    src.add_argument("--joints", type=Path, help="CSV of joint samples")
    src.add_argument("--poses", type=Path, help="CSV of TCP poses")
    di.add_argument("--objects", type=Path, help="task instance JSON: the object poses it was shown on")
    di.add_argument("--kind", default="other", choices=["transplant", "harvest", "other"])
    di.add_argument("-o", "--output", type=Path, required=True, help="demonstration file to write (.mcap)")
    di.set_defaults(func=cmd_demo_import)
    ds = dsub.add_parser("segment", help="key poses and the constant screw of each segment")
    ds.add_argument("demo", type=Path)
    ds.add_argument("--json", action="store_true", help="machine-readable output (see README)")
    ds.set_defaults(func=cmd_demo_segment)
    dt = dsub.add_parser("transfer", help="key poses placed on a new task instance")
    dt.add_argument("demo", type=Path)
    dt.add_argument("--objects", type=Path, required=True, help="task instance JSON of the new instance")
    dt.add_argument("--json", action="store_true")
    dt.set_defaults(func=cmd_demo_transfer)
    dp = dsub.add_parser("plot", help="3-D picture of the demonstration, its segments and ROIs")
    dp.add_argument("demo", type=Path, help="demonstration file, or the id of a registered one (cvfd demo list)")
    dp.add_argument("-o", "--output", type=Path, required=True, help="PNG to write")
    dp.set_defaults(func=cmd_demo_plot)
    dm = dsub.add_parser("simulate", help="a demonstration by the simulated farmer")
    dm.add_argument("--task", choices=["transplant", "harvest"], default="transplant")
    dm.add_argument("--slot-y", type=float, default=0.0, help="lateral position of the slot (m)")
    dm.add_argument("--slot-z", type=float, default=0.35, help="height of the slot (m)")
    dm.add_argument("--seed", type=int, default=0)
    dm.add_argument("-o", "--output", type=Path, required=True)
    dm.set_defaults(func=cmd_demo_simulate)

    pl = sub.add_parser(
        "plan",
        help="joint trajectory for a new task instance, checked at 1 kHz",
        description="Transfer the demonstration to the new object poses, follow each screw "
        "with ScLERP-RMRC, time-scale with ruckig and check every limit at 1 kHz.",
    )
    pl.add_argument("demo", type=Path)
    pl.add_argument("--objects", type=Path, required=True, help="task instance JSON of the new instance")
    pl.add_argument("--q-start", help="start joint angles, 7 comma-separated values in rad (default: ready pose)")
    pl.add_argument("--csv", type=Path, help="write the 1 kHz trajectory (t, q1..q7, dq1..dq7)")
    pl.add_argument("--json", action="store_true")
    pl.set_defaults(func=cmd_plan)

    cf = sub.add_parser("config", help="check a configuration file")
    cfsub = cf.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    cc = cfsub.add_parser("check", help="validate FILE: unknown keys, wrong types, out-of-range values")
    cc.add_argument("file", type=Path)
    cc.set_defaults(func=cmd_config_check)

    from cvfd.cli.bench import add_bench_command

    add_bench_command(sub)

    from cvfd.cli.job import add_job_command
    from cvfd.cli.web import add_web_command

    add_job_command(sub)
    add_web_command(sub)

    pc = sub.add_parser(
        "perceive",
        help="look at a slot and estimate its pose (simulated workstation)",
        description="Moves the wrist camera to the slot's view pose, takes one RGB-D image, "
        "estimates the slot pose and writes colour, depth (16-bit mm), mask and overlay PNGs.",
    )
    pc.add_argument("--slot", default="1,2", help="TUBE,SLOT (default 1,2)")
    pc.add_argument("--seed", type=int, default=0, help="the simulated panel arrival")
    pc.add_argument("--view-distance", type=float, default=None, help="camera to slot mouth (m; default: config)")
    pc.add_argument("--out", default="out/perceive", help="folder for the pictures")
    pc.add_argument("--json", action="store_true")
    pc.set_defaults(func=cmd_perceive)

    from cvfd.cli.doctor import cmd_doctor

    dr = sub.add_parser(
        "doctor",
        help="what this machine lacks for the configured cell: packages, real-time "
        "kernel, robot, camera, store, bus (exit 1 if something fails)",
    )
    dr.add_argument("--config", type=Path, default=argparse.SUPPRESS, help="configuration TOML (as cvfd --config)")
    dr.add_argument("--json", action="store_true", help="machine-readable report")
    dr.set_defaults(func=cmd_doctor)

    from cvfd.cli.calibrate import add_calibrate_commands

    add_calibrate_commands(sub)

    from cvfd.cli.daemon import add_commands

    add_commands(sub, dsub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except CvfdError as e:
        print(f"cvfd: error: {e}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
