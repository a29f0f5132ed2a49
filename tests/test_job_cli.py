"""``cvfd job``: every protocol command from the shell against a daemon on loopback, its
exit status per reply, and bad input refused before anything is sent."""

from __future__ import annotations

import json
import threading

import pytest

from cvfd.cli import main
from cvfd.cli.job import EXIT_NO_ANSWER, EXIT_OK, EXIT_REFUSED, PLAIN
from workstation_fixtures import PANEL, SPEC, free_port


@pytest.fixture
def cell(make_cell):
    c = make_cell(bus=True, prefix="cvf/test/jobcli", save_captures=True)
    c.client()  # the bus is up
    return c


def _job(cell, capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(["job", *argv, "--connect", cell.endpoint, "--prefix", "cvf/test/jobcli", "--timeout", "5"])
    out, err = capsys.readouterr()
    return rc, out, err


def test_every_command_round_trips_with_its_exit_status(cell, capsys):
    rc, out, _ = _job(cell, capsys, "status", "--json")
    assert rc == EXIT_OK and json.loads(out)["status"]["state"] == "idle"
    assert _job(cell, capsys, "health")[0] == EXIT_OK
    assert _job(cell, capsys, "tray-refilled")[1].strip() == f"pods {cell.settings.cell.n_pod_cells}"
    # refused by the daemon: its code and message on stderr, exit 3
    for name in ("pause", "resume", "recover", "teach-stop", "reset"):
        rc, _, err = _job(cell, capsys, name)
        assert rc == EXIT_REFUSED and f"{PLAIN[name]} refused (" in err, (name, err)
    rc, _, err = _job(cell, capsys, "slots", "NOPE")
    assert rc == EXIT_REFUSED and "unknown panel 'NOPE'" in err
    rc, _, err = _job(cell, capsys, "clear", "--panel", "NOPE", "--slot", "1,2", "--state", "empty")
    assert rc == EXIT_REFUSED and "slot_clear refused" in err
    rc, _, err = _job(
        cell, capsys, "teach-start", "--task", "transplant", "--panel", PANEL, "--spec", SPEC, "--slot", "9,9"
    )
    assert rc == EXIT_REFUSED and "no slot [9, 9]" in err
    # a panel arrives, its job runs; the registry then knows its slots; abort releases it
    rc, out, _ = _job(
        cell, capsys, "arrive", "--panel", PANEL, "--spec", SPEC, "--job", "transplant", "--slots", "1,1", "--json"
    )
    assert rc == EXIT_OK and json.loads(out)["slots"] == [[1, 1]]
    rc, out, _ = _job(cell, capsys, "slots", PANEL)
    assert rc == EXIT_OK and out.startswith(f"panel {PANEL} ({SPEC}): 20 slot(s)")
    assert _job(cell, capsys, "abort")[0] in (EXIT_OK, EXIT_REFUSED)  # refused if the one slot is done already
    cell.wait_state("idle", timeout_s=60.0)
    # the e-stop is taken, reset leaves it
    rc, out, _ = _job(cell, capsys, "estop", "--reason", "test")
    assert rc == EXIT_OK and out.startswith("estopped")
    assert _job(cell, capsys, "reset")[0] == EXIT_OK
    cell.wait_state("idle", timeout_s=30.0)


def test_events_are_json_lines(cell, capsys):
    rc: list[int] = []
    argv = [
        "job",
        "events",
        "--count",
        "1",
        "--timeout",
        "30",
        "--connect",
        cell.endpoint,
        "--prefix",
        "cvf/test/jobcli",
    ]
    thread = threading.Thread(target=lambda: rc.append(main(argv)))
    thread.start()
    for _ in range(20):  # until the subscriber, which needs a moment on the bus, has seen one
        cell.cmd("estop", reason="events test")
        cell.cmd("reset")
        cell.wait_state("idle", timeout_s=30.0)
        thread.join(0.5)
        if not thread.is_alive():
            break
    thread.join(30)
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert rc == [EXIT_OK] and len(lines) == 1 and lines[0]["event"] == "estop"


def test_bad_input_is_refused_before_anything_is_sent(capsys):
    nobody = f"tcp/127.0.0.1:{free_port()}"
    assert main(["job", "clear", "--panel", "P1", "--slot", "12", "--state", "empty", "--connect", nobody]) == 3
    assert "--slot: expected TUBE,SLOT" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["job", "arrive", "--panel", "P1", "--spec", "default", "--job", "seeding"])
    assert e.value.code == 2
    assert main(["job", "status", "--connect", nobody, "--timeout", "0.5"]) == EXIT_NO_ANSWER
    assert "no daemon answered" in capsys.readouterr().err


def test_the_shipped_schema_is_the_one_the_daemon_validates_with(capsys):
    from pathlib import Path

    from cvfd.bus.protocol import json_schema

    assert main(["job", "schema"]) == EXIT_OK
    printed = json.loads(capsys.readouterr().out)
    shipped = json.loads((Path(__file__).resolve().parents[1] / "docs" / "protocol.schema.json").read_text())
    assert printed == shipped == json_schema(), "docs/protocol.schema.json is stale: run cvfd job schema -o it"


def test_history_evidence_and_demonstrations_from_the_shell(cell, capsys, tmp_path):
    """After a transplant: the task in the history with its timings, its pictures (the
    fit, the look after) written as JPEG files; the demonstrations listed and one
    activated; an unknown id refused."""
    import cv2

    rc, out, _ = _job(cell, capsys, "demonstrations", "--json")
    demos = json.loads(out)["demonstrations"]
    assert rc == EXIT_OK and demos and any(d["active"] for d in demos)
    rc, out, _ = _job(cell, capsys, "activate", str(demos[0]["demonstration_id"]), "--json")
    assert rc == EXIT_OK and json.loads(out)["active_ids"][0] == demos[0]["demonstration_id"]
    rc, _, err = _job(cell, capsys, "activate", "99999")
    assert rc == EXIT_REFUSED and "unknown demonstration 99999" in err
    assert (
        _job(cell, capsys, "arrive", "--panel", PANEL, "--spec", SPEC, "--job", "transplant", "--slots", "1,1")[0] == 0
    )
    cell.wait_state("idle", timeout_s=90.0)
    rc, out, _ = _job(cell, capsys, "tasks", "--panel", PANEL, "--json")
    (task,) = json.loads(out)["tasks"]
    assert rc == EXIT_OK and task["slot"] == [1, 1] and task["metrics"]["cycle_s"] > 0 and task["evidence"] >= 2
    assert _job(cell, capsys, "tasks")[1].startswith("1 task(s), newest first")
    rc, out, _ = _job(cell, capsys, "evidence", str(task["task_id"]), "-o", str(tmp_path))
    roles = [line.split(":")[0] for line in out.splitlines()]
    assert rc == EXIT_OK and roles[0] == "fit" and "after" in roles, out
    pictures = sorted(tmp_path.glob("*.jpg"))
    assert len(pictures) == len(roles) and all(cv2.imread(str(p)).shape[1] <= 640 for p in pictures)
    rc, _, err = _job(cell, capsys, "evidence", "424242")
    assert rc == EXIT_REFUSED and "unknown task 424242" in err
