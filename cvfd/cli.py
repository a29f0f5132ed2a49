"""The ``cvfd`` command line.

Every command reads and writes the documented files (MCAP demonstrations, JSON task
instances and plans); a typed error prints one line saying what went wrong and exits
with status 3, bad usage exits with 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cvfd import __version__
from cvfd.errors import ConfigError, CvfdError
from cvfd.screw.se3 import pose_to_json

EXIT_ERROR = 3


def _config(args):
    from cvfd.config import load_config

    return load_config(args.config)


def _print_json(obj) -> None:
    json.dump(obj, sys.stdout, indent=2)
    sys.stdout.write("\n")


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
    print(f"wrote {out}: {demo.n_samples} samples over {demo.duration:.2f} s, "
          f"{'joints' if demo.q is not None else 'poses only'}, objects {task.names or 'none'}")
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
            {"object": p.object_name, "roi_radius_m": p.radius_m, "key_pose_indices": [k.sample_index for k in p.key_poses]}
            for p in skill.phases
        ],
    }


def _learn(args, demo, need_objects: bool):
    from cvfd.skill.segmentation import segment_poses
    from cvfd.skill.skill import Skill, learn_skill
    from cvfd.skill.gripper_events import detect_gripper_events

    cfg = _config(args)
    if demo.task.objects or need_objects:
        return learn_skill(demo, cfg.skill)
    # No task objects: segmentation only (a tracker recording, say).
    events = detect_gripper_events(demo.gripper_width, cfg.skill.gripper) if demo.gripper_width is not None else []
    seg = segment_poses(demo.T_w_tcp, cfg.skill.segmentation, forced=[e.index for e in events])
    return Skill(kind=demo.kind, phases=(), segmentation=seg, events=tuple(events))


def cmd_demo_segment(args) -> int:
    from cvfd.skill.demo_io import read_demonstration

    demo = read_demonstration(args.demo)
    skill = _learn(args, demo, need_objects=False)
    doc = _segmentation_json(demo, skill)
    if args.json:
        _print_json(doc)
        return 0
    print(f"{args.demo}: {demo.n_samples} samples, {demo.duration:.2f} s -> {len(doc['key_poses'])} key poses")
    for s in doc["segments"]:
        sc = s["screw"]
        pitch = "inf" if sc["pitch_m_per_rad"] is None else f"{sc['pitch_m_per_rad']:.4f}"
        print(f"  samples {s['from_index']:5d} -> {s['to_index']:5d}: {sc['kind']:<11} "
              f"angle {np.degrees(sc['angle_rad']):6.1f} deg, along axis {sc['translation_m'] * 1e3:7.1f} mm, "
              f"pitch {pitch} m/rad")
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
        _print_json(doc)
        return 0
    print(f"transferred plan: {len(plan.waypoints)} key poses")
    for w in doc["waypoints"]:
        p = np.round(w["pose"]["position"], 4).tolist()
        act = f"  then {w['action']}" if w["action"] else ""
        print(f"  {w['object']:<8} sample {w['sample_index']:5d}  position {p} m{act}")
    return 0


def cmd_demo_plot(args) -> int:
    from cvfd.plots import plot_demonstration
    from cvfd.skill.demo_io import read_demonstration

    path = args.demo
    if not path.exists() and str(path).isdigit():  # a registered demonstration's id
        from cvfd.daemon_cli import demonstration_path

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

    cfg = _config(args)
    demo = read_demonstration(args.demo)
    task_plan = transfer(_learn(args, demo, need_objects=True), read_task_instance_json(args.objects))
    model = PandaModel()
    motion = plan_motion(model, _parse_q(args.q_start), task_plan, cfg.planning, cfg.time_scaling,
                         check_path_deviation=True)
    summary = motion.summary()
    if args.csv:
        times, q, dq, _ = motion.trajectory.sample_uniform()
        rows = np.column_stack([times, q, dq])
        header = "t," + ",".join(f"q{j}" for j in range(1, 8)) + "," + ",".join(f"dq{j}" for j in range(1, 8))
        np.savetxt(args.csv, rows, delimiter=",", header=header, comments="", fmt="%.9g")
        summary["csv"] = str(args.csv)
    if args.json:
        _print_json({"plan": task_plan.to_json(), "motion": summary})
        return 0
    print(f"planned {summary['segments']} segments ({summary['constrained_segments']} keep demonstrated screws), "
          f"{summary['waypoints']} joint waypoints in {summary['planning_time_s'] * 1e3:.1f} ms")
    print(f"trajectory: {summary['duration_s']:.2f} s (demonstration {demo.duration:.2f} s)")
    print(f"check at 1 kHz: {summary['check']}")
    for a in summary["gripper_actions"]:
        print(f"  after segment {a['after_segment']}: {a['action']} (width {a['width_m'] * 1e3:.1f} mm)")
    return 0


# --- config ---------------------------------------------------------------------------
def cmd_config_check(args) -> int:
    """Load and validate a configuration file without starting anything."""
    from cvfd.config import load_config
    from cvfd.panel import load_panel_spec

    from cvfd.typed_config import read_toml

    cfg = load_config(args.file)
    if cfg.hal.sim_panel_spec:
        load_panel_spec(cfg.hal.sim_panel_spec)
    given = "speed_factor" in read_toml(args.file, "configuration").get("time_scaling", {})
    print(f"{args.file}: ok")
    print(f"  SPEED FACTOR {cfg.time_scaling.speed_factor:g}: motions use {cfg.time_scaling.speed_factor:.0%} of the "
          f"Panda's velocity, acceleration and jerk limits ([time_scaling] speed_factor"
          f"{'' if given else ', not set in this file: the default'})")
    print(f"  backends: robot {cfg.hal.robot}, gripper {cfg.hal.gripper}, camera {cfg.hal.camera}; "
          f"segmenter {cfg.perception.segmenter}")
    return 0


# --- sim & bench -------------------------------------------------------------------------
def cmd_sim(args) -> int:
    from cvfd.sim_run import run_sim

    from cvfd.daemon_cli import setup_logging

    setup_logging()
    import logging

    logging.getLogger("cvfd").setLevel(logging.WARNING)  # the run prints its own progress
    return run_sim(out_dir=Path(args.out), seed=args.seed, config=_config(args), max_slots=args.slots,
                   keep_store=args.keep_store, real_time_factor=args.real_time_factor,
                   panel=Path(args.panel) if args.panel else None)


def _demo_tube(value: str | None, panels: tuple[str, ...]) -> int | None:
    """``--demo-tube``: a tube index, ``any`` (None), or the default for ``panels``."""
    if value is None:
        return None if any(p.startswith("random:") for p in panels) else 1
    if value == "any":
        return None
    if not value.isdigit():
        raise ConfigError(f"--demo-tube: expected a tube index (0, 1, ...) or 'any', got {value!r}")
    return int(value)


def cmd_bench_paper(args) -> int:
    """The paper's experiment: every method on the same trials, the report."""
    import sys as _sys
    from dataclasses import asdict

    from cvfd.experiment.protocol import RANDOM_PANELS, BenchConfig, Experiment
    from cvfd.experiment.report import plot, plot_examples, render, summarise, write_json
    from cvfd.panel import panel_spec_to_toml

    cfg = _config(args)
    panels = tuple(str(p) for p in args.panel or ())
    bench = BenchConfig(panels=panels, demo_tube=_demo_tube(args.demo_tube, panels),
                        demos=args.demos, trials=args.trials,
                        seed=args.seed, tasks=tuple(args.tasks.split(",")), methods=tuple(args.methods.split(",")),
                        noise_scale=args.noise_scale, speed_factor=cfg.time_scaling.speed_factor,
                        mount_error_m=args.mount_error[0] * 1e-3, mount_error_deg=args.mount_error[1],
                        pod_drop_probability=args.pod_drop, demo_set=args.demo_set)
    t0 = time.perf_counter()

    def progress(done: int, total: int, trial) -> None:
        width = 30
        bar = "#" * int(width * done / total)
        mark = "ok" if trial.success else trial.reason[:50]
        _sys.stderr.write(f"\r[{bar:<{width}}] {done}/{total} {time.perf_counter() - t0:5.0f} s  "
                          f"{trial.task} {trial.method:<6} slot {trial.slot}: {mark:<50}")
        _sys.stderr.flush()

    if args.ablation:
        return _bench_ablation(args, cfg, bench, progress)
    exp = Experiment(bench, time_scaling=cfg.time_scaling, skill_config=cfg.skill, cell=cfg.cell,
                     gripper=cfg.gripper, perception=cfg.perception, progress=progress, observe=cfg.observe,
                     push_retries=cfg.daemon.push_retries)
    print(f"cvfd bench: {len(bench.tasks)} task(s) x {bench.demos} demonstration(s) x {bench.trials} trial(s) x "
          f"{len(exp.planners)} method(s) = {exp.total} runs (seed {bench.seed}, noise x{bench.noise_scale:g}; "
          f"camera mount off by up to {bench.mount_error_m * 1e3:g} mm / {bench.mount_error_deg:g} deg, pod drop "
          f"probability {bench.pod_drop_probability:g})")
    out = Path(args.out or "out/bench")
    out.mkdir(parents=True, exist_ok=True)
    if any(p.startswith(RANDOM_PANELS) for p in panels):  # for the record: the drawn specs as files
        (out / "panels").mkdir(exist_ok=True)
        for spec in exp.specs:
            (out / "panels" / f"{spec.name}.toml").write_text(panel_spec_to_toml(spec))
    results = exp.run()
    _sys.stderr.write("\n")
    summary = summarise(results)
    print(render(summary))
    json_path = write_json(args.json or out / "bench.json", asdict(bench), summary, results, exp.demonstrations)
    pictures = plot(summary, results, out) + plot_examples(exp.examples, exp.model.limits.dq_max, out)
    print(f"\n{len(results)} runs in {time.perf_counter() - t0:.0f} s; JSON {json_path}; pictures "
          + ", ".join(str(p) for p in pictures))
    return 0


