"""``cvfd bench``: the paper's experiment (default) and the skill, perception, soak and
throughput benchmarks (:mod:`cvfd.bench`); the command's options and what each reads."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from cvfd.cli.args import load_args_config
from cvfd.errors import ConfigError, CvfdError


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

    from cvfd.bench.paper import RANDOM_PANELS, BenchConfig, Experiment
    from cvfd.bench.report import plot, plot_examples, render, summarise, write_json
    from cvfd.cell.panel import panel_spec_to_toml

    cfg = load_args_config(args)
    panels = tuple(str(p) for p in args.panel or ())
    bench = BenchConfig(
        panels=panels,
        demo_tube=_demo_tube(args.demo_tube, panels),
        demos=args.demos,
        trials=args.trials,
        seed=args.seed,
        tasks=tuple(args.tasks.split(",")),
        methods=tuple(args.methods.split(",")),
        noise_scale=args.noise_scale,
        mount_error_m=args.mount_error[0] * 1e-3,
        mount_error_deg=args.mount_error[1],
        pod_drop_probability=args.pod_drop,
        demo_set=args.demo_set,
    )
    t0 = time.perf_counter()

    def progress(done: int, total: int, trial) -> None:
        width = 30
        bar = "#" * int(width * done / total)
        mark = "ok" if trial.success else trial.reason[:50]
        _sys.stderr.write(
            f"\r[{bar:<{width}}] {done}/{total} {time.perf_counter() - t0:5.0f} s  "
            f"{trial.task} {trial.method:<6} slot {trial.slot}: {mark:<50}"
        )
        _sys.stderr.flush()

    if args.ablation:
        return _bench_ablation(args, cfg, bench, progress)
    exp = Experiment(
        bench,
        time_scaling=cfg.time_scaling,
        skill_config=cfg.skill,
        cell=cfg.cell,
        gripper=cfg.gripper,
        perception=cfg.perception,
        progress=progress,
        observe=cfg.observe,
        push_retries=cfg.daemon.push_retries,
    )
    print(
        f"cvfd bench: {len(bench.tasks)} task(s) x {bench.demos} demonstration(s) x {bench.trials} trial(s) x "
        f"{len(exp.planners)} method(s) = {exp.total} runs (seed {bench.seed}, noise x{bench.noise_scale:g}; "
        f"camera mount off by up to {bench.mount_error_m * 1e3:g} mm / {bench.mount_error_deg:g} deg, pod drop "
        f"probability {bench.pod_drop_probability:g})"
    )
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
    print(
        f"\n{len(results)} runs in {time.perf_counter() - t0:.0f} s; JSON {json_path}; pictures "
        + ", ".join(str(p) for p in pictures)
    )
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

    from cvfd.bench.paper import Experiment
    from cvfd.bench.report import render_ablation, summarise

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
        exp = Experiment(
            b,
            time_scaling=cfg.time_scaling,
            skill_config=cfg.skill,
            cell=cfg.cell,
            gripper=cfg.gripper,
            perception=perception,
            progress=progress,
        )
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
        from cvfd.bench.perception import run_perception_bench
        from cvfd.bench.paper import bench_panels
        from cvfd.perception.prior import ViewConfig

        from cvfd.perception.segmenters import build_segmenter

        cfg = load_args_config(args)
        run_perception_bench(
            n_slots=args.slots,
            seed=args.seed,
            noise_scale=args.noise_scale,
            view=ViewConfig(distance_m=args.view_distance),
            json_out=args.json,
            segmenter=build_segmenter(cfg.perception),
            conveyor_error=None
            if args.conveyor_error is None
            else (args.conveyor_error[0] * 1e-3, args.conveyor_error[1]),
            register=args.register,
            registration=cfg.panel_registration,
            specs=bench_panels(tuple(str(x) for x in args.panel), args.seed) if args.panel else None,
            plants=args.plants,
        )
        return 0
    if args.what == "soak":
        from cvfd.bench.soak import SoakConfig, run_soak

        soak = SoakConfig(requests=args.requests, sessions=args.sessions, settle_s=args.settle, seed=args.seed)
        return run_soak(Path(args.out or "out/bench_soak"), soak, json_out=args.json)
    if args.what == "blending":
        from cvfd.bench.blending import run_blending_bench

        against = Path(args.against) if args.against else None
        run_blending_bench(args.random_panels, args.seed, load_args_config(args), args.json, against=against)
        return 0
    if args.what == "fleet":
        from cvfd.bench.fleet import FleetConfig, run_fleet_bench

        sizes = tuple(int(x) for x in args.workstations.split(","))
        run_fleet_bench(FleetConfig(sizes, args.rate, args.duration), json_out=args.json)
        return 0
    if args.what == "throughput":
        from dataclasses import replace

        from cvfd.cli.sim import run_sim

        cfg = load_args_config(args)
        # At the Franka's limits: the full velocity, acceleration and jerk, the hand's fastest fingers.
        cfg = replace(
            cfg,
            time_scaling=replace(cfg.time_scaling, speed_factor=1.0),
            gripper=replace(cfg.gripper, grasp_speed_m_s=0.1, open_speed_m_s=0.1),
        )
        pace = f"paced x{args.real_time_factor:g}" if args.real_time_factor > 0 else "unpaced"
        print(
            f"cvfd bench throughput: cvfd sim at the Franka's limits (speed factor 1.0, fingers at 0.1 m/s, arm {pace})"
        )
        return run_sim(
            out_dir=Path(args.out or "out/bench_throughput"),
            seed=args.seed,
            config=cfg,
            real_time_factor=args.real_time_factor,
        )
    from cvfd.bench.skill import run_skill_bench

    return run_skill_bench(seed=args.seed, json_out=args.json, config=load_args_config(args))


def add_bench_command(sub: argparse._SubParsersAction) -> None:
    """The ``bench`` subcommand and its options."""
    b = sub.add_parser(
        "bench",
        help="the paper's experiment against the baselines (default); or skill speed, "
        "perception accuracy, the cell's throughput",
        description="paper (default): every method (cvfd, replay, rigid transfer, DMP) on the same "
        "trials of transplanting and harvesting, each a fresh panel arrival seen through the D415; "
        "the paper's table, rates with 95%% intervals, failure reasons, JSON and pictures. "
        "skill: segmentation and planning speed, trajectory durations. perception: "
        "slot-pose errors against the simulator's truth over many panels and slots, and time per slot. "
        "soak: the daemon's memory under a flood of mixed requests from many new client sessions. "
        "fleet: what one Zenoh router and one dashboard carry (workstations, statuses per second, latency). "
        "blending: the same tasks planned with key poses passed and rest to rest (motion, the whole-path "
        "bound, planning time, the 1 kHz check).",
    )
    b.add_argument(
        "--random-panels",
        type=int,
        default=8,
        help="blending: random panels planned besides the default one (default 8; drawn with --seed)",
    )
    b.add_argument(
        "--against",
        default=None,
        help="blending: also each task's motion against an earlier run's --json (e.g. "
        "docs/bench-data/blending-d3a035f.json, the version issue 19 started from)",
    )
    b.add_argument(
        "what",
        nargs="?",
        choices=["paper", "skill", "perception", "throughput", "blending", "soak", "fleet"],
        default="paper",
    )
    b.add_argument("--out", default=None, help="paper / throughput: the folder for JSON, pictures, the run's store")
    b.add_argument(
        "--panel",
        "--panels",
        action="append",
        metavar="FILE|random:N",
        help="paper, perception: panel spec file(s), or random:N for N panels drawn from the panel "
        "family with --seed (default: the default panel)",
    )
    b.add_argument(
        "--demo-tube",
        default=None,
        metavar="K|any",
        help="paper: teach on a random slot of tube K, or of any tube (default: 1 on spec files, any on random panels)",
    )
    b.add_argument("--demos", type=int, default=2, help="paper: demonstrations per task and panel (default 2)")
    b.add_argument(
        "--demo-set",
        action="store_true",
        help="paper: a panel's demonstrations are all active together, each trial planned with the one "
        "taught nearest to its slot first (cvfd alone; the same trials as without)",
    )
    b.add_argument("--trials", type=int, default=4, help="paper: trials per demonstration (default 4)")
    b.add_argument("--tasks", default="transplant,harvest", help="paper: tasks, comma-separated")
    b.add_argument("--methods", default="cvfd,replay,rigid,dmp", help="paper: methods, comma-separated")
    b.add_argument(
        "--ablation",
        choices=["noise", "segmenter", "fingers"],
        help="paper: cvfd alone on the same trials with the D415 noise x0, x1, x2, x4, each segmenter, "
        "or longer / shorter / thicker / thinner fingertips on the simulated hand",
    )
    b.add_argument("--seed", type=int, default=0)
    b.add_argument(
        "--real-time-factor",
        type=float,
        default=1.0,
        help="throughput: pace the simulated arm to the wall clock (default 1.0, real speed: what is "
        "planned while the arm moves overlaps as on a real cell; 0: as fast as possible)",
    )
    b.add_argument("--slots", type=int, default=60, help="perception: number of slots (default 60)")
    b.add_argument("--noise-scale", type=float, default=1.0, help="perception: D415 noise x this (0: exact images)")
    b.add_argument(
        "--mount-error",
        type=float,
        nargs=2,
        default=(0.0, 0.0),
        metavar=("MM", "DEG"),
        help="paper: each trial's camera knocked off its calibration (after teaching) by a random direction "
        "and up to MM mm and DEG deg",
    )
    b.add_argument(
        "--pod-drop",
        type=float,
        default=0.0,
        metavar="P",
        help="paper: chance that a carried pod falls out of the fingers on the way",
    )
    b.add_argument("--view-distance", type=float, default=0.25, help="perception: camera to slot mouth (m)")
    b.add_argument(
        "--conveyor-error",
        type=float,
        nargs=2,
        default=None,
        metavar=("MM", "DEG"),
        help="perception: panels stop up to MM mm (x and y) and DEG deg off (default: the simulator's)",
    )
    b.add_argument(
        "--register",
        action="store_true",
        help="perception: register each panel from wide views first ([panel_registration])",
    )
    b.add_argument(
        "--plants",
        type=float,
        default=None,
        metavar="GROWTH",
        help="perception, with --register: every slot holds a plant of this growth (0..1), as a panel "
        "returning for its harvest; only the registration is measured",
    )
    b.add_argument("--requests", type=int, default=100_000, help="soak: requests in all (default 100000)")
    b.add_argument("--sessions", type=int, default=40, help="soak: concurrent client sessions (default 40)")
    b.add_argument("--settle", type=float, default=15.0, help="soak: idle time before the last reading (s)")
    b.add_argument(
        "--workstations", default="1,10,50,100", metavar="N,N,...", help="fleet: farm sizes (default 1,10,50,100)"
    )
    b.add_argument("--rate", type=float, default=10.0, help="fleet: statuses per second per workstation (default 10)")
    b.add_argument("--duration", type=float, default=10.0, help="fleet: seconds measured per farm size (default 10)")
    b.add_argument("--json", type=Path, help="also write the figures as JSON")
    b.set_defaults(func=cmd_bench)
