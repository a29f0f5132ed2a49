"""``cvfd bench blending``: the same tasks planned with key poses passed and rest to rest.

The simulated farmer teaches a transplant and a harvest on slot (1, 2) of the default
panel (as in ``cvfd sim``). Every slot of the default panel and of ``random_panels``
random ones (:func:`cvfd.bench.panel_family.random_panels`) is planned from the ready
pose at the Franka's limits as the daemon plans it (every turn and tilt, the cell and
panel models), once with ``[time_scaling] blend_joins`` and once without (every key pose
a stop). Reported per task kind: the motion times and how many are shorter, equal or
longer; the blended motion over the whole-path time-optimal bound
(:func:`cvfd.bench.optimal.whole_path_optimal_duration`), under the Franka's limits and
under the limits the planner plans to (its safety margin); planning times; and the
blended plans' 1 kHz check (every limit, the TCP's distance from the screws, and what
blending added to it over the rest-to-rest plan). With ``against``, also each task's
motion against an earlier run's (:func:`compare_with`): the same bench's ``--json`` of
another version, or ``docs/bench-data/blending-d3a035f.json``, the motions of the version
issue 19 started from (rest to rest, planned by a script of that version over the same
tasks). Times in seconds, distances in m, rad.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from cvfd.bench.optimal import whole_path_optimal_duration
from cvfd.bench.panel_family import random_panels
from cvfd.cell.panel import DEFAULT_PANEL_PATH, load_panel_spec
from cvfd.config import CvfdConfig
from cvfd.daemon.task_planning import plan_slot_task
from cvfd.errors import ConfigError, CvfdError
from cvfd.planning.check import check_trajectory
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.screw.batch import poses_to_arrays
from cvfd.skill.demonstration import Demonstration, TaskKind
from cvfd.skill.skill import learn_skill

#: The slot the farmer teaches on, as in ``cvfd sim``.
TEACH_SLOT = (1, 2)


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=float)
    return {"p50": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def run_blending_bench(
    random_panel_count: int = 8,
    seed: int = 0,
    config: CvfdConfig = CvfdConfig(),
    json_out: Path | None = None,
    max_slots: int = 0,
    against: Path | None = None,
) -> dict[str, Any]:
    """Plan every slot (the first ``max_slots`` of each panel, 0: all) both ways and print
    and return the summary (also written to ``json_out``); with ``against`` (a JSON file,
    :func:`compare_with`), the summary's ``against`` holds each kind's comparison.
    Raises :class:`~cvfd.errors.ConfigError`, before planning anything, for an
    ``against`` file it cannot read or one planned from other demonstrations."""
    earlier, earlier_digests = read_motions(against) if against is not None else ({}, {})
    from sim_backend.session import SimSession

    session = SimSession.build(seed=0)
    demos = {
        TaskKind.TRANSPLANT: session.teach_transplant(0, TEACH_SLOT),
        TaskKind.HARVEST: session.teach_harvest(TEACH_SLOT),
    }
    digests = {kind.value: demonstration_digest(demo) for kind, demo in demos.items()}
    if against is not None:
        _check_same_demonstrations(against, earlier_digests, digests)
    skills = {kind: learn_skill(demo, config.skill) for kind, demo in demos.items()}
    fast = replace(config.time_scaling, speed_factor=1.0)
    ways = {blend: replace(config, time_scaling=replace(fast, blend_joins=blend)) for blend in (True, False)}
    model = PandaModel()
    m = fast.safety_margin
    planned_to = model.limits.scaled(m, m, m)
    rows: dict[str, list[dict[str, Any]]] = {kind.value: [] for kind in skills}
    refused = {kind.value: 0 for kind in skills}
    specs = [load_panel_spec(DEFAULT_PANEL_PATH)]
    if random_panel_count > 0:
        specs += random_panels(random_panel_count, seed=seed)
    for spec in specs:
        cell = config.cell.cell_model(model, spec)
        slots = spec.slot_ids()[: max_slots or None]
        for kind, skill in skills.items():
            for sid in slots:
                T = spec.nominal_slot_pose(sid)
                panel = config.cell.panel_model(model, spec, sid, T, config.cell.stems(kind, []))
                pod = 0 if kind == TaskKind.TRANSPLANT else None
                plans, seconds = {}, {}
                try:
                    for blend, cfg in ways.items():
                        t0 = time.perf_counter()
                        plans[blend] = plan_slot_task(
                            model, Q_READY, skill, cfg, T, cell, panel, pod, list(range(1, 10)),
                            collar_length_m=spec.tube_of(sid).collar_length_m,
                        )  # fmt: skip
                        seconds[blend] = time.perf_counter() - t0
                except CvfdError:
                    refused[kind.value] += 1
                    continue
                blended, rest = plans[True].trajectory, plans[False].trajectory
                check = check_trajectory(blended, model.limits, model)
                reference = check_trajectory(rest, model.limits, model)
                rows[kind.value].append(
                    {
                        "panel": spec.name,
                        "slot": list(sid),
                        "turn_tilt_rad": [plans[True].turn_rad, plans[True].tilt_rad],
                        "rest_turn_tilt_rad": [plans[False].turn_rad, plans[False].tilt_rad],
                        "blended_s": blended.duration,
                        "rest_to_rest_s": rest.duration,
                        "vs_bound": blended.duration / whole_path_optimal_duration(blended, model.limits),
                        "vs_bound_planned_to": blended.duration / whole_path_optimal_duration(blended, planned_to),
                        "planning_blended_s": seconds[True],
                        "planning_rest_to_rest_s": seconds[False],
                        "within_limits": float(check.ok),
                        "deviation_m": check.max_path_deviation_m,
                        "deviation_rad": check.max_path_deviation_rad,
                        "added_m": check.max_path_deviation_m - reference.max_path_deviation_m,
                        "added_rad": check.max_path_deviation_rad - reference.max_path_deviation_rad,
                    }
                )
    summary = {kind: _summary(r, refused[kind]) for kind, r in rows.items()}
    print(_report(summary, random_panel_count, seed))
    if against is not None:
        summary["against"] = {kind: compare_with(r, earlier.get(kind, {})) for kind, r in rows.items()}
        print(_against_report(summary["against"], against))
    if json_out is not None:
        Path(json_out).write_text(json.dumps({"summary": summary, "demonstrations": digests, "tasks": rows}, indent=1))
    return summary


def _summary(rows: list[dict[str, Any]], refused: int) -> dict[str, Any]:
    if not rows:
        return {"tasks": 0, "refused": refused}
    new = np.array([r["blended_s"] for r in rows])
    old = np.array([r["rest_to_rest_s"] for r in rows])
    change = new / old - 1.0
    return {
        "tasks": len(rows),
        "refused": refused,
        "mean_blended_s": float(new.mean()),
        "mean_rest_to_rest_s": float(old.mean()),
        "change": {"mean": float(change.mean()), "min": float(change.min()), "max": float(change.max())},
        "shorter": int(np.sum(new < old - 1e-9)),
        "equal": int(np.sum(np.abs(new - old) <= 1e-9)),
        "longer": int(np.sum(new > old + 1e-9)),
        **{key: _stats([r[key] for r in rows]) for key in ("vs_bound", "vs_bound_planned_to", "added_m", "added_rad")},
        "planning_blended_s": _stats([r["planning_blended_s"] for r in rows]),
        "planning_rest_to_rest_s": _stats([r["planning_rest_to_rest_s"] for r in rows]),
        "all_within_limits": bool(all(r["within_limits"] for r in rows)),
        "deviation_m_max": float(max(r["deviation_m"] for r in rows)),
        "deviation_rad_max": float(max(r["deviation_rad"] for r in rows)),
    }


def _report(summary: dict[str, Any], random_panel_count: int, seed: int) -> str:
    lines = [
        f"cvfd bench blending: the default panel and {random_panel_count} random ones (seed {seed}), every slot, "
        "from the ready pose at the Franka's limits"
    ]
    for kind, s in summary.items():
        if not s["tasks"]:
            lines.append(f"  {kind}: nothing planned ({s['refused']} refused)")
            continue
        c = s["change"]
        lines += [
            f"  {kind}: {s['tasks']} tasks ({s['refused']} refused); motion {s['mean_rest_to_rest_s']:.3f} s rest to "
            f"rest -> {s['mean_blended_s']:.3f} s blended ({100 * c['mean']:+.1f} %, {100 * c['min']:+.1f} .. "
            f"{100 * c['max']:+.1f} %); shorter {s['shorter']}, equal {s['equal']}, longer {s['longer']}",
            f"    over the whole-path bound p50 {s['vs_bound']['p50']:.3f} p95 {s['vs_bound']['p95']:.3f} "
            f"max {s['vs_bound']['max']:.3f}; at the planned limits p50 {s['vs_bound_planned_to']['p50']:.3f} "
            f"p95 {s['vs_bound_planned_to']['p95']:.3f}",
            f"    planning p50/p95 rest to rest {1e3 * s['planning_rest_to_rest_s']['p50']:.0f}/"
            f"{1e3 * s['planning_rest_to_rest_s']['p95']:.0f} ms, blended {1e3 * s['planning_blended_s']['p50']:.0f}/"
            f"{1e3 * s['planning_blended_s']['p95']:.0f} ms",
            f"    1 kHz: within every limit {s['all_within_limits']}; TCP from the screws at most "
            f"{1e3 * s['deviation_m_max']:.3f} mm / {np.degrees(s['deviation_rad_max']):.3f} deg, blending added "
            f"at most {1e3 * s['added_m']['max']:.3f} mm / {np.degrees(s['added_rad']['max']):.3f} deg",
        ]
    return "\n".join(lines)


def read_motions(
    path: Path,
) -> tuple[dict[str, dict[tuple[str, tuple[int, ...]], float]], dict[str, str]]:
    """Each task's motion (s) in an earlier ``--json`` of this bench (``tasks``: per kind,
    rows with ``panel``, ``slot``, ``blended_s``): kind -> (panel, slot) -> seconds; and
    the digests of the demonstrations they were planned from (``demonstrations``: kind
    -> :func:`demonstration_digest`; empty where the file has none). Raises ConfigError
    for a file that is not such a JSON."""
    try:
        doc = json.loads(Path(path).read_text())
        motions = {
            kind: {(str(r["panel"]), tuple(int(i) for i in r["slot"])): float(r["blended_s"]) for r in rows}
            for kind, rows in doc["tasks"].items()
        }
        return motions, {str(k): str(v) for k, v in doc.get("demonstrations", {}).items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise ConfigError(
            f"bench blending --against {path}: not a JSON of this bench's tasks ({type(e).__name__}: {e}); "
            "pass the file another run wrote with --json"
        ) from e


def compare_with(rows: list[dict[str, Any]], earlier: dict[tuple[str, tuple[int, ...]], float]) -> dict[str, Any]:
    """This run's motions (``rows``, as in the JSON) against ``earlier``'s on the tasks both
    planned: how many are shorter, equal (within 1 ns), longer, the relative change, and
    how many of this run's tasks ``earlier`` lacks."""
    pairs = [(r["blended_s"], earlier[key]) for r in rows if (key := (r["panel"], tuple(r["slot"]))) in earlier]
    if not pairs:
        return {"tasks": 0, "missing": len(rows)}
    new, old = np.array(pairs).T
    change = new / old - 1.0
    return {
        "tasks": len(pairs),
        "missing": len(rows) - len(pairs),
        "shorter": int(np.sum(new < old - 1e-9)),
        "equal": int(np.sum(np.abs(new - old) <= 1e-9)),
        "longer": int(np.sum(new > old + 1e-9)),
        "mean_s": float(new.mean()),
        "mean_earlier_s": float(old.mean()),
        "change": {"mean": float(change.mean()), "min": float(change.min()), "max": float(change.max())},
    }


