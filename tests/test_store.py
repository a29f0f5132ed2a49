"""Tests of the SQLite store (cvfd.daemon.store): schema and migrations, slots and their
history, demonstrations, the task protocol, crash recovery (a real ``kill -9``) and the
checks at its boundary."""

from __future__ import annotations

import math
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from cvfd.daemon import store as store_mod
from cvfd.daemon.store import (
    EVENT_TASK_INTERRUPTED,
    SCHEMA_VERSION,
    Store,
    StoreError,
)
from cvfd.errors import DataError

REPO_ROOT = Path(__file__).resolve().parents[1]
PANEL = "P-001"
SLOT = (1, 2)
#: Seconds the kill -9 test waits for the child's "ready".
CHILD_READY_TIMEOUT_S = 60.0


def a_pose(seed: int = 0) -> pin.SE3:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return pin.XYZQUATToSE3(np.concatenate([rng.uniform(-1.0, 1.0, 3), q]))


@pytest.fixture
def db(tmp_path) -> Path:
    return tmp_path / "cvfd.sqlite"


@pytest.fixture
def store(db):
    with Store(db) as s:
        s.add_panel(PANEL, "default")
        s.set_slot(PANEL, SLOT, "empty", pose=a_pose(), quality=0.9)
        yield s


def other_connection(db: Path) -> sqlite3.Connection:
    return sqlite3.connect(db, timeout=5.0)


# --- schema ---------------------------------------------------------------------------


def test_schema_created_with_version_and_pragmas(db):
    with Store(db) as s:
        assert s.schema_version() == SCHEMA_VERSION == len(store_mod.MIGRATIONS)
        assert s.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert s.conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        assert s.conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
    tables = {r[0] for r in other_connection(db).execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"panels", "slots", "slot_history", "demonstrations", "tasks", "events"} <= tables


def test_reopen_applies_no_migration_twice(db, monkeypatch):
    with Store(db) as s:
        s.add_panel(PANEL, "default")
    # If a migration were re-run, CREATE TABLE would fail; also count statements run.
    calls = []
    real = store_mod._split_statements
    monkeypatch.setattr(store_mod, "_split_statements", lambda sql: calls.append(sql) or real(sql))
    with Store(db) as s:
        assert s.schema_version() == SCHEMA_VERSION
        assert s.panel(PANEL).spec_name == "default"
    assert calls == []


def test_future_schema_version_refused(db):
    Store(db).close()
    conn = other_connection(db)
    conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    conn.commit()
    conn.close()
    with pytest.raises(StoreError, match="upgrade cvfd"):
        Store(db)
    assert other_connection(db).execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION + 1


def test_corrupt_file_refused_naming_it(db):
    db.write_bytes(np.random.default_rng(1).bytes(8192))
    with pytest.raises(StoreError, match=str(db)):
        Store(db)


# --- slots ----------------------------------------------------------------------------


def test_slot_pose_round_trip_and_history(store):
    T = a_pose(7)
    store.set_slot(PANEL, SLOT, "empty", pose=T, quality=0.5)
    rec = store.slot(PANEL, SLOT)
    assert rec.state == "empty" and rec.quality == 0.5 and rec.slot_id == SLOT
    assert np.abs(rec.pose.homogeneous - T.homogeneous).max() < 1e-12
    store.set_slot(PANEL, (0, 0), "unknown")
    assert store.slot(PANEL, (0, 0)).pose is None
    assert [r.slot_id for r in store.slots(PANEL)] == [(0, 0), SLOT]
    assert store.slot(PANEL, (5, 5)) is None
    history = store.slot_history(PANEL, SLOT)
    assert [h.state for h in history] == ["empty", "empty"]
    assert np.abs(history[-1].pose.homogeneous - T.homogeneous).max() < 1e-12
    with pytest.raises(StoreError, match="append-only"):
        with store._transaction() as conn:
            conn.execute("DELETE FROM slot_history")


def test_set_slot_unknown_panel(store):
    with pytest.raises(StoreError, match="add_panel"):
        store.set_slot("nope", SLOT, "empty")


def test_panels_add_release(store):
    with pytest.raises(StoreError, match="already"):
        store.add_panel(PANEL, "default")
    store.release_panel(PANEL)
    assert store.panel(PANEL).released_at is not None
    with pytest.raises(StoreError, match="already released"):
        store.release_panel(PANEL)


# --- demonstrations --------------------------------------------------------------------


