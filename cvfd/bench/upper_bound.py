"""The upper bound: cvfd's planner fed the TRUE slot and pod poses (no perception).

Only the tests and this benchmark use it: it reads ground truth, which the real
pipeline never does. Everything else is the production path: the demonstration is
taught through the HAL's guiding mode, the skill learnt from it, each transplant
planned as the daemon plans it (ScLERP-RMRC + ruckig; the cell's collision model, the
check against the panel, the turns about the slot axis and the grasp tilts of
:class:`~cvfd.daemon.settings.CellConfig`), executed on the simulated Panda and Franka
Hand, and judged. ``python -m cvfd.bench.upper_bound`` transplants every slot of the default
panel and reports the wall-clock time.
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from dataclasses import dataclass, field


from cvfd.daemon.settings import CellConfig
from cvfd.errors import PlanningError, RobotFault
from cvfd.cell.panel import SlotId
from cvfd.planning.execute import execute_motion
from cvfd.planning.moves import move_to_ready
from cvfd.planning.planner import plan_task
from cvfd.planning.robot_model import Q_READY
from cvfd.planning.timescale import TimeScalingConfig
from cvfd.skill.skill import learn_skill
from sim_backend.judge import judge_transplant
from sim_backend.session import SimSession


@dataclass
class PanelRun:
    taught_slot: SlotId
    verdicts: dict[SlotId, str] = field(default_factory=dict)  # slot -> "success" or reason
    unreachable: dict[SlotId, str] = field(default_factory=dict)
    operator_resets: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    simulated_s: float = 0.0

    @property
    def successes(self) -> int:
        return sum(v == "success" for v in self.verdicts.values())


def go_ready(session: SimSession, speed: TimeScalingConfig) -> None:
    """Back out of the panel and return to the ready pose (cvfd's own move, through the HAL)."""
    try:
        move_to_ready(session.robot, session.model, speed)
    except RobotFault as e:
        raise RuntimeError(f"could not return to the ready pose: {e}") from e


def transplant_panel(
    seed: int = 0,
    taught_slot: SlotId = (1, 2),
    slots: list[SlotId] | None = None,
    speed: TimeScalingConfig = TimeScalingConfig(speed_factor=0.5),
    cell: CellConfig = CellConfig(),
    verbose: bool = False,
) -> PanelRun:
    t0 = time.perf_counter()
    session = SimSession.build(seed=seed)
    spec = session.workcell.spec
    cell_model = cell.cell_model(session.model, spec)
    run = PanelRun(taught_slot)
    demo = session.teach_transplant(0, taught_slot)
    session.workcell.plant(taught_slot, 0.0, pod_name=session.pod_name(0))
    skill = learn_skill(demo)
    targets = [s for s in (slots or session.workcell.slot_ids()) if s != taught_slot]
    for k, sid in enumerate(targets, start=1):
        try:
            go_ready(session, speed)
        except (RuntimeError, PlanningError) as e:
            # An operator would free the arm; the run goes on from the ready pose.
            run.operator_resets.append(f"before {sid}: {e}")
            session.robot.recover()
            session.robot.teleport(Q_READY)
        pod = session.pod_name(k)
        T_slot = session.workcell.slot_pose(sid)
        try:
            motion = plan_task(
                session.model,
                session.robot.state().q,
                skill,
                {"pod": session.pod_pose(k), "slot": T_slot},
                time_scaling=speed,
                cell=cell_model,
                panel=cell.panel_model(session.model, spec, sid, T_slot),
                turns_rad=cell.slot_turns_rad,
                tilts_rad=cell.grasp_tilts_rad,
            )
        except PlanningError as e:
            run.unreachable[sid] = str(e)
            continue
        n0 = len(session.robot.executions)
        report = execute_motion(motion, session.robot, session.gripper)
        verdict = judge_transplant(session.physics, sid, pod, session.robot.executions[n0:])
        run.verdicts[sid] = verdict.reason
        if verbose:
            print(f"  slot {sid}: {verdict.reason}" + ("" if report.completed else f" ({report.fault})"))
        if not report.completed:
            # What an operator does after a failed task: clear the reflex, open the hand.
            session.robot.recover()
            session.gripper.move(session.gripper.max_width_m)
        if verdict.success:
            session.workcell.plant(sid, 0.0, pod_name=pod)
    run.wall_s = time.perf_counter() - t0
    run.simulated_s = session.clock.now_s
    return run


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    run = transplant_panel(seed=args.seed, verbose=True)
    n = len(run.verdicts) + len(run.unreachable)
    print(f"upper bound (true slot poses), default panel, taught on slot {run.taught_slot}:")
    print(
        f"  {run.successes}/{len(run.verdicts)} executed transplants succeeded; "
        f"{len(run.unreachable)} of {n} slots unreachable"
    )
    for reason, count in Counter(v for v in run.verdicts.values() if v != "success").items():
        print(f"  failed: {count} x {reason}")
    for why in run.operator_resets:
        print(f"  operator reset: {why}")
    for sid, why in run.unreachable.items():
        print(f"  unreachable {sid}: {why}")
    print(f"  wall clock {run.wall_s:.1f} s for {run.simulated_s:.1f} s of simulated time")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