#: The fingertips of the finger ablation: (name, (extra length, extra thickness) in m).
FINGER_ABLATION = (
    ("standard", (0.0, 0.0)),
    ("long +10 mm", (0.010, 0.0)),
    ("short -5 mm", (-0.005, 0.0)),
    ("thick +5 mm", (0.0, 0.005)),
    ("thin -5 mm", (0.0, -0.005)),
)


def _bench_ablation(args, cfg, bench, progress) -> int:
    """cvfd alone, the same trials, one factor varied: the D415's noise, the segmenter,
    or the simulated hand's fingertips."""
    import sys as _sys
    from dataclasses import replace

    from cvfd.experiment.protocol import Experiment
    from cvfd.experiment.report import render_ablation, summarise

    bench = replace(bench, methods=("cvfd",))
    if args.ablation == "noise":
        settings = [(f"x{k:g}", replace(bench, noise_scale=k), cfg.perception) for k in (0.0, 1.0, 2.0, 4.0)]
    elif args.ablation == "fingers":
        settings = [(name, replace(bench, finger_extra_m=extra), cfg.perception) for name, extra in FINGER_ABLATION]
    else:
        settings = [("classical", bench, replace(cfg.perception, segmenter="classical"))]
        if cfg.perception.sam_checkpoint:
            settings.append(("sam", bench, replace(cfg.perception, segmenter="sam")))
        else:
            print("segmenter ablation: no SAM checkpoint configured ([perception] sam_checkpoint): classical only")
    rows, doc = [], {}
    for name, b, perception in settings:
        exp = Experiment(b, time_scaling=cfg.time_scaling, skill_config=cfg.skill, cell=cfg.cell,
                         gripper=cfg.gripper, perception=perception, progress=progress)
        try:
            summary = summarise(exp.run())
        except CvfdError as e:  # e.g. no demonstration could be given with this hand
            _sys.stderr.write("\n")
            print(f"ablation {args.ablation} {name}: not run: {e}")
            doc[name] = {"error": str(e)}
            continue
        _sys.stderr.write("\n")
        rows.append((name, summary))
        doc[name] = summary
    print(render_ablation(args.ablation, rows))
    out = Path(args.out or "out/bench")
    out.mkdir(parents=True, exist_ok=True)
    path = Path(args.json or out / f"ablation_{args.ablation}.json")
    path.write_text(json.dumps(doc, indent=2, default=str))
    print(f"JSON {path}")
    return 0


