"""Pictures for people: demonstrations, segments, regions of interest, trajectories.

matplotlib with the non-interactive Agg backend (no screen needed); imported only by
the commands that draw.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cvfd.skill.demonstration import Demonstration
from cvfd.skill.skill import Skill, TaskPlan


#: Resolution of the written PNGs.
DPI = 110


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, out: str | Path) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=DPI)
    plt.close(fig)
    return out


def _sphere(ax, centre: np.ndarray, radius: float, colour) -> None:
    u, v = np.mgrid[0 : 2 * np.pi : 24j, 0 : np.pi : 12j]
    ax.plot_wireframe(
        centre[0] + radius * np.cos(u) * np.sin(v),
        centre[1] + radius * np.sin(u) * np.sin(v),
        centre[2] + radius * np.cos(v),
        color=colour,
        linewidth=0.3,
        alpha=0.35,
    )


def _equal_axes(ax, points: np.ndarray) -> None:
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre, half = (lo + hi) / 2, max((hi - lo).max() / 2, 0.05)
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
        setter(c - half, c + half)


def plot_demonstration(
    demo: Demonstration, skill: Skill, out: str | Path, plan: TaskPlan | None = None, title: str = ""
) -> Path:
    """3-D picture of the demonstrated TCP path coloured by screw segment, the key poses,
    the task objects with their regions of interest, and optionally a transferred plan."""
    plt = _pyplot()
    P = demo.positions()
    seg = skill.segmentation
    fig = plt.figure(figsize=(9, 7))
    ax = fig.add_subplot(111, projection="3d")
    colours = plt.cm.tab10(np.arange(seg.n_segments) % 10)
    for k, (i, j) in enumerate(zip(seg.indices[:-1], seg.indices[1:])):
        ax.plot(
            *P[i : j + 1].T, color=colours[k], linewidth=1.6, label=f"segment {k}" if seg.n_segments <= 12 else None
        )
    K = np.array([T.translation for T in seg.poses])
    ax.scatter(*K.T, color="black", s=18, depthshade=False, label="key poses")
    for e in skill.events:
        p = demo.T_base_tcp[e.index].translation
        ax.scatter(*p, marker="^" if e.action.value == "grasp" else "v", s=80, color="red", depthshade=False)
        ax.text(*p, f" {e.action.value}", fontsize=8, color="red")
    points = [P]
    for n, phase in enumerate(skill.phases):
        c = demo.task.objects[phase.object_name].translation
        ax.scatter(*c, marker="s", s=60, color=plt.cm.Set1(n), depthshade=False)
        ax.text(*c, f"  {phase.object_name}", fontsize=9)
        _sphere(ax, c, phase.radius_m, plt.cm.Set1(n))
    if plan is not None:
        W = np.array([w.T_base_tcp.translation for w in plan.waypoints])
        ax.plot(*W.T, "o--", color="grey", markersize=4, linewidth=1, label="transferred plan")
        points.append(W)
    _equal_axes(ax, np.vstack(points))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(title or f"{demo.kind.value} demonstration: {seg.n_segments} constant-screw segments")
    ax.legend(loc="upper left", fontsize=7)
    return _save(plt, fig, out)


def plot_trajectory(
    times: np.ndarray, q: np.ndarray, dq: np.ndarray, dq_max: np.ndarray, out: str | Path, title: str = ""
) -> Path:
    """Joint angles and velocities (as a fraction of their limits) over time."""
    plt = _pyplot()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for j in range(q.shape[1]):
        a1.plot(times, q[:, j], label=f"q{j + 1}")
        a2.plot(times, dq[:, j] / dq_max[j], label=f"q{j + 1}")
    a1.set_ylabel("joint angle [rad]")
    a2.set_ylabel("velocity / limit")
    a2.set_xlabel("time [s]")
    a2.axhline(1.0, color="k", linewidth=0.5)
    a2.axhline(-1.0, color="k", linewidth=0.5)
    a1.legend(ncol=7, fontsize=7)
    a1.set_title(title)
    return _save(plt, fig, out)