def _against_report(against: dict[str, dict[str, Any]], path: Path) -> str:
    lines = [f"  against {path}:"]
    for kind, a in against.items():
        if not a["tasks"]:
            lines.append(f"    {kind}: no task in common ({a['missing']} not in the file)")
            continue
        c = a["change"]
        lines.append(
            f"    {kind}: {a['tasks']} tasks in both ({a['missing']} not in the file); motion {a['mean_earlier_s']:.3f} "
            f"-> {a['mean_s']:.3f} s ({100 * c['mean']:+.1f} %, {100 * c['min']:+.1f} .. {100 * c['max']:+.1f} %); "
            f"shorter {a['shorter']}, equal {a['equal']}, longer {a['longer']}"
        )
    return "\n".join(lines)


def demonstration_digest(demo: Demonstration) -> str:
    """A short fingerprint (16 hex digits) of a demonstration's samples: times (s), TCP
    positions (m) and quaternions, gripper widths (m), rounded to 1e-9 (a demonstration
    written to a file and read back moves its quaternions by an ulp). Two runs of the
    bench compare only when their demonstrations have the same digest."""
    P, Q = poses_to_arrays(demo.T_base_tcp)
    h = hashlib.sha256()
    for a in (demo.t, P, Q, demo.gripper_width if demo.gripper_width is not None else np.zeros(0)):
        h.update((np.round(np.asarray(a, dtype=np.float64), 9) + 0.0).tobytes() + b"|")  # + 0.0: no -0.0
    return h.hexdigest()[:16]


def _check_same_demonstrations(path: Path, earlier: dict[str, str], now: dict[str, str]) -> None:
    """Refuse an earlier run planned from other demonstrations (the same slots, other
    motions: no comparison of the same tasks)."""
    other = {kind: (earlier[kind], d) for kind, d in now.items() if kind in earlier and earlier[kind] != d}
    if other:
        said = ", ".join(f"{kind} {old} here {new}" for kind, (old, new) in other.items())
        raise ConfigError(
            f"bench blending --against {path}: its tasks were planned from other demonstrations ({said}); "
            "compare runs taught alike (run the other version's bench, or write the file again)"
        )