def cmd_bench(args) -> int:
    if args.what == "paper":
        return cmd_bench_paper(args)
    if args.what == "perception":
        from cvfd.bench_perception import run_perception_bench
        from cvfd.experiment.protocol import bench_panels
        from cvfd.perception.prior import ViewConfig

        from cvfd.perception.segmenters import build_segmenter

        cfg = _config(args)
        run_perception_bench(n_slots=args.slots, seed=args.seed, noise_scale=args.noise_scale,
                             view=ViewConfig(distance_m=args.view_distance), json_out=args.json,
                             segmenter=build_segmenter(cfg.perception),
                             conveyor_error=None if args.conveyor_error is None else
                             (args.conveyor_error[0] * 1e-3, args.conveyor_error[1]),
                             register=args.register, registration=cfg.panel_registration,
                             specs=bench_panels(tuple(str(x) for x in args.panel), args.seed) if args.panel else None,
                             plants=args.plants)
        return 0
    if args.what == "soak":
        from cvfd.bench_soak import SoakConfig, run_soak

        soak = SoakConfig(requests=args.requests, sessions=args.sessions, settle_s=args.settle, seed=args.seed)
        return run_soak(Path(args.out or "out/bench_soak"), soak, json_out=args.json)
    if args.what == "throughput":
        from dataclasses import replace

        from cvfd.sim_run import run_sim

        cfg = _config(args)
        # At the Franka's limits: the full velocity, acceleration and jerk, the hand's fastest fingers.
        cfg = replace(cfg, time_scaling=replace(cfg.time_scaling, speed_factor=1.0),
                      gripper=replace(cfg.gripper, grasp_speed_m_s=0.1, open_speed_m_s=0.1))
        print("cvfd bench throughput: cvfd sim at the Franka's limits (speed factor 1.0, fingers at 0.1 m/s)")
        return run_sim(out_dir=Path(args.out or "out/bench_throughput"), seed=args.seed, config=cfg)
    from cvfd.bench import run_skill_bench

    return run_skill_bench(seed=args.seed, json_out=args.json, config=_config(args))


