"""The paper's experiment at scale: demonstrations, trials on other slots, every method.

For each task (transplant, harvest) and panel: ``demos`` demonstrations by the simulated
farmer, each on a random slot of one tube (``demo_tube``; ``None``: any slot of the
panel the farmer can guide the arm to); each demonstration is tried on
``trials`` random slots of the whole panel (every tube spec, the demonstrated one
included), each trial a fresh panel arrival (conveyor stopping error, manufacturing
scatter, D415 noise; for harvesting, fully grown plants in every slot). The pipeline
runs as in production: the slot is seen in one RGB-D image from its view pose
(perception), the method plans from the ready pose, the simulated Panda and hand
execute, and the simulator's judge gives the verdict. Every method runs on the same
trial (the same seed: the same panel, the same image, the same slot estimate; each in a
fresh copy of the world; the pod in the tray cell the farmer took his from). The
demonstration's own task instance is what cvfd perceived
when the farmer taught (as in the paper), not the truth.

cvfd's trials end as the daemon's tasks do: the wrist camera looks at the slot again
and the hand's widths are read (:mod:`cvfd.daemon.outcome`); a pod seen on the rim gets
the daemon's one recovery motion and a second look. The trial keeps cvfd's observed
verdict beside the judge's, for the confusion matrix of observed against true outcomes.
What goes wrong in a real cell may be injected per trial, after the demonstrations
were taught (``mount_error_m``, ``mount_error_deg``: the camera knocked off its
calibration by a random direction and an amount up to these; ``pod_drop_probability``).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace
from typing import Callable

import numpy as np
import pinocchio as pin

from cvfd.daemon.settings import CellConfig
from cvfd.daemon.outcome import TaskOutcome, harvest_outcome, transplant_outcome
from cvfd.errors import ConfigError, CvfdError, PlanningError
from cvfd.hal.sim_conditions import SimConditions
from cvfd.daemon.task_planning import TaughtSkill, plan_with_demonstrations
from cvfd.bench.baselines import PlanningOptions, Replay, execute_replay, plan_cvfd, planners
from cvfd.cell.panel import DEFAULT_PANEL_PATH, PanelSpec, SlotId, load_panel_spec
from cvfd.perception.look import capture_view, look_at_slot
from cvfd.perception.slot_contents import ContentsConfig, look_into_slot
from cvfd.perception.prior import ViewConfig, slot_prior
from cvfd.perception.segmenters import build_segmenter
from cvfd.planning.execute import GripperSettings, execute_motion
from cvfd.planning.moves import move_to_ready
from cvfd.planning.recovery import plan_recovery
from cvfd.planning.robot_model import PandaModel
from cvfd.planning.timescale import TimeScalingConfig
from cvfd.skill.demonstration import TaskInstance
from cvfd.skill.skill import SkillConfig, learn_skill

TASKS = ("transplant", "harvest")
METHODS = ("cvfd", "replay", "rigid", "dmp")
#: The sapling-tray cell of every trial's pod: the demonstration's (each trial is a fresh, full tray).
TRIAL_POD_CELL = 0
#: How much of a planner's refusal a trial keeps (characters): all of cvfd's summary of
#: its turns and tilts.
REASON_CHARS = 2000
#: The axis deviation counts TCP samples this close to the slot axis (m): at the mouth,
#: not passing by on the way elsewhere.
NEAR_AXIS_M = 0.05
#: ... and from this far before the mouth along the axis (m): the TCP holds the pod
#: above its top, so it stays outside the mouth while the pod goes in.
APPROACH_M = 0.06


@dataclass(frozen=True)
class BenchConfig:
    """The experiment (see the module doc). ``noise_scale`` multiplies the D415 noise
    model (0: exact images); ``growth`` the plants' growth range at harvest (0..1);
    ``finger_extra_m``: the simulated fingertips' extra (length, thickness) against the
    Franka Hand's (m; negative: smaller), for demonstrations and trials alike.
    ``panels``: spec files, or ``random:N`` for N panels drawn from
    :class:`~cvfd.bench.panel_family.PanelFamily` with the bench's seed.
    ``demo_set``: the ``demos`` demonstrations of a task and panel are all active
    together, and each trial is planned with the one taught nearest to its slot first
    (:func:`cvfd.daemon.task_planning.plan_with_demonstrations`); otherwise each is
    tried alone on its own trials."""

    panels: tuple[str, ...] = ()
    demos: int = 2
    trials: int = 4
    seed: int = 0
    tasks: tuple[str, ...] = TASKS
    methods: tuple[str, ...] = METHODS
    demo_tube: int | None = 1
    noise_scale: float = 1.0
    growth: tuple[float, float] = (0.8, 1.0)
    finger_extra_m: tuple[float, float] = (0.0, 0.0)
    mount_error_m: float = 0.0
    mount_error_deg: float = 0.0
    pod_drop_probability: float = 0.0
    demo_set: bool = False

    def __post_init__(self) -> None:
        if self.demos < 1 or self.trials < 1:
            raise ConfigError(f"bench: need at least 1 demonstration and 1 trial, got {self.demos}, {self.trials}")
        unknown = [t for t in self.tasks if t not in TASKS] + [m for m in self.methods if m not in METHODS]
        if unknown:
            raise ConfigError(
                f"bench: unknown task(s) or method(s) {unknown}; tasks {list(TASKS)}, methods {list(METHODS)}"
            )
        if self.demo_set and tuple(self.methods) != ("cvfd",):
            raise ConfigError(f"bench: a demonstration set is cvfd's alone (--methods cvfd), got {list(self.methods)}")
        if not 0.0 <= self.noise_scale <= 10.0:
            raise ConfigError(f"bench: noise scale must be 0..10, got {self.noise_scale}")
        SimConditions(
            camera_mount_error_m=(self.mount_error_m, 0.0, 0.0),  # checks the bounds
            camera_mount_error_deg=(self.mount_error_deg, 0.0, 0.0),
            pod_drop_probability=self.pod_drop_probability,
        )
        try:
            self.fingers
        except ValueError as e:
            raise ConfigError(f"bench: {e}") from e

    @property
    def fingers(self):
        from sim_backend.hand import FingerGeometry

        return FingerGeometry(*self.finger_extra_m)


@dataclass
class Trial:
    """One method on one trial, and what happened."""

    task: str
    method: str
    demo: int
    trial: int
    panel: str
    slot: SlotId
    tube_spec: str
    demo_tube_spec: str
    success: bool
    reason: str
    slot_error_m: float | None = None
    slot_error_rad: float | None = None
    planning_s: float | None = None
    motion_s: float | None = None
    axis_deviation_m: float | None = None
    optimal_ratio: float | None = None
    #: The motion's duration over the time-optimal one on its whole path, stops only where
    #: the task stops (:func:`cvfd.bench.optimal.whole_path_optimal_duration`).
    whole_path_ratio: float | None = None
    #: cvfd only: the verdict it observed (None: the motion did not end), whether that is
    #: a success, and whether a recovery motion ran.
    observed: str | None = None
    observed_success: bool | None = None
    recovered: bool = False

    def to_json(self) -> dict:
        d = asdict(self)
        d["slot"] = list(self.slot)
        return d


#: ``BenchConfig.panels`` entry for random panels: ``random:N``.
RANDOM_PANELS = "random:"


def _with_demonstrations(taught: list[TaughtSkill]):
    """cvfd's planner over a set of demonstrations: the one taught nearest to the
    trial's slot first, then the others (the daemon's choice)."""

    def planner(demo, skill, task, model, q_start, options):
        def plan_one(t: TaughtSkill):
            return plan_cvfd(demo, t.skill, task, model, q_start, options)

        return plan_with_demonstrations(taught, task.objects["slot"], plan_one)[1]

    return planner


def bench_panels(entries: tuple[str, ...], seed: int) -> list[PanelSpec]:
    """The panels of a bench: each entry a spec file or ``random:N`` (N panels of the
    default :class:`~cvfd.bench.panel_family.PanelFamily`, drawn with ``seed``);
    the default panel when there is none."""
    from cvfd.bench.panel_family import random_panels

    specs: list[PanelSpec] = []
    for entry in entries or (str(DEFAULT_PANEL_PATH),):
        if entry.startswith(RANDOM_PANELS):
            count = entry[len(RANDOM_PANELS) :]
            if not count.isdigit() or int(count) < 1:
                raise ConfigError(f"bench: {entry!r}: expected random:N with N a whole number >= 1")
            specs += random_panels(int(count), seed)
        else:
            specs.append(load_panel_spec(entry))
    return specs


def tube_label(spec: PanelSpec, tube_index: int) -> str:
    t = spec.tubes[tube_index]
    return f"{t.slot_diameter_m * 1e3:.0f} mm / {np.degrees(t.slot_angle_rad):.0f} deg"


def _session(
    spec: PanelSpec,
    seed: int,
    config: BenchConfig,
    noise_scale: float | None = None,
    conditions: SimConditions = SimConditions(),
):
    """A fresh simulated cell for ``config``'s experiment (its noise unless ``noise_scale``)."""
    from sim_backend.camera import SimCameraConfig
    from sim_backend.session import SimSession

    k = config.noise_scale if noise_scale is None else noise_scale
    return SimSession.build(
        spec,
        seed=seed,
        camera_config=SimCameraConfig().with_noise_scale(k),
        fingers=config.fingers,
        conditions=conditions,
    )


