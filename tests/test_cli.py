"""The command line, end to end, in-process (cvfd.cli.main) on files in a temp folder."""

import json
from pathlib import Path

import numpy as np
import pytest

from cvfd.cli import EXIT_ERROR, main
from cvfd.skill.demonstration import TaskInstance
from cvfd.skill.importers import write_task_instance_json
from sim_backend.farmer import Farmer


@pytest.fixture(scope="module")
def files(tmp_path_factory, panda):
    d = tmp_path_factory.mktemp("cli")
    farmer = Farmer(panda, seed=2)
    L = farmer.layout
    demo = farmer.transplant(L.pod_pose(), L.slot_pose(0.0, 0.32))
    rows = np.column_stack([demo.t, demo.q, demo.gripper_width])
    np.savetxt(d / "joints.csv", rows, delimiter=",", header="t,q1,q2,q3,q4,q5,q6,q7,width", comments="")
    write_task_instance_json(demo.task, d / "objects.json")
    write_task_instance_json(
        TaskInstance({"pod": L.pod_pose(0.04, 0.0), "slot": L.slot_pose(0.1, 0.39)}), d / "new.json"
    )
    return d


def test_import_segment_transfer_plan_plot(files, capsys):
    d = files
    assert (
        main(
            [
                "demo",
                "import",
                "--joints",
                str(d / "joints.csv"),
                "--objects",
                str(d / "objects.json"),
                "--kind",
                "transplant",
                "-o",
                str(d / "demo.mcap"),
            ]
        )
        == 0
    )
    assert (d / "demo.mcap").is_file()
    capsys.readouterr()
    assert main(["demo", "segment", str(d / "demo.mcap"), "--json"]) == 0
    seg = json.loads(capsys.readouterr().out)
    assert seg["key_poses"][0]["index"] == 0 and len(seg["segments"]) == len(seg["key_poses"]) - 1
    assert [e["action"] for e in seg["gripper_events"]] == ["grasp", "release"]
    assert [p["object"] for p in seg["phases"]] == ["pod", "slot"]
    assert main(["demo", "transfer", str(d / "demo.mcap"), "--objects", str(d / "new.json"), "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert {w["object"] for w in plan["waypoints"]} == {"pod", "slot"}
    assert (
        main(["plan", str(d / "demo.mcap"), "--objects", str(d / "new.json"), "--json", "--csv", str(d / "traj.csv")])
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["motion"]["duration_s"] > 0 and "ok" in out["motion"]["check"]
    traj = np.loadtxt(d / "traj.csv", delimiter=",", skiprows=1)
    assert traj.shape[1] == 15 and np.allclose(np.diff(traj[:, 0]), 0.001, atol=1e-9)
    assert main(["demo", "plot", str(d / "demo.mcap"), "-o", str(d / "demo.png")]) == 0
    assert (d / "demo.png").read_bytes()[:4] == b"\x89PNG"


def test_pose_only_import_without_objects_segments(files, shared_data, capsys):
    out = files / "tracker.mcap"
    src = shared_data / "recorded-motions" / "Trial1_translation.csv"
    assert main(["demo", "import", "--poses", str(src), "-o", str(out)]) == 0
    assert main(["demo", "segment", str(out)]) == 0
    assert "key poses" in capsys.readouterr().out
    # without objects nothing can be transferred: a typed error, exit status 3
    assert main(["demo", "transfer", str(out), "--objects", str(files / "new.json")]) == EXIT_ERROR
    assert "no task objects" in capsys.readouterr().err


def test_bad_files_give_one_line_errors(files, capsys):
    bad = files / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    assert main(["demo", "segment", str(bad)]) == EXIT_ERROR
    err = capsys.readouterr().err
    assert "bad.mcap" in err and err.startswith("cvfd: error:") and "Traceback" not in err
    assert main(["plan", str(files / "missing.mcap"), "--objects", str(files / "new.json")]) == EXIT_ERROR
    assert "missing.mcap" in capsys.readouterr().err
    assert (
        main(["plan", str(files / "demo.mcap"), "--objects", str(files / "new.json"), "--q-start", "1,2"]) == EXIT_ERROR
    )
    assert "--q-start" in capsys.readouterr().err


def test_help_explains_itself(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for word in ("sim", "demo", "plan", "bench", "demonstration"):
        assert word in text


def test_perceive_writes_pictures_and_prints_the_pose(tmp_path, capsys):
    assert main(["perceive", "--slot", "1,1", "--out", str(tmp_path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["slot"] == [1, 1] and len(doc["pose"]["position"]) == 3 and 0 < doc["quality"] <= 1
    for kind in ("color", "depth", "mask", "overlay"):
        assert (tmp_path / f"slot1_1_{kind}.png").is_file()
    assert main(["perceive", "--slot", "9,9", "--out", str(tmp_path)]) == EXIT_ERROR
    assert "has slots" in capsys.readouterr().err


def test_bench_perception_reports_errors_and_refusals(tmp_path, capsys):
    out = tmp_path / "p.json"
    assert main(["bench", "perception", "--slots", "5", "--json", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert figures["slots"] == 5 and figures["estimated"] + figures["refused"] == 5
    assert "position error" in capsys.readouterr().out


def test_config_check(tmp_path, capsys):
    from cvfd.config import DEFAULT_CONFIG_PATH

    assert main(["config", "check", str(DEFAULT_CONFIG_PATH)]) == 0
    out = capsys.readouterr().out
    assert "ok" in out and "SPEED FACTOR 0.5: motions use 50% of the Panda's" in out and "not set" not in out
    partial = tmp_path / "partial.toml"
    partial.write_text("[segmentation]\nposition_tolerance_m = 0.012\n")
    assert main(["config", "check", str(partial)]) == 0
    assert "SPEED FACTOR 0.5" in (out := capsys.readouterr().out) and "not set in this file: the default" in out
    bad = tmp_path / "bad.toml"
    bad.write_text("[segmentation]\nposition_tolerance = 0.01\n")
    assert main(["config", "check", str(bad)]) == EXIT_ERROR
    err = capsys.readouterr().err
    assert "bad.toml" in err and "position_tolerance" in err


def test_demo_list_show_activate_plot_from_the_store(files, tmp_path, capsys):
    from cvfd.daemon.store import Store

    store_path = tmp_path / "cvfd.sqlite"
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[daemon]\nstore_path = "{store_path}"\ndata_dir = "{tmp_path}"\n')
    assert (
        main(
            [
                "demo",
                "import",
                "--joints",
                str(files / "joints.csv"),
                "--objects",
                str(files / "objects.json"),
                "--kind",
                "transplant",
                "-o",
                str(tmp_path / "d.mcap"),
            ]
        )
        == 0
    )
    with Store(store_path) as store:
        first = store.register_demonstration("transplant", tmp_path / "d.mcap")
        second = store.register_demonstration("transplant", tmp_path / "d.mcap")
    capsys.readouterr()
    assert main(["--config", str(cfg), "demo", "list"]) == 0
    out = capsys.readouterr().out
    assert f"{first:>4} transplant" in out and out.count("yes") == 1
    assert main(["--config", str(cfg), "demo", "activate", str(first)]) == 0
    with Store(store_path) as store:
        assert store.active_demonstration("transplant").id == first
    assert main(["--config", str(cfg), "demo", "show", str(first)]) == 0
    assert "screw segments" in capsys.readouterr().out
    assert main(["--config", str(cfg), "demo", "plot", str(second), "-o", str(tmp_path / "p.png")]) == 0
    assert (tmp_path / "p.png").stat().st_size > 10_000
    capsys.readouterr()
    assert main(["--config", str(cfg), "demo", "activate", "99"]) == EXIT_ERROR
    assert "no demonstration 99" in capsys.readouterr().err


def test_run_refuses_a_bad_configuration_before_starting(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[daemon]\nmax_retakes = -1\n")
    assert main(["--config", str(cfg), "run"]) == EXIT_ERROR
    err = capsys.readouterr().err
    assert "max_retakes" in err and str(cfg) in err


def test_bench_perception_on_random_panels_registers_each(tmp_path, capsys):
    """Random panels stopped off by up to 50 mm / 10 deg, registered first: the arrivals
    take the drawn specs in turn, and the figures say which."""
    out = tmp_path / "p.json"
    assert (
        main(
            [
                "bench",
                "perception",
                "--panels",
                "random:2",
                "--seed",
                "3",
                "--slots",
                "10",
                "--conveyor-error",
                "50",
                "10",
                "--register",
                "--json",
                str(out),
            ]
        )
        == 0
    )
    figures = json.loads(out.read_text())
    assert figures["arrivals_by_panel"] == {"random-3-0": 1, "random-3-1": 1}
    assert figures["panel_registration"]["panels"] == 2 and figures["estimated"] + figures["refused"] == 10
    assert "on 2 panel spec(s)" in capsys.readouterr().out


def test_bench_perception_registers_panels_holding_grown_plants(tmp_path, capsys):
    out = tmp_path / "p.json"
    assert main(["bench", "perception", "--slots", "5", "--register", "--plants", "1.0", "--json", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert figures["plants_growth"] == 1.0 and figures["slots"] == 0 and figures["estimated"] == 0
    assert figures["panel_registration"]["panels"] == 1
    assert "registration only" in capsys.readouterr().out


def test_bench_perception_on_a_panel_with_fewer_slots_than_an_arrival_looks_into(tmp_path):
    """A three-slot panel: each arrival looks into at most its three slots, and more
    panels arrive until the slots asked for are done (it raised before)."""
    text = (Path(__file__).resolve().parents[1] / "config" / "panels" / "single_tube_35mm.toml").read_text()
    spec = tmp_path / "three_slots.toml"
    spec.write_text(text.replace("n_slots = 5", "n_slots = 3"))
    out = tmp_path / "p.json"
    assert main(["bench", "perception", "--panel", str(spec), "--slots", "4", "--json", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert figures["estimated"] + figures["refused"] == 4 and sum(figures["arrivals_by_panel"].values()) == 2