def _parse_slot(text: str):
    from cvfd.errors import DataError

    try:
        tube, slot = (int(v) for v in text.split(","))
    except ValueError as e:
        raise DataError(f"--slot: expected TUBE,SLOT (two integers), got {text!r}") from e
    return tube, slot


def cmd_perceive(args) -> int:
    """On the simulated workstation: move the camera to the slot's view pose, capture,
    estimate the slot pose, write the pictures."""
    from dataclasses import replace

    from cvfd.cells import build_devices
    from cvfd.errors import PerceptionError
    from cvfd.perception.captures import draw_overlay, save_capture, save_overlay
    from cvfd.perception.look import look_at_slot
    from cvfd.perception.segmenters import build_segmenter
    from cvfd.perception.prior import ViewConfig, slot_prior
    from cvfd.planning.robot_model import PandaModel

    cfg = _config(args)
    devices = build_devices(replace(cfg.hal, sim_seed=args.seed))
    spec = devices.sim.workcell.spec  # the panel spec: what cvfd knows of the panel
    sid = _parse_slot(args.slot)
    if sid not in spec.slot_ids():
        from cvfd.errors import DataError

        raise DataError(f"--slot {args.slot}: panel {spec.name!r} has slots {spec.slot_ids()}")
    model = PandaModel()
    distance = args.view_distance if args.view_distance is not None else cfg.perception.view_distance_m
    look = look_at_slot(devices.robot, devices.camera, model, slot_prior(spec, sid), build_segmenter(cfg.perception),
                        ViewConfig(distance_m=distance), cfg.planning, cfg.time_scaling)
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
    overlay = draw_overlay(frame, T_base_cam, est.prompt_uv, est.mask, est.T_base_slot,
                           text=f"slot {sid}: quality {est.quality:.2f}, view {look.view.distance_m:.2f} m")
    save_overlay(out, name, overlay)
    doc: dict[str, Any] = {"slot": list(sid), "pose": pose_to_json(est.T_base_slot),
                           "position_sigma_m": est.position_sigma_m, "axis_sigma_rad": est.axis_sigma_rad,
                           "quality": est.quality, "files": str(out / f"{name}_*.png")}
    if args.json:
        _print_json(doc)
    else:
        p = np.round(doc["pose"]["position"], 4).tolist()
        print(f"slot {sid}: position {p} m, axis {np.round(est.T_base_slot.rotation[:, 2], 4).tolist()}, "
              f"sigma {est.position_sigma_m * 1e3:.2f} mm / {np.degrees(est.axis_sigma_rad):.2f} deg, "
              f"quality {est.quality:.2f}; pictures in {out}/{name}_*.png")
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

    s = sub.add_parser("sim", help="the daemon on the simulated workstation, a conveyor over Zenoh (the main job)",
                       description="Starts the daemon on the simulated workstation and a simulated conveyor that "
                       "talks to it over Zenoh. The simulated farmer teaches both tasks (if the store has no "
                       "demonstrations), the daemon transplants every reachable slot of a panel, the plants grow, the "
                       "panel comes back and the daemon harvests them. Prints a row per task as it goes, then a "
                       "per-slot table (estimated vs. true slot pose, plan and motion time, outcome and the judge's "
                       "verdict) and a summary; exits 1 if anything failed unexpectedly.")
    s.add_argument("--out", default="out/sim", help="output folder: store, demonstrations, captures, summary.json")
    s.add_argument("--slots", type=int, default=0, help="at most this many slots per job (default: all)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--keep-store", action="store_true",
                   help="keep the store of the last run (its demonstrations are reused; default: start afresh)")
    s.add_argument("--real-time-factor", type=float, default=0.0,
                   help="pace the simulated arm to the wall clock (1.0: real speed; default 0: as fast as possible)")
    s.add_argument("--panel", metavar="FILE", default=None,
                   help="panel spec file the conveyor brings (default: the config's hal.sim_panel_spec, else "
                   "config/panels/default.toml); the daemon reads it from the file's folder, by the file's name")
    s.set_defaults(func=cmd_sim)

    d = sub.add_parser("demo", help="import, inspect, segment, transfer and plot demonstrations")
    dsub = d.add_subparsers(dest="demo_command", required=True, metavar="ACTION")
    di = dsub.add_parser("import", help="make a demonstration file from CSV",
                         description="CSV of joints: t,q1..q7[,width] (s, rad, m). CSV of poses: "
                         "t,x,y,z,qx,qy,qz,qw (s, m, unit quaternion), e.g. from a motion tracker.")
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

    pl = sub.add_parser("plan", help="joint trajectory for a new task instance, checked at 1 kHz",
                        description="Transfer the demonstration to the new object poses, follow each screw "
                        "with ScLERP-RMRC, time-scale with ruckig and check every limit at 1 kHz.")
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

    b = sub.add_parser("bench", help="the paper's experiment against the baselines (default); or skill speed, "
                       "perception accuracy, the cell's throughput",
                       description="paper (default): every method (cvfd, replay, rigid transfer, DMP) on the same "
                       "trials of transplanting and harvesting, each a fresh panel arrival seen through the D415; "
                       "the paper's table, rates with 95%% intervals, failure reasons, JSON and pictures. "
                       "skill: segmentation and planning speed, trajectory durations. perception: "
                       "slot-pose errors against the simulator's truth over many panels and slots, and time per slot. "
                       "soak: the daemon's memory under a flood of mixed requests from many new client sessions.")
    b.add_argument("what", nargs="?", choices=["paper", "skill", "perception", "throughput", "soak"], default="paper")
    b.add_argument("--out", default=None, help="paper / throughput: the folder for JSON, pictures, the run's store")
    b.add_argument("--panel", "--panels", action="append", metavar="FILE|random:N",
                   help="paper, perception: panel spec file(s), or random:N for N panels drawn from the panel "
                        "family with --seed (default: the default panel)")
    b.add_argument("--demo-tube", default=None, metavar="K|any",
                   help="paper: teach on a random slot of tube K, or of any tube (default: 1 on spec files, any "
                        "on random panels)")
    b.add_argument("--demos", type=int, default=2, help="paper: demonstrations per task and panel (default 2)")
    b.add_argument("--demo-set", action="store_true",
                   help="paper: a panel's demonstrations are all active together, each trial planned with the one "
                        "taught nearest to its slot first (cvfd alone; the same trials as without)")
    b.add_argument("--trials", type=int, default=4, help="paper: trials per demonstration (default 4)")
    b.add_argument("--tasks", default="transplant,harvest", help="paper: tasks, comma-separated")
    b.add_argument("--methods", default="cvfd,replay,rigid,dmp", help="paper: methods, comma-separated")
    b.add_argument("--ablation", choices=["noise", "segmenter", "fingers"],
                   help="paper: cvfd alone on the same trials with the D415 noise x0, x1, x2, x4, each segmenter, "
                        "or longer / shorter / thicker / thinner fingertips on the simulated hand")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--slots", type=int, default=60, help="perception: number of slots (default 60)")
    b.add_argument("--noise-scale", type=float, default=1.0, help="perception: D415 noise x this (0: exact images)")
    b.add_argument("--mount-error", type=float, nargs=2, default=(0.0, 0.0), metavar=("MM", "DEG"),
                   help="paper: each trial's camera knocked off its calibration (after teaching) by a random direction "
                        "and up to MM mm and DEG deg")
    b.add_argument("--pod-drop", type=float, default=0.0, metavar="P",
                   help="paper: chance that a carried pod falls out of the fingers on the way")
    b.add_argument("--view-distance", type=float, default=0.25, help="perception: camera to slot mouth (m)")
    b.add_argument("--conveyor-error", type=float, nargs=2, default=None, metavar=("MM", "DEG"),
                   help="perception: panels stop up to MM mm (x and y) and DEG deg off (default: the simulator's)")
    b.add_argument("--register", action="store_true",
                   help="perception: register each panel from wide views first ([panel_registration])")
    b.add_argument("--plants", type=float, default=None, metavar="GROWTH",
                   help="perception, with --register: every slot holds a plant of this growth (0..1), as a panel "
                        "returning for its harvest; only the registration is measured")
    b.add_argument("--requests", type=int, default=100_000, help="soak: requests in all (default 100000)")
    b.add_argument("--sessions", type=int, default=40, help="soak: concurrent client sessions (default 40)")
    b.add_argument("--settle", type=float, default=15.0, help="soak: idle time before the last reading (s)")
    b.add_argument("--json", type=Path, help="also write the figures as JSON")
    b.set_defaults(func=cmd_bench)

    pc = sub.add_parser("perceive", help="look at a slot and estimate its pose (simulated workstation)",
                        description="Moves the wrist camera to the slot's view pose, takes one RGB-D image, "
                        "estimates the slot pose and writes colour, depth (16-bit mm), mask and overlay PNGs.")
    pc.add_argument("--slot", default="1,2", help="TUBE,SLOT (default 1,2)")
    pc.add_argument("--seed", type=int, default=0, help="the simulated panel arrival")
    pc.add_argument("--view-distance", type=float, default=None, help="camera to slot mouth (m; default: config)")
    pc.add_argument("--out", default="out/perceive", help="folder for the pictures")
    pc.add_argument("--json", action="store_true")
    pc.set_defaults(func=cmd_perceive)

    from cvfd.doctor import cmd_doctor

    dr = sub.add_parser("doctor", help="what this machine lacks for the configured cell: packages, real-time "
                        "kernel, robot, camera, store, bus (exit 1 if something fails)")
    dr.add_argument("--config", type=Path, default=argparse.SUPPRESS, help="configuration TOML (as cvfd --config)")
    dr.add_argument("--json", action="store_true", help="machine-readable report")
    dr.set_defaults(func=cmd_doctor)

    from cvfd.calibrate_cli import add_calibrate_commands

    add_calibrate_commands(sub)

    from cvfd.daemon_cli import add_commands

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