def _random_direction(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def trial_conditions(config: BenchConfig, seed: int) -> SimConditions:
    """What goes wrong in one trial's cell (after teaching): the camera's mount off by a
    random direction and an amount uniform up to the bounds, pods that may drop."""
    rng = np.random.default_rng([seed, 15])
    m = _random_direction(rng) * rng.uniform(0.0, config.mount_error_m)
    r = _random_direction(rng) * rng.uniform(0.0, config.mount_error_deg)
    return SimConditions(
        camera_mount_error_m=tuple(float(v) for v in m),
        camera_mount_error_deg=tuple(float(v) for v in r),
        pod_drop_probability=config.pod_drop_probability,
    )


def planted_at_harvest(spec: PanelSpec, sid: SlotId) -> list[SlotId]:
    """The slots holding a plant when a harvest job comes to slot ``sid``: it harvests
    bottom-up, so every slot lower than this one is empty, this one and those above it
    hold grown plants (what the daemon's store records then, and the simulated panel)."""
    z = spec.nominal_slot_pose(sid).translation[2]
    return [other for other in spec.slot_ids() if spec.nominal_slot_pose(other).translation[2] >= z - 1e-9]


def _grow_for_harvest(session, spec: PanelSpec, sid: SlotId, growth: float) -> None:
    """The simulated panel as :func:`planted_at_harvest` says."""
    for other in planted_at_harvest(spec, sid):
        session.workcell.plant(other, growth)


def axis_deviation_m(model: PandaModel, records, T_base_slot: pin.SE3, depth_m: float) -> float | None:
    """Largest distance (m) of the TCP from the true slot axis while the TCP is between
    :data:`APPROACH_M` before the mouth and ``depth_m`` inside it along the axis, and within :data:`NEAR_AXIS_M` of the axis, over the executed commands; None if it
    never got there."""
    worst = None
    for rec in records:
        for q in rec.q[::5]:
            p = T_base_slot.actInv(model.fk(q).translation)
            if -APPROACH_M <= p[2] <= depth_m and np.hypot(p[0], p[1]) <= NEAR_AXIS_M:
                d = float(np.hypot(p[0], p[1]))
                worst = d if worst is None else max(worst, d)
    return worst


class Experiment:
    """Runs :class:`BenchConfig`; ``progress(done, total, trial)`` after each method run."""

    def __init__(
        self,
        config: BenchConfig,
        time_scaling: TimeScalingConfig | None = None,
        skill_config: SkillConfig = SkillConfig(),
        cell: CellConfig = CellConfig(),
        gripper: GripperSettings = GripperSettings(),
        perception=None,
        progress: Callable[[int, int, Trial], None] | None = None,
        observe: ContentsConfig = ContentsConfig(),
        push_retries: int = 1,
    ):
        self.config = config
        self.time_scaling = time_scaling or TimeScalingConfig()
        self.skill_config = skill_config
        self.cell = cell
        self.gripper = gripper
        self.observe = observe
        self.push_retries = push_retries
        self.segmenter = build_segmenter(perception) if perception is not None else build_segmenter()
        self.progress = progress
        self.model = PandaModel()
        self.planners = {k: v for k, v in planners().items() if k in config.methods}
        missing = [m for m in config.methods if m not in self.planners]
        if missing:
            raise ConfigError(
                f"bench: method(s) {missing} are not available here (the DMP baseline needs the "
                "movement-primitives package)"
            )
        self.specs = bench_panels(config.panels, config.seed)
        self._cells: dict[PanelSpec, object] = {}
        self.results: list[Trial] = []
        self.demonstrations: list[dict] = []
        #: Task -> cvfd's first successful motion plan (the example trajectory picture).
        self.examples: dict[str, object] = {}

    def _cell_model(self, spec: PanelSpec):
        """The cell model of ``spec``'s panel at its nominal pose, built once per panel."""
        if spec not in self._cells:
            self._cells[spec] = self.cell.cell_model(self.model, spec)
        return self._cells[spec]

    @property
    def total(self) -> int:
        c = self.config
        return len(c.tasks) * len(self.specs) * c.demos * c.trials * len(self.planners)

    def run(self) -> list[Trial]:
        cfg = self.config
        for t, task in enumerate(cfg.tasks):
            for p, spec in enumerate(self.specs):
                seeds = [cfg.seed * 100_000 + t * 10_000 + p * 1_000 + d * 100 for d in range(cfg.demos)]
                if not cfg.demo_set:
                    for d, seed in enumerate(seeds):
                        self._demo(task, spec, d, seed)
                    continue
                # The farmer's demonstrations of the panel, all active: every trial is
                # planned with the one taught nearest to its slot first, as in the daemon.
                taught = [self._teach(task, spec, d, seed) for d, seed in enumerate(seeds)]
                chosen = [
                    TaughtSkill(d, skill, demo.task.objects.get("slot")) for d, (demo, skill, _, _) in enumerate(taught)
                ]
                planner = _with_demonstrations(chosen)
                for d, (seed, (demo, skill, slot, rng)) in enumerate(zip(seeds, taught)):
                    for m in range(cfg.trials):
                        self._trial(task, spec, d, m, demo, skill, slot, seed + 1 + m, rng, {"cvfd": planner})
        return self.results

    # ----------------------------------------------------------------------------------
    def _look(self, session, spec: PanelSpec, sid: SlotId):
        """Look at the slot; returns (look, whether the arm is back at the ready pose)."""
        look = look_at_slot(
            session.robot,
            session.camera,
            self.model,
            slot_prior(spec, sid),
            self.segmenter,
            ViewConfig(),
            time_scaling=self.time_scaling,
            cell=self._cell_model(spec),
        )
        try:
            move_to_ready(session.robot, self.model, self.time_scaling)
        except CvfdError:
            return look, False
        return look, True

    def _demo(self, task: str, spec: PanelSpec, d: int, seed: int) -> None:
        demo, skill, taught, rng = self._teach(task, spec, d, seed)
        for m in range(self.config.trials):
            self._trial(task, spec, d, m, demo, skill, taught, seed + 1 + m, rng)

    def _teach(self, task: str, spec: PanelSpec, d: int, seed: int):
        """Demonstration ``d`` of ``task`` on ``spec``: (the demonstration, its skill, the
        slot taught on, the random generator the trials continue with)."""
        cfg = self.config
        rng = np.random.default_rng(seed)
        demo_tube = None if cfg.demo_tube is None else min(cfg.demo_tube, len(spec.tubes) - 1)
        candidates = [s for s in spec.slot_ids() if demo_tube is None or s[0] == demo_tube]
        why = []
        for k in rng.permutation(len(candidates)):
            taught = candidates[int(k)]
            session = _session(spec, seed + 50 + int(k), cfg)
            look, at_ready = self._look(session, spec, taught)
            if look.estimate is None or not at_ready:
                why.append(f"{taught}: {'not seen' if look.estimate is None else 'no way back to ready'}")
                continue
            T_slot = look.estimate.T_base_slot
            try:
                if task == "transplant":
                    demo = session.teach_transplant(0, taught)
                    objects = {"pod": self.cell.T_base_pod(0), "slot": T_slot}
                else:
                    _grow_for_harvest(session, spec, taught, float(rng.uniform(*cfg.growth)))
                    demo = session.teach_harvest(taught)
                    objects = {"slot": T_slot, "tray": self.cell.T_base_collection_tray}
            except (RuntimeError, PlanningError) as e:  # the farmer could not guide the arm there
                why.append(f"{taught}: {e}")
                continue
            break
        else:
            where = "of the panel" if demo_tube is None else f"of tube {demo_tube}"
            raise CvfdError(f"bench: no slot {where} {spec.name!r} could be taught (seed {seed}): {'; '.join(why)}")
        demo = replace(demo, task=TaskInstance(objects))
        skill = learn_skill(demo, self.skill_config)
        self.demonstrations.append(
            {
                "task": task,
                "demo": d,
                "panel": spec.name,
                "slot": list(taught),
                "tube_spec": tube_label(spec, taught[0]),
                "duration_s": float(demo.duration),
                "segments": skill.segmentation.n_segments,
            }
        )
        return demo, skill, taught, rng

    def _trial(self, task, spec, d, m, demo, skill, taught, seed, rng, planners=None) -> None:
        sid = spec.slot_ids()[int(rng.integers(len(spec.slot_ids())))]
        growth = float(rng.uniform(*self.config.growth))
        conditions = trial_conditions(self.config, seed)
        first = _session(spec, seed, self.config, conditions=conditions)
        look, at_ready = self._look(first, spec, sid)
        if not at_ready:  # the next method's fresh copy of the same world starts at ready
            first = None
        truth = (
            _session(spec, seed, self.config, 0.0).workcell.slot_pose(sid)
            if first is None
            else first.workcell.slot_pose(sid)
        )
        err_m = err_rad = None
        if look.estimate is not None:
            E = look.estimate.T_base_slot.inverse() * truth
            err_m, err_rad = float(np.linalg.norm(E.translation)), float(np.linalg.norm(pin.log3(E.rotation)))
        cell_model = self._cell_model(spec)
        stems = self.cell.stems(task, planted_at_harvest(spec, sid) if task == "harvest" else ())
        panel = self.cell.panel_model(
            self.model, spec, sid, look.estimate.T_base_slot if look.estimate is not None else None, stems
        )
        options = PlanningOptions(
            time_scaling=self.time_scaling,
            cell=cell_model,
            panel=panel,
            tray=self.cell.tray_model(self.model, TRIAL_POD_CELL) if task == "transplant" else None,
            collection=self.cell.collection_tray_model(self.model) if task == "harvest" else None,
            pod_size_m=self.cell.pod_size_m,
            slot_turns_rad=self.cell.slot_turns_rad,
            grasp_tilts_rad=self.cell.grasp_tilts_rad,
            other_ways_in=self.cell.ways_in,
            collar_length_m=spec.tube_of(sid).collar_length_m,
            max_off_axis_in_collar_m=self.cell.max_off_axis_in_collar_m,
        )
        for k, (method, planner) in enumerate((planners or self.planners).items()):
            session = (
                first if (k == 0 and first is not None) else _session(spec, seed, self.config, conditions=conditions)
            )
            result = Trial(
                task,
                method,
                d,
                m,
                spec.name,
                sid,
                tube_label(spec, sid[0]),
                tube_label(spec, taught[0]),
                False,
                "",
                err_m,
                err_rad,
            )
            self._run_method(result, session, spec, sid, demo, skill, planner, options, look, growth)
            self.results.append(result)
            if self.progress is not None:
                self.progress(len(self.results), self.total, result)

    def _run_method(self, r: Trial, session, spec, sid, demo, skill, planner, options, look, growth) -> None:
        from sim_backend.judge import judge_harvest, judge_transplant

        if r.method == "cvfd":
            r.observed, r.observed_success = "not attempted", False  # until the motion runs
        if look.estimate is None and r.method != "replay":
            r.reason = f"slot not seen: {look.refusals[-1] if look.refusals else 'no view'}"
            return
        T_slot = look.estimate.T_base_slot if look.estimate is not None else spec.nominal_slot_pose(sid)
        if r.task == "harvest":
            _grow_for_harvest(session, spec, sid, growth)
            task = TaskInstance({"slot": T_slot, "tray": self.cell.T_base_collection_tray})
        else:
            # The pod where the farmer took his: the trial differs from the demonstration in the slot.
            task = TaskInstance({"pod": self.cell.T_base_pod(TRIAL_POD_CELL), "slot": T_slot})
        q0 = session.robot.state().q
        t0 = time.perf_counter()
        try:
            motion = planner(demo, skill, task, self.model, q0, options)
        except (PlanningError, CvfdError) as e:
            r.reason = f"not planned: {str(e)[:REASON_CHARS]}"
            return
        r.planning_s = time.perf_counter() - t0
        n0 = len(session.robot.executions)
        if isinstance(motion, Replay):
            report = execute_replay(motion, session.robot, session.gripper, self.gripper)
        else:
            report = execute_motion(motion, session.robot, session.gripper, self.gripper)
        if r.method == "cvfd":
            r.observed = "motion did not end"
            if report.completed:
                outcome = self._observe_and_recover(r, session, spec, sid, T_slot, look, motion, report, options)
                r.observed, r.observed_success = outcome.verdict.value, outcome.success
        records = session.robot.executions[n0:]
        r.motion_s = float(report.executed_s)
        if r.task == "transplant":
            verdict = judge_transplant(session.physics, sid, session.pod_name(TRIAL_POD_CELL), records)
        else:
            verdict = judge_harvest(session.physics, sid, records)
        r.success, r.reason = verdict.success, verdict.reason
        if report.fault is not None and not verdict.success:
            r.reason += f" [{type(report.fault).__name__}: {str(report.fault)[:120]}]"
        if r.task == "harvest":  # the stem's root, while it is still in the collar (the judge measures it)
            r.axis_deviation_m = verdict.details.get("pull_deviation_m")
        else:  # the TCP (on the held pod's axis) as it enters the collar
            r.axis_deviation_m = axis_deviation_m(
                self.model, records, session.workcell.slot_pose(sid), spec.tube_of(sid).collar_length_m
            )
        if r.method == "cvfd" and r.success:
            self.examples.setdefault(r.task, motion)
        if r.method == "cvfd":
            try:
                from cvfd.bench.optimal import optimality_ratio, whole_path_optimal_duration

                f = self.time_scaling.speed_factor
                r.optimal_ratio = float(optimality_ratio(motion.trajectory, self.model.limits, f))
                whole = whole_path_optimal_duration(motion.trajectory, self.model.limits, f)
                r.whole_path_ratio = float(motion.trajectory.duration / whole)
            except ImportError:
                pass
            except CvfdError as e:
                r.optimal_ratio = None
                r.reason += f" (no time-optimal bound: {e})"

    # ----------------------------------------------------------------------------------
    def _look_after(self, session, spec: PanelSpec, sid: SlotId, T_slot: pin.SE3, look, cell):
        """The daemon's look at the outcome: from the view the estimate came from."""
        view, prior = look.view or ViewConfig(), slot_prior(spec, sid)

        def capture():
            return capture_view(
                session.robot, session.camera, self.model, prior, view, time_scaling=self.time_scaling, cell=cell
            )

        try:
            capture_after = capture()
        except CvfdError:
            try:  # as the daemon does: from the ready pose, the usual way
                move_to_ready(session.robot, self.model, self.time_scaling, cell=cell)
                capture_after = capture()
            except CvfdError as e:
                return None, str(e)
        collar = spec.tube_of(sid).collar_outer_diameter_m / 2
        return look_into_slot(
            capture_after.frame,
            capture_after.T_base_cam,
            T_slot,
            self.cell.pod_seated_depth_m,
            collar,
            self.cell.pod_size_m,
            self.observe,
        ), None

    def _observe_and_recover(self, r: Trial, session, spec, sid, T_slot, look, motion, report, options) -> TaskOutcome:
        judge = transplant_outcome if r.task == "transplant" else harvest_outcome
        tolerance = self.gripper.epsilon_inner_m
        seen, error = self._look_after(session, spec, sid, T_slot, look, options.cell)
        felt = list(report.contacts_felt)  # as the daemon: a contact in any of the task's motions counts
        outcome = judge(report, seen, tolerance, error)
        for _ in range(self.push_retries):
            if not (outcome.recoverable and r.task == "transplant"):
                break
            top = seen.depth_m.get("standing") or seen.depth_m["front"]
            try:
                push = plan_recovery(
                    self.model,
                    session.robot.state().q,
                    motion,
                    report,
                    T_slot,
                    self.cell.T_base_pod(TRIAL_POD_CELL),
                    top,
                    seen.pod_offset_m,
                    time_scaling=self.time_scaling,
                    cell=options.cell,
                    panel_at=lambda T: self.cell.panel_model(self.model, spec, sid, T),
                )
            except CvfdError:
                break
            r.recovered = True
            report = execute_motion(push, session.robot, session.gripper, self.gripper)
            if not report.completed:
                return TaskOutcome(outcome.verdict, f"recovery motion stopped: {report.fault}")
            seen, error = self._look_after(session, spec, sid, T_slot, look, options.cell)
            felt += report.contacts_felt
            outcome = judge(replace(report, contacts_felt=tuple(felt)), seen, tolerance, error)
        return outcome