def test_one_active_demonstration_per_kind(store):
    a = store.register_demonstration("transplant", "/demos/a.h5")
    h = store.register_demonstration("harvest", "/demos/h.h5")
    b = store.register_demonstration("transplant", "/demos/b.h5")
    c = store.register_demonstration("transplant", "/demos/c.h5", activate=False)
    assert store.active_demonstration("transplant").id == b
    assert store.active_demonstration("harvest").id == h
    store.activate_demonstration(a)
    assert store.active_demonstration("transplant").path == "/demos/a.h5"
    assert [d.active for d in store.demonstrations("transplant")] == [True, False, False]
    assert c in [d.id for d in store.demonstrations()]
    with pytest.raises(DataError, match="transplant, harvest"):
        store.register_demonstration("weed", "/demos/w.h5")


# --- tasks ----------------------------------------------------------------------------


def test_begin_task_commits_before_returning(db, store):
    demo = store.register_demonstration("transplant", "/demos/a.h5")
    task_id = store.begin_task(PANEL, SLOT, "transplant", demo)
    assert not store.conn.in_transaction
    row = other_connection(db).execute("SELECT status FROM tasks WHERE id = ?", (task_id,)).fetchone()
    assert row == ("intent",)
    store.task_running(task_id)
    assert other_connection(db).execute("SELECT status FROM tasks WHERE id = ?", (task_id,)).fetchone() == ("running",)


def test_finish_task_updates_slot_and_never_plants_twice(store):
    demo = store.register_demonstration("transplant", "/demos/a.h5")
    assert store.can_transplant(PANEL, SLOT) and not store.can_harvest(PANEL, SLOT)
    task_id = store.begin_task(PANEL, SLOT, "transplant", demo)
    assert not store.can_transplant(PANEL, SLOT)  # an open task
    with pytest.raises(StoreError, match="open task"):
        store.begin_task(PANEL, SLOT, "transplant", demo)
    used = a_pose(3)
    metrics = {"capture_s": 0.1, "motion_s": 2.5, "phases": {"plan": 0.02}}
    store.finish_task(task_id, True, "ok", metrics, ["/cap/rgb.png", Path("/cap/depth.png")], pose=used)
    rec = store.slot(PANEL, SLOT)
    assert rec.state == "planted"
    assert np.abs(rec.pose.homogeneous - used.homogeneous).max() < 1e-12
    task = store.task(task_id)
    assert task.status == "succeeded" and task.metrics == metrics
    assert task.captures == ["/cap/rgb.png", "/cap/depth.png"]
    assert store.slot_history(PANEL, SLOT)[-1].task_id == task_id
    assert not store.can_transplant(PANEL, SLOT) and store.can_harvest(PANEL, SLOT)
    with pytest.raises(StoreError, match="'planted'; a transplant needs 'empty'"):
        store.begin_task(PANEL, SLOT, "transplant", demo)
    with pytest.raises(StoreError, match="already finished"):
        store.finish_task(task_id, True, "ok", {}, [])
    with pytest.raises(StoreError, match="is a transplant, not a harvest"):
        store.begin_task(PANEL, SLOT, "harvest", demo)

    harvest = store.begin_task(PANEL, SLOT, "harvest", None)
    store.finish_task(harvest, True, "ok", {}, [])
    assert store.slot(PANEL, SLOT).state == "harvested"
    assert not store.can_harvest(PANEL, SLOT) and not store.can_transplant(PANEL, SLOT)


def test_failed_task_leaves_slot_unless_unknown(store):
    t1 = store.begin_task(PANEL, SLOT, "transplant", None)
    store.finish_task(t1, False, "grasp failed before leaving the tray", {}, [])
    assert store.slot(PANEL, SLOT).state == "empty" and store.task(t1).status == "failed"
    t2 = store.begin_task(PANEL, SLOT, "transplant", None)
    store.finish_task(t2, False, "reflex during insertion", {}, [], slot_unknown=True)
    assert store.slot(PANEL, SLOT).state == "unknown"
    assert not store.can_transplant(PANEL, SLOT) and not store.can_harvest(PANEL, SLOT)


def test_recover_interrupted_marks_tasks_and_slots_unknown(store):
    store.set_slot(PANEL, (0, 0), "empty")
    store.set_slot(PANEL, (0, 1), "empty")
    t_intent = store.begin_task(PANEL, SLOT, "transplant", None)
    t_running = store.begin_task(PANEL, (0, 0), "transplant", None)
    store.task_running(t_running)
    t_done = store.begin_task(PANEL, (0, 1), "transplant", None)
    store.finish_task(t_done, True, "ok", {}, [])
    before = store.events()

    recovered = store.recover_interrupted()
    assert [t.id for t in recovered] == [t_intent, t_running]
    assert all(t.status == "unknown" and "interrupted" in t.outcome_reason for t in recovered)
    assert store.slot(PANEL, SLOT).state == "unknown" and store.slot(PANEL, (0, 0)).state == "unknown"
    assert store.slot(PANEL, SLOT).pose is not None  # the estimate is kept
    assert store.slot(PANEL, (0, 1)).state == "planted"
    new = store.events(since_id=before[-1].id if before else 0)
    assert [e.kind for e in new] == [EVENT_TASK_INTERRUPTED] * 2
    assert {e.payload["task_id"] for e in new} == {t_intent, t_running}
    assert not store.can_transplant(PANEL, SLOT)
    assert store.recover_interrupted() == []


