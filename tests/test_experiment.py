"""The paper's experiment: the protocol, the baselines, the report."""

from __future__ import annotations

import json

import pytest

from cvfd.bench.paper import BenchConfig, Experiment, Trial
from cvfd.bench.report import render, summarise, wilson_interval, write_json
from cvfd.errors import ConfigError


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(26, 31)  # the paper's 83.8 %
    # by hand: centre 0.8014, half-width 0.1277
    assert lo == pytest.approx(0.6737, abs=1e-3) and hi == pytest.approx(0.9291, abs=1e-3)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = wilson_interval(200, 200)
    assert hi == 1.0 and 0.98 < lo < 0.99  # 200/200 still leaves 1.9 % room below
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and 0.27 < hi < 0.29


def _trial(task, method, demo, success, reason="success", spec="30 mm / 45 deg", **kw):
    return Trial(task, method, demo, 0, "default", (1, 1), spec, "30 mm / 45 deg", success, reason, **kw)


def test_summary_counts_rows_reasons_and_specs():
    results = [
        _trial("transplant", "cvfd", 0, True, slot_error_m=1e-4, planning_s=0.02, motion_s=6.0, optimal_ratio=1.2),
        _trial("transplant", "cvfd", 0, False, "pod not fully inserted; fingertip hit the slot", spec="35 mm / 60 deg"),
        _trial("transplant", "cvfd", 1, True),
        _trial("transplant", "rigid", 0, False, "not planned: 3: screw to slot at s = 0.3: joint 4 at its limit"),
    ]
    s = summarise(results)
    cvfd = s["transplant"]["cvfd"]
    assert cvfd["trials"] == 3 and cvfd["successes"] == 2
    assert [(r["demo"], r["trials"], r["successes"]) for r in cvfd["rows"]] == [(1, 2, 1), (2, 1, 1)]
    assert cvfd["failure_reasons"] == {"pod not fully inserted": 1, "fingertip hit the slot": 1}
    assert cvfd["by_tube_spec"]["35 mm / 60 deg"] == {"trials": 1, "successes": 0, "demonstrated_spec": False}
    assert cvfd["by_tube_spec"]["30 mm / 45 deg"]["demonstrated_spec"] is True
    assert s["transplant"]["rigid"]["failure_reasons"] == {"not planned": 1}
    text = render(s)
    assert "cvfd" in text and "rigid" in text and "2/3" in text and "1.20x" in text


def test_bench_config_is_checked():
    with pytest.raises(ConfigError, match="method"):
        BenchConfig(methods=("cvfd", "magic"))
    with pytest.raises(ConfigError):
        BenchConfig(trials=0)


@pytest.fixture(scope="module")
def small_run():
    exp = Experiment(
        BenchConfig(demos=1, trials=2, tasks=("transplant",), methods=("cvfd", "replay", "rigid", "dmp"), seed=3)
    )
    return exp, exp.run()


def test_every_method_runs_on_the_same_trials(small_run):
    exp, results = small_run
    assert len(results) == exp.total == 8
    by_trial = {}
    for r in results:
        by_trial.setdefault(r.trial, []).append(r)
    for rs in by_trial.values():
        assert [r.method for r in rs] == ["cvfd", "replay", "rigid", "dmp"]
        assert len({r.slot for r in rs}) == 1 and len({r.slot_error_m for r in rs}) == 1  # one image, one estimate
    for r in results:
        assert r.reason  # every verdict explained
        assert r.success == (r.reason == "success")
    cvfd = [r for r in results if r.method == "cvfd"]
    assert all(r.slot_error_m is not None and r.slot_error_m < 0.002 for r in cvfd)
    assert all(r.optimal_ratio is None or r.optimal_ratio >= 0.99 for r in cvfd)
    assert exp.demonstrations[0]["tube_spec"] == "30 mm / 45 deg"  # tube 1
    # cvfd looked at every outcome as the daemon does; on a clean cell it saw what the judge knows
    assert all(r.observed in ("seated", "slot_empty", "plant_to_tray") for r in cvfd if r.success)
    assert [r.observed_success for r in cvfd] == [r.success for r in cvfd]
    assert all(r.observed is None for r in results if r.method != "cvfd")


