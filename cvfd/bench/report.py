"""The experiment's report: the paper's table, rates with confidence intervals, failure
reasons, errors and times, as text, JSON and pictures."""

from __future__ import annotations

import json
import math
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from cvfd.bench.paper import Trial

#: Two-sided 95 % normal quantile.
Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial rate (lower, upper), in [0, 1]; (0, 1) for n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def _stats(values: list[float | None]) -> dict | None:
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return None
    a = np.asarray(v)
    return {"n": len(v), "p50": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def summarise(results: list[Trial]) -> dict:
    """Per task and method: the paper's rows (one per demonstration), the rate with its
    95 % Wilson interval, failure reasons, rate by tube spec, errors and times."""
    out: dict = {}
    groups: dict[tuple[str, str], list[Trial]] = defaultdict(list)
    for r in results:
        groups[(r.task, r.method)].append(r)
    for (task, method), rs in groups.items():
        ok = sum(r.success for r in rs)
        lo, hi = wilson_interval(ok, len(rs))
        rows = []
        for d in sorted({(r.panel, r.demo) for r in rs}):
            mine = [r for r in rs if (r.panel, r.demo) == d]
            rows.append(
                {"panel": d[0], "demo": d[1] + 1, "trials": len(mine), "successes": sum(r.success for r in mine)}
            )
        by_spec = {}
        for spec in sorted({r.tube_spec for r in rs}):
            mine = [r for r in rs if r.tube_spec == spec]
            by_spec[spec] = {
                "trials": len(mine),
                "successes": sum(r.success for r in mine),
                "demonstrated_spec": any(r.tube_spec == r.demo_tube_spec for r in mine),
            }
        reasons = Counter(reason for r in rs if not r.success for reason in _reasons(r.reason))
        by_panel = {}
        for panel in dict.fromkeys(r.panel for r in rs):
            mine = [r for r in rs if r.panel == panel]
            n_ok = sum(r.success for r in mine)
            by_panel[panel] = {
                "trials": len(mine),
                "successes": n_ok,
                "ci95": list(wilson_interval(n_ok, len(mine))),
                "refused": sum(refused_before_moving(r) for r in mine),
            }
        refused = sum(refused_before_moving(r) for r in rs)
        out.setdefault(task, {})[method] = {
            "trials": len(rs),
            "successes": ok,
            "rate": ok / len(rs),
            "ci95": [lo, hi],
            "rows": rows,
            "by_tube_spec": by_spec,
            "by_panel": by_panel,
            "failure_reasons": dict(reasons.most_common()),
            "refused": refused,
            "failed_after_moving": len(rs) - ok - refused,
            "slot_error_m": _stats([r.slot_error_m for r in rs]),
            "slot_error_rad": _stats([r.slot_error_rad for r in rs]),
            "axis_deviation_m": _stats([r.axis_deviation_m for r in rs]),
            "planning_s": _stats([r.planning_s for r in rs]),
            "motion_s": _stats([r.motion_s for r in rs]),
            "optimal_ratio": _stats([r.optimal_ratio for r in rs]),
            "whole_path_ratio": _stats([r.whole_path_ratio for r in rs]),
        }
        if method == "cvfd":
            out[task][method]["observed"] = observed_against_judge(rs)
    return out


def observed_against_judge(rs: list[Trial]) -> dict:
    """cvfd's observed outcome against the judge's, over trials: the confusion matrix,
    silent failures (the judge failed what cvfd saw succeed) among the judge's failures
    and false alarms (cvfd saw fail what the judge passed) among its successes, with 95 %
    Wilson intervals; the verdicts; the recoveries and how they ended."""
    pairs = [(r.success, bool(r.observed_success)) for r in rs]
    true_ok = [seen for ok, seen in pairs if ok]
    true_failed = [seen for ok, seen in pairs if not ok]
    silent, alarms = sum(true_failed), sum(not seen for seen in true_ok)
    recovered = [r for r in rs if r.recovered]
    return {
        "confusion": {
            "judge_ok_seen_ok": sum(true_ok),
            "judge_ok_seen_failed": alarms,
            "judge_failed_seen_ok": silent,
            "judge_failed_seen_failed": len(true_failed) - silent,
        },
        "silent_failures": silent,
        "silent_rate_ci95": list(wilson_interval(silent, len(true_failed))),
        "false_alarms": alarms,
        "false_alarm_rate": alarms / len(true_ok) if true_ok else 0.0,
        "false_alarm_ci95": list(wilson_interval(alarms, len(true_ok))),
        "verdicts": dict(Counter(r.observed or "none" for r in rs).most_common()),
        "recovered": len(recovered),
        "recovered_then_succeeded": sum(r.success for r in recovered),
        "recovered_then_seen_ok": sum(bool(r.observed_success) for r in recovered),
    }


def refused_before_moving(r: Trial) -> bool:
    """The trial failed without the arm taking the task: the slot was not seen or no
    plan passed the checks (a refusal with its reason, not a failure in the cell)."""
    return not r.success and r.reason.startswith(("not planned", "slot not seen"))


def _reasons(reason: str) -> list[str]:
    if reason.startswith(("not planned", "slot not seen")):
        return [reason.split(":")[0]]
    reason = reason.split(" [")[0]  # the robot's own message is in the JSON, not in the counts
    return [part.strip() for part in reason.split(";") if part.strip()] or ["unknown"]


def _fmt(stats: dict | None, scale: float, unit: str, digits: int = 2) -> str:
    if stats is None:
        return "-"
    return f"{stats['p50'] * scale:.{digits}f} / {stats['p95'] * scale:.{digits}f} {unit}"


def render(summary: dict) -> str:
    """The text report."""
    lines = []
    for task, methods in summary.items():
        lines.append(f"\n{task}")
        lines.append(f"  {'method':<8} {'demo':>4} {'trials':>6} {'successes':>9}  panel")
        for method, s in methods.items():
            for row in s["rows"]:
                lines.append(f"  {method:<8} {row['demo']:>4} {row['trials']:>6} {row['successes']:>9}  {row['panel']}")
        lines.append(
            f"  {'method':<8} {'success':>14} {'95% CI':>15}  {'axis dev p50/p95':>18}  "
            f"{'plan p50':>9} {'motion p50':>10} {'vs optimal':>10} {'vs whole path p50/p95':>22}"
        )
        for method, s in methods.items():
            lo, hi = s["ci95"]
            ratio = "-" if s["optimal_ratio"] is None else f"{s['optimal_ratio']['p50']:.2f}x"
            whole = s.get("whole_path_ratio")
            whole_text = "-" if whole is None else f"{whole['p50']:.2f}x / {whole['p95']:.2f}x"
            plan = "-" if s["planning_s"] is None else f"{s['planning_s']['p50'] * 1e3:.0f} ms"
            motion = "-" if s["motion_s"] is None else f"{s['motion_s']['p50']:.1f} s"
            lines.append(
                f"  {method:<8} {s['successes']:>4}/{s['trials']:<4} {100 * s['rate']:5.1f}% "
                f"[{100 * lo:5.1f}, {100 * hi:5.1f}]%  {_fmt(s['axis_deviation_m'], 1e3, 'mm'):>18}  "
                f"{plan:>9} {motion:>10} {ratio:>10} {whole_text:>22}"
            )
        for method, s in methods.items():
            specs = ", ".join(
                f"{k}{' (demo)' if v['demonstrated_spec'] else ''}: {v['successes']}/{v['trials']}"
                for k, v in s["by_tube_spec"].items()
            )
            lines.append(f"  {method:<8} by tube spec: {specs}")
            if len(s["by_panel"]) > 1:
                lines.append(
                    f"  {method:<8} by panel: "
                    + ", ".join(
                        f"{k}: {v['successes']}/{v['trials']}" + (f" ({v['refused']} refused)" if v["refused"] else "")
                        for k, v in s["by_panel"].items()
                    )
                )
            if s["trials"] > s["successes"]:
                lines.append(
                    f"  {'':<8} not successful: {s['refused']} refused before moving, "
                    f"{s['failed_after_moving']} failed after moving"
                )
            if s["failure_reasons"]:
                lines.append(f"  {'':<8} failures: " + "; ".join(f"{n} x {k}" for k, n in s["failure_reasons"].items()))
        seen = methods.get("cvfd", {}).get("observed")
        if seen:
            c = seen["confusion"]
            lines.append(
                f"  cvfd observed vs judge: {c['judge_ok_seen_ok']} ok/ok, {c['judge_failed_seen_failed']} "
                f"failed/failed, {seen['silent_failures']} silent failure(s) (judge failed, cvfd saw ok; "
                f"95% CI of their rate [{100 * seen['silent_rate_ci95'][0]:.1f}, "
                f"{100 * seen['silent_rate_ci95'][1]:.1f}]%), {seen['false_alarms']} false alarm(s) "
                f"({100 * seen['false_alarm_rate']:.1f}% [{100 * seen['false_alarm_ci95'][0]:.1f}, "
                f"{100 * seen['false_alarm_ci95'][1]:.1f}]%)"
            )
            lines.append(
                "  cvfd verdicts: "
                + ", ".join(f"{n} {v}" for v, n in seen["verdicts"].items())
                + (
                    f"; {seen['recovered']} recovery motion(s), {seen['recovered_then_succeeded']} then "
                    f"succeeded (judge), {seen['recovered_then_seen_ok']} seen ok"
                    if seen["recovered"]
                    else ""
                )
            )
        first = next(iter(methods.values()))
        lines.append(
            f"  slot pose error (perception) p50 / p95: {_fmt(first['slot_error_m'], 1e3, 'mm')}, "
            f"{_fmt(first['slot_error_rad'], 180 / math.pi, 'deg')}"
        )
    return "\n".join(lines)


def write_json(path: Path, config: dict, summary: dict, results: list[Trial], demonstrations: list[dict]) -> Path:
    doc = {
        "config": config,
        "summary": summary,
        "demonstrations": demonstrations,
        "trials": [r.to_json() for r in results],
    }
    path = Path(path)
    path.write_text(json.dumps(doc, indent=2, default=str))
    return path


def plot(summary: dict, results: list[Trial], folder: Path) -> list[Path]:
    """``success_by_tube_spec.png`` (per task and method) and ``errors.png`` (slot-pose
    and axis-deviation histograms)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    tasks = list(summary)
    fig, axes = plt.subplots(1, len(tasks), figsize=(6 * len(tasks), 4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        methods = summary[task]
        specs = sorted({k for s in methods.values() for k in s["by_tube_spec"]})
        width = 0.8 / max(len(methods), 1)
        for i, (method, s) in enumerate(methods.items()):
            rates = [
                s["by_tube_spec"].get(k, {}).get("successes", 0) / max(s["by_tube_spec"].get(k, {}).get("trials", 0), 1)
                for k in specs
            ]
            ax.bar(np.arange(len(specs)) + i * width, rates, width, label=method)
        ax.set_xticks(np.arange(len(specs)) + 0.4 - width / 2, specs, rotation=15)
        ax.set_ylim(0, 1.05)
        ax.set_title(f"{task}: success by tube spec")
        ax.legend(fontsize=8)
    fig.tight_layout()
    out.append(folder / "success_by_tube_spec.png")
    fig.savefig(out[-1], dpi=100)
    plt.close(fig)

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    errs = [r.slot_error_m * 1e3 for r in results if r.method == "cvfd" and r.slot_error_m is not None]
    a1.hist(errs, bins=20)
    a1.set_title("slot pose error (perception), mm")
    for method in sorted({r.method for r in results}):
        dev = [r.axis_deviation_m * 1e3 for r in results if r.method == method and r.axis_deviation_m is not None]
        if dev:
            a2.hist(dev, bins=20, alpha=0.5, label=method)
    a2.set_title("largest TCP distance from the slot axis near the mouth, mm")
    a2.legend(fontsize=8)
    fig.tight_layout()
    out.append(folder / "errors.png")
    fig.savefig(out[-1], dpi=100)
    plt.close(fig)
    return out


def plot_examples(examples: dict, dq_max: np.ndarray, folder: Path) -> list[Path]:
    """``example_<task>.png``: joint angles and velocities of one successful cvfd motion
    per task (``examples``: task -> MotionPlan)."""
    from cvfd.bench.plots import plot_trajectory

    out = []
    for task, motion in examples.items():
        times, q, dq, _ = motion.trajectory.sample_uniform()
        out.append(
            plot_trajectory(
                times,
                q,
                dq,
                dq_max,
                Path(folder) / f"example_{task}.png",
                title=f"cvfd, {task}: one trial's trajectory",
            )
        )
    return out


def render_ablation(name: str, rows: list[tuple[str, dict]]) -> str:
    """A table of cvfd's rates (and slot-pose errors) for each setting of one factor."""
    lines = [
        f"\nablation: {name}",
        f"  {name:<14} {'task':<11} {'success':>9} {'rate [95% CI]':>22} {'slot error p50/p95':>20}  failures",
    ]
    for setting, summary in rows:
        for task, methods in summary.items():
            s = methods.get("cvfd")
            if s is None:
                continue
            lo, hi = s["ci95"]
            failures = ", ".join(f"{n} {reason}" for reason, n in s["failure_reasons"].items()) or "-"
            lines.append(
                f"  {setting:<14} {task:<11} {s['successes']:>4}/{s['trials']:<4} "
                f"{100 * s['rate']:6.1f}% [{100 * lo:5.1f}, {100 * hi:5.1f}]  "
                f"{_fmt(s['slot_error_m'], 1e3, 'mm'):>20}  {failures}"
            )
    return "\n".join(lines)