# --- kill -9 --------------------------------------------------------------------------

_CHILD = textwrap.dedent(
    """
    import sys, time
    from cvfd.daemon.store import Store
    s = Store(sys.argv[1])
    task_id = s.begin_task("P-001", (1, 2), "transplant", int(sys.argv[2]))
    s.task_running(task_id)
    s.conn.execute("BEGIN IMMEDIATE")   # a write in flight when the kill comes
    s.conn.execute("INSERT INTO events (at, kind, payload_json) VALUES (0, 'uncommitted', 'null')")
    print("ready", task_id, flush=True)
    time.sleep(600)
    """
)


def test_kill_minus_9_mid_task(db):
    with Store(db) as s:
        s.add_panel(PANEL, "default")
        s.set_slot(PANEL, SLOT, "empty", pose=a_pose(5), quality=0.8)
        s.set_slot(PANEL, (0, 0), "planted")
        demo = s.register_demonstration("transplant", "/demos/a.h5")
        s.log_event("panel_arrived", {"panel": PANEL})

    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")]))
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(db), str(demo)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        line = child.stdout.readline()
        assert line.startswith("ready"), (
            f"child failed: {line!r} {child.stderr.read() if child.poll() is not None else ''}"
        )
        task_id = int(line.split()[1])
        child.send_signal(signal.SIGKILL)
        assert child.wait(timeout=CHILD_READY_TIMEOUT_S) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()

    with Store(db) as s:
        assert s.integrity_check() == ["ok"]
        recovered = s.recover_interrupted()
        assert [(t.id, t.status) for t in recovered] == [(task_id, "unknown")]
        rec = s.slot(PANEL, SLOT)
        assert rec.state == "unknown" and rec.quality == 0.8
        assert np.abs(rec.pose.homogeneous - a_pose(5).homogeneous).max() < 1e-12
        assert s.slot(PANEL, (0, 0)).state == "planted"
        assert s.active_demonstration("transplant").id == demo
        kinds = [e.kind for e in s.events()]
        assert kinds == ["panel_arrived", EVENT_TASK_INTERRUPTED]  # the uncommitted one is gone
        assert not s.can_transplant(PANEL, SLOT)
        assert s.integrity_check() == ["ok"]


# --- boundary checks ------------------------------------------------------------------


def test_bad_inputs_raise_typed_errors(store):
    with pytest.raises(DataError, match="slot state must be one of empty, planted, harvested, unknown"):
        store.set_slot(PANEL, SLOT, "grown")
    bad = pin.SE3.Identity()
    bad.translation = np.array([math.nan, 0.0, 0.0])
    with pytest.raises(DataError, match="NaN"):
        store.set_slot(PANEL, SLOT, "empty", pose=bad)
    with pytest.raises(DataError, match="SE3"):
        store.set_slot(PANEL, SLOT, "empty", pose=[0, 0, 0])
    with pytest.raises(DataError, match="slot id"):
        store.set_slot(PANEL, (1, -1), "empty")
    with pytest.raises(DataError, match="quality"):
        store.set_slot(PANEL, SLOT, "empty", quality=math.inf)
    with pytest.raises(DataError, match="task kind"):
        store.begin_task(PANEL, SLOT, "weed", None)
    task_id = store.begin_task(PANEL, SLOT, "transplant", None)
    with pytest.raises(DataError, match="JSON-serialisable"):
        store.finish_task(task_id, True, "ok", {"t": object()}, [])
    with pytest.raises(DataError, match="JSON-serialisable"):
        store.finish_task(task_id, True, "ok", {"t": math.nan}, [])
    with pytest.raises(DataError, match="list of file paths"):
        store.finish_task(task_id, True, "ok", {}, "/cap/rgb.png")
    with pytest.raises(StoreError, match="unknown task"):
        store.task_running(999)
    with pytest.raises(DataError, match="JSON-serialisable"):
        store.log_event("x", {1j: 2})
    # nothing of the refused calls was written
    assert store.task(task_id).status == "intent"
    assert [h.state for h in store.slot_history(PANEL, SLOT)] == ["empty"]


