"""``cvfd sim``: the pipeline on the simulated workstation.

Two parts. First the skill pipeline on the kinematic model: the simulated farmer
shows a transplant and a harvest once each; cvfd stores each demonstration (MCAP),
reads it back as production would, learns the skill and plans it for other slots
(ScLERP-RMRC, ruckig, 1 kHz check). Then the simulated workstation through the HAL:
teach in guiding mode, plan, execute on the simulated Panda and hand, and the judge's
verdicts. Perception and the daemon join in later issues.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from cvfd.config import CvfdConfig
from cvfd.errors import PlanningError
from cvfd.planning.planner import plan_motion
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.skill.demo_io import read_demonstration, write_demonstration
from cvfd.skill.demonstration import TaskInstance
from cvfd.skill.skill import learn_skill, transfer

#: Slots of the simulated panel that the runs plan for: (lateral y, height z) in m.
PANEL_SLOTS = [(y, z) for z in (0.25, 0.32, 0.39, 0.46) for y in (-0.15, -0.075, 0.0, 0.075, 0.15)]


def _run_task(name, demo, instances, model, config, out_dir: Path) -> tuple[list[dict], object]:
    from cvfd.plots import plot_demonstration, plot_trajectory

    path = write_demonstration(demo, out_dir / f"{name}_demo.mcap")
    demo = read_demonstration(path)
    t0 = time.perf_counter()
    skill = learn_skill(demo, config.skill)
    learn_s = time.perf_counter() - t0
    print(f"\n{name}: demonstration {demo.n_samples} samples, {demo.duration:.1f} s -> "
          f"{skill.segmentation.n_segments} screw segments in {learn_s * 1e3:.0f} ms; phases: "
          + ", ".join(f"{p.object_name} ({len(p.key_poses)} key poses)" for p in skill.phases)
          + "; gripper: " + ", ".join(f"{e.action.value}@{e.index}" for e in skill.events))
    print(f"  {'slot y,z [m]':<14} {'segments':>8} {'plan [ms]':>9} {'motion [s]':>10} "
          f"{'path dev [mm / deg]':>19} {'max v/a/j of limit':>19}")
    rows, first_plan = [], None
    for label, task in instances:
        plan = transfer(skill, task)
        try:
            motion = plan_motion(model, Q_READY, plan, config.planning, config.time_scaling,
                                 check_path_deviation=True)
        except PlanningError as e:
            print(f"  {label:<14} not planned: {e}")
            rows.append({"slot": label, "ok": False, "error": str(e)})
            continue
        r = motion.report
        print(f"  {label:<14} {len(motion.steps):>8} {motion.planning_time_s * 1e3:>9.1f} "
              f"{motion.trajectory.duration:>10.2f} "
              f"{r.max_path_deviation_m * 1e3:>9.3f} / {np.degrees(r.max_path_deviation_rad):<7.3f} "
              f"{r.max_velocity_ratio:>5.2f}/{r.max_acceleration_ratio:.2f}/{r.max_jerk_ratio:.2f}")
        rows.append({"slot": label, "ok": True, **motion.summary()})
        if first_plan is None:
            first_plan = (plan, motion)
    plot_demonstration(demo, skill, out_dir / f"{name}_demo.png", plan=first_plan[0] if first_plan else None)
    if first_plan is not None:
        times, q, dq, _ = first_plan[1].trajectory.sample_uniform()
        plot_trajectory(times, q, dq, model.limits.dq_max, out_dir / f"{name}_trajectory.png",
                        title=f"{name}, first transferred slot")
    return rows, skill


def run_sim(out_dir: Path, n_slots: int = 5, seed: int = 0, config: CvfdConfig = CvfdConfig()) -> int:
    from sim_backend.farmer import Farmer

    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    model = PandaModel()
    farmer = Farmer(model, seed=seed)
    L = farmer.layout
    demo_slot = L.slot_pose(0.0, 0.32)
    picks = rng.choice(len(PANEL_SLOTS), size=min(n_slots, len(PANEL_SLOTS)), replace=False)
    targets = [PANEL_SLOTS[i] for i in picks]

    transplant = farmer.transplant(L.pod_pose(), demo_slot)
    pods = [(0.04 * (k % 3 - 1), 0.04 * (k // 3 % 3 - 1)) for k in range(len(targets))]
    t_instances = [
        (f"{y:+.3f},{z:.2f}", TaskInstance({"pod": L.pod_pose(*pods[k]), "slot": L.slot_pose(y, z)}))
        for k, (y, z) in enumerate(targets)
    ]
    harvest = farmer.harvest(demo_slot, L.tray_pose())
    h_instances = [(f"{y:+.3f},{z:.2f}", TaskInstance({"slot": L.slot_pose(y, z), "tray": L.tray_pose()}))
                   for y, z in targets]
    print(f"cvfd sim: one demonstration per task at slot (0.000, 0.32); planning for {len(targets)} other slots")
    results = {}
    for name, demo, instances in (("transplant", transplant, t_instances), ("harvest", harvest, h_instances)):
        results[name], _ = _run_task(name, demo, instances, model, config, out_dir)
    ws_ok, ws_n = run_workstation(seed=seed, config=config, out_dir=out_dir)
    results["workstation"] = {"successes": ws_ok, "attempts": ws_n}
    (out_dir / "summary.json").write_text(json.dumps(results, indent=2))
    n_ok = sum(r["ok"] for name in ("transplant", "harvest") for r in results[name])
    n_all = sum(len(results[name]) for name in ("transplant", "harvest"))
    print(f"\n{n_ok}/{n_all} plans made and checked; files in {out_dir}/")
    return 0 if n_ok == n_all else 1


def run_workstation(n_slots: int = 4, seed: int = 0, config: CvfdConfig = CvfdConfig(),
                    out_dir: Path | None = None) -> tuple[int, int]:
    """Look, teach, plan, execute and judge on the simulated workstation (HAL devices).

    cvfd looks at the slot to be taught (perception from one RGB-D image) and the
    farmer teaches the transplant there in guiding mode; for every other slot cvfd
    looks, transfers the skill onto the estimated slot pose and the tray's next cell,
    plans, and executes. The simulator's judge gives each verdict from ground truth
    (the pipeline never sees it). Returns (successes, attempts)."""
    from cvfd.hal.factory import build_devices
    from cvfd.perception.segmenters import build_segmenter
    from cvfd.perception.look import look_at_slot
    from cvfd.perception.prior import slot_prior
    from cvfd.planning.execute import execute_motion
    from sim_backend.judge import judge_transplant
    from sim_backend.upper_bound import go_ready

    devices = build_devices(replace(config.hal, sim_seed=seed))
    session = devices.sim  # ground truth: the farmer and the judge only
    spec = session.workcell.spec
    tray = session.workcell.sapling_tray
    model = session.model
    segmenter = build_segmenter(config.perception)

    def look(sid):
        return look_at_slot(devices.robot, devices.camera, model, slot_prior(spec, sid), segmenter,
                            planning=config.planning, time_scaling=config.time_scaling)

    taught = (1, 2)
    seen = look(taught)
    if seen.estimate is None:
        print(f"\nworkstation: slot {taught} could not be seen: {seen.refusals[-1]}")
        return 0, 0
    go_ready(session, config.time_scaling)
    demo = session.teach_transplant(0, taught)
    session.workcell.plant(taught, 0.0, pod_name=session.pod_name(0))
    demo = replace(demo, task=TaskInstance({"pod": tray.cell_pose(0), "slot": seen.estimate.T_base_slot}))
    if out_dir is not None:
        write_demonstration(demo, out_dir / "workstation_transplant_demo.mcap")
    skill = learn_skill(demo, config.skill)
    print(f"\nworkstation: cvfd looked at slot {taught}, the farmer taught a transplant there in guiding mode "
          f"({demo.duration:.1f} s, {skill.segmentation.n_segments} segments). For each other slot: look, "
          "estimate the slot pose, plan, execute on the simulated Panda; the judge's verdicts:")
    others = [s for s in spec.slot_ids() if s != taught and s[0] in (0, 1)][:n_slots]
    successes = 0
    for k, sid in enumerate(others, start=1):
        go_ready(session, config.time_scaling)
        seen = look(sid)
        if seen.estimate is None:
            print(f"  slot {sid}: skipped, not seen: {seen.refusals[-1]}")
            continue
        go_ready(session, config.time_scaling)
        task = TaskInstance({"pod": tray.cell_pose(k), "slot": seen.estimate.T_base_slot})
        try:
            motion = plan_motion(model, devices.robot.state().q, transfer(skill, task), config.planning,
                                 config.time_scaling)
        except PlanningError as e:
            print(f"  slot {sid}: not planned: {e}")
            continue
        n0 = len(session.robot.executions)
        report = execute_motion(motion, devices.robot, devices.gripper)
        verdict = judge_transplant(session.physics, sid, session.pod_name(k), session.robot.executions[n0:])
        error = (seen.estimate.T_base_slot.inverse() * session.workcell.slot_pose(sid)).translation
        print(f"  slot {sid}: {verdict.reason:<40} (estimate off by {np.linalg.norm(error) * 1e3:.2f} mm, "
              f"judged from ground truth)")
        successes += verdict.success
        if not report.completed:
            devices.robot.recover()
            devices.gripper.move(devices.gripper.max_width_m)
        if verdict.success:
            session.workcell.plant(sid, 0.0, pod_name=session.pod_name(k))
    print(f"  {successes}/{len(others)} transplants succeeded")
    return successes, len(others)
