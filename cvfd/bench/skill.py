"""``cvfd bench``: speed of the skill pipeline on this machine, and trajectory durations.

Measures (median of several runs, wall clock, one process):
- screw segmentation of a 60 s demonstration sampled at 100 Hz (target < 0.5 s);
- planning of a full transplant to a new slot: transfer + ScLERP-RMRC + ruckig
  time-scaling (target < 100 ms), and the 1 kHz check separately;
- the executed trajectory's duration against the demonstration's.
"""

from __future__ import annotations

import json
import statistics
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, TypeVar

import numpy as np

from cvfd.config import CvfdConfig
from cvfd.planning.check import check_trajectory
from cvfd.planning.planner import plan_motion
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.skill.demonstration import TaskInstance
from cvfd.skill.segmentation import segment_poses
from cvfd.skill.skill import learn_skill, transfer

REPEATS = 5
DEMO_DURATION_S = 60.0
RATE_HZ = 100.0

T = TypeVar("T")


def _median_time(fn: Callable[[], T], repeats: int = REPEATS) -> tuple[float, T]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def run_skill_bench(seed: int = 0, json_out: Path | None = None, config: CvfdConfig = CvfdConfig()) -> int:
    from sim_backend.farmer import Farmer, FarmerStyle

    model = PandaModel()
    L = Farmer(model).layout
    # A slow, hesitant farmer: one transplant stretched to about 60 s at 100 Hz.
    style = FarmerStyle(rate_hz=RATE_HZ)
    for attempt in range(3):  # the pace does not scale exactly: stretch until near 60 s
        long_demo = Farmer(model, style=style, seed=seed).transplant(L.pod_pose(), L.slot_pose(0.0, 0.32))
        k = long_demo.duration / DEMO_DURATION_S
        style = replace(
            style,
            speed_m_s=style.speed_m_s * k,
            angular_speed_rad_s=style.angular_speed_rad_s * k,
            pause_s=style.pause_s / k,
            gripper_pause_s=style.gripper_pause_s / k,
            gripper_motion_s=style.gripper_motion_s / k,
        )
    seg_s, seg = _median_time(lambda: segment_poses(long_demo.T_base_tcp, config.skill.segmentation))

    demo = Farmer(model, seed=seed).transplant(L.pod_pose(), L.slot_pose(0.0, 0.32))
    learn_s, skill = _median_time(lambda: learn_skill(demo, config.skill))
    rng = np.random.default_rng(seed)
    slots = [(float(rng.uniform(-0.15, 0.15)), float(rng.uniform(0.25, 0.45))) for _ in range(REPEATS)]
    plan_times, check_times, durations = [], [], []
    for y, z in slots:
        task = TaskInstance({"pod": L.pod_pose(0.04, 0.0), "slot": L.slot_pose(y, z)})
        t0 = time.perf_counter()
        motion = plan_motion(model, Q_READY, transfer(skill, task), config.planning, config.time_scaling)
        plan_times.append(time.perf_counter() - t0)
        # The check of the TCP's deviation from the screws is not part of planning: time it alone.
        t1 = time.perf_counter()
        check_trajectory(motion.trajectory, model.limits, model)
        check_times.append(time.perf_counter() - t1)
        durations.append(motion.trajectory.duration)
    figures: dict[str, Any] = {
        "segmentation": {
            "demo_duration_s": long_demo.duration,
            "samples": long_demo.n_samples,
            "rate_hz": RATE_HZ,
            "segments": seg.n_segments,
            "median_time_s": seg_s,
            "target_s": 0.5,
        },
        "learn_skill_median_s": learn_s,
        "planning": {
            "what": "transfer + ScLERP-RMRC + ruckig time-scaling + 1 kHz limits check, full transplant",
            "median_time_s": statistics.median(plan_times),
            "max_time_s": max(plan_times),
            "target_s": 0.1,
            "check_with_path_deviation_median_s": statistics.median(check_times),
        },
        "trajectory": {
            "speed_factor": config.time_scaling.speed_factor,
            "demo_duration_s": demo.duration,
            "median_trajectory_duration_s": statistics.median(durations),
            "ratio_to_demo": statistics.median(durations) / demo.duration,
        },
    }
    s, p, t = figures["segmentation"], figures["planning"], figures["trajectory"]
    print(
        f"segmentation: {s['demo_duration_s']:.1f} s demonstration, {s['samples']} samples at {RATE_HZ:.0f} Hz, "
        f"{s['segments']} segments: {s['median_time_s'] * 1e3:.0f} ms (median of {REPEATS}; target < 500 ms)"
    )
    print(
        f"planning, full transplant to a new slot: {p['median_time_s'] * 1e3:.1f} ms median, "
        f"{p['max_time_s'] * 1e3:.1f} ms max over {REPEATS} slots (target < 100 ms)"
    )
    print(
        f"1 kHz check incl. TCP deviation from the screws: {p['check_with_path_deviation_median_s'] * 1e3:.1f} ms median"
    )
    print(
        f"trajectory at speed factor {t['speed_factor']}: {t['median_trajectory_duration_s']:.2f} s median vs "
        f"demonstration {t['demo_duration_s']:.2f} s (ratio {t['ratio_to_demo']:.2f})"
    )
    if json_out:
        Path(json_out).write_text(json.dumps(figures, indent=2))
    return 0