# --- slots that need attention (issue 15) ---------------------------------------------------
def _version_2_store(path: Path) -> None:
    """A store as cvfd wrote it at schema version 2, with a planted slot, its history,
    a task and an unknown slot."""
    conn = sqlite3.connect(path, isolation_level=None)
    conn.execute("PRAGMA foreign_keys = ON")
    for script in store_mod.MIGRATIONS[:2]:
        for statement in store_mod._split_statements(script):
            conn.execute(statement)
    conn.execute("PRAGMA user_version = 2")
    conn.execute("INSERT INTO panels VALUES ('P-old', 'default', 1.0, NULL)")
    for tube, slot, state in ((0, 0, "planted"), (0, 1, "unknown"), (0, 2, "empty")):
        conn.execute("INSERT INTO slots VALUES ('P-old', ?, ?, ?, NULL, 0.5, 2.0)", (tube, slot, state))
        conn.execute(
            "INSERT INTO slot_history (panel_id, tube, slot, state, pose_json, at, task_id) "
            "VALUES ('P-old', ?, ?, ?, NULL, 2.0, NULL)",
            (tube, slot, state),
        )
    conn.execute(
        "INSERT INTO tasks (panel_id, tube, slot, kind, demonstration_id, status, intent_at, finished_at, "
        "outcome_reason) VALUES ('P-old', 0, 0, 'transplant', NULL, 'succeeded', 1.5, 2.0, 'success')"
    )
    conn.close()


def test_version_2_store_is_migrated_keeping_every_record(db):
    _version_2_store(db)
    with Store(db) as s:
        assert s.schema_version() == SCHEMA_VERSION == 5
        assert s.integrity_check() == ["ok"]
        assert s.conn.execute("PRAGMA foreign_key_check").fetchall() == []
        assert s.conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1  # back on after the migration
        assert {r.slot_id: (r.state, r.quality, r.note) for r in s.slots("P-old")} == {
            (0, 0): ("planted", 0.5, None),
            (0, 1): ("unknown", 0.5, None),
            (0, 2): ("empty", 0.5, None),
        }
        assert [h.state for h in s.slot_history("P-old", (0, 0))] == ["planted"]
        (task,) = s.tasks("P-old")
        assert task.status == "succeeded" and task.observation is None
        s.clear_slot("P-old", (0, 1), "empty", "farmer: looked, no pod in it")
        assert s.slot("P-old", (0, 1)).state == "empty"
        with pytest.raises(sqlite3.IntegrityError, match="append-only"):  # the history's guards are back
            s.conn.execute("DELETE FROM slot_history")


def test_a_failed_outcome_needs_attention_and_is_never_planted_into(store):
    task = store.begin_task(PANEL, SLOT, "transplant", None)
    observed = {"verdict": "on_rim", "look": {"shares": {"front": 0.7}}, "captures": ["a_color.png"]}
    store.finish_task(
        task,
        False,
        "pod on the rim",
        {"wall_s": 1.0},
        ["a_color.png"],
        attention="pod on the rim after one push",
        observation=observed,
    )
    record = store.slot(PANEL, SLOT)
    assert record.state == "needs_attention" and record.note == "pod on the rim after one push"
    assert record.pose is not None  # the estimate is kept for the farmer
    assert store.task(task).observation == observed
    assert not store.can_transplant(PANEL, SLOT) and not store.can_harvest(PANEL, SLOT)
    with pytest.raises(StoreError, match="needs_attention"):
        store.begin_task(PANEL, SLOT, "transplant", None)
    assert [r.slot_id for r in store.slots_needing_attention()] == [SLOT]


def test_clearing_a_slot_takes_the_farmers_word_and_logs_it(store):
    with pytest.raises(StoreError, match="only a slot that"):  # an empty slot has nothing to clear
        store.clear_slot(PANEL, SLOT, "planted", "farmer")
    task = store.begin_task(PANEL, SLOT, "transplant", None)
    store.finish_task(task, False, "pod missing", {}, [], attention="pod not in the slot")
    with pytest.raises(DataError):
        store.clear_slot(PANEL, SLOT, "needs_attention", "farmer")
    with pytest.raises(DataError):
        store.clear_slot(PANEL, SLOT, "planted", "")
    record = store.clear_slot(PANEL, SLOT, "planted", "farmer: pushed the pod in by hand")
    assert record.state == "planted" and record.note == "farmer: pushed the pod in by hand"
    assert store.can_harvest(PANEL, SLOT)
    (event,) = [e for e in store.events() if e.kind == "slot_cleared"]
    assert event.payload["was"] == "needs_attention" and event.payload["reason_was"] == "pod not in the slot"
    assert [h.state for h in store.slot_history(PANEL, SLOT)][-2:] == ["needs_attention", "planted"]