def test_observed_against_judge_counts_silent_failures_and_false_alarms():
    from cvfd.bench.paper import Trial
    from cvfd.bench.report import observed_against_judge

    def trial(ok: bool, seen: bool, verdict: str, recovered: bool = False) -> Trial:
        return Trial(
            "transplant",
            "cvfd",
            0,
            0,
            "P",
            (0, 0),
            "s",
            "s",
            ok,
            "success" if ok else "x",
            observed=verdict,
            observed_success=seen,
            recovered=recovered,
        )

    rs = (
        [trial(True, True, "seated")] * 5
        + [trial(False, False, "on_rim")] * 3
        + [trial(False, True, "seated")]
        + [trial(True, False, "unobservable")]
        + [trial(True, True, "seated", recovered=True)] * 2
    )
    s = observed_against_judge(rs)
    assert s["confusion"] == {
        "judge_ok_seen_ok": 7,
        "judge_ok_seen_failed": 1,
        "judge_failed_seen_ok": 1,
        "judge_failed_seen_failed": 3,
    }
    assert s["silent_failures"] == 1 and s["false_alarms"] == 1 and s["false_alarm_rate"] == 1 / 8
    assert 0 < s["silent_rate_ci95"][0] < 0.25 < s["silent_rate_ci95"][1]
    assert s["verdicts"] == {"seated": 8, "on_rim": 3, "unobservable": 1}
    assert (s["recovered"], s["recovered_then_succeeded"], s["recovered_then_seen_ok"]) == (2, 2, 2)


def test_json_report_round_trips(small_run, tmp_path):
    exp, results = small_run
    path = write_json(tmp_path / "b.json", {"seed": 3}, summarise(results), results, exp.demonstrations)
    doc = json.loads(path.read_text())
    assert len(doc["trials"]) == len(results) and doc["summary"]["transplant"]["cvfd"]["trials"] == 2
    assert doc["trials"][0]["slot"] == list(results[0].slot)


def test_replay_and_rigid_reproduce_the_demonstration_on_its_own_instance():
    """On the task instance it was shown on, each baseline is the demonstration again:
    the farmer's transplant succeeds when replayed, and when moved by the identity."""
    from cvfd.bench.baselines import PlanningOptions, execute_replay, plan_replay, plan_rigid
    from cvfd.planning.execute import execute_motion
    from cvfd.planning.robot_model import Q_READY, PandaModel
    from cvfd.skill.skill import learn_skill
    from sim_backend.judge import judge_transplant
    from sim_backend.session import SimSession

    model = PandaModel()
    taught = SimSession.build(seed=0)
    demo = taught.teach_transplant(0, (1, 2))
    skill = learn_skill(demo)
    for name in ("replay", "rigid"):
        s = SimSession.build(seed=0)  # the same panel and tray
        n0 = len(s.robot.executions)
        if name == "replay":
            report = execute_replay(
                plan_replay(demo, skill, demo.task, model, Q_READY, PlanningOptions()), s.robot, s.gripper
            )
        else:
            motion = plan_rigid(demo, skill, demo.task, model, Q_READY, PlanningOptions())
            report = execute_motion(motion, s.robot, s.gripper)
        verdict = judge_transplant(s.physics, (1, 2), s.pod_name(0), s.robot.executions[n0:])
        assert report.completed and verdict.success, (name, verdict.reason)


def test_successful_cvfd_motion_is_kept_as_the_example(small_run, tmp_path):
    from cvfd.bench.report import plot_examples

    exp, results = small_run
    if not any(r.method == "cvfd" and r.success for r in results):
        pytest.skip("no cvfd success in this small run")
    assert "transplant" in exp.examples
    (png,) = plot_examples(exp.examples, exp.model.limits.dq_max, tmp_path)
    assert png.name == "example_transplant.png" and png.stat().st_size > 10_000


def test_segmenter_ablation_from_the_command_line(tmp_path, capsys):
    from cvfd.cli import main

    assert (
        main(
            [
                "bench",
                "--ablation",
                "segmenter",
                "--tasks",
                "transplant",
                "--demos",
                "1",
                "--trials",
                "1",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "no SAM checkpoint configured" in out and "classical" in out
    doc = json.loads((tmp_path / "ablation_segmenter.json").read_text())
    assert doc["classical"]["transplant"]["cvfd"]["trials"] == 1
