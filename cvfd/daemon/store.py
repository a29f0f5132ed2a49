"""The workstation's persistent store: panels, slots, tasks, demonstrations, events.

One SQLite file (stdlib :mod:`sqlite3`) opened in WAL mode with ``synchronous=FULL``:
every committed transaction survives a ``kill -9`` or a power loss, an uncommitted one
leaves no trace. The protocol that makes a robot task crash-safe:

1. :meth:`Store.begin_task` writes the task with status ``intent`` and COMMITS before it
   returns; the robot moves only after that.
2. :meth:`Store.task_running` marks it ``running`` when the motion starts.
3. :meth:`Store.finish_task` writes the outcome and the slot's new state in one
   transaction.
4. At start-up, :meth:`Store.recover_interrupted` turns every task still in ``intent``
   or ``running`` into ``unknown`` and its slot into ``unknown`` (was the pod inserted?
   nobody knows), logs an event and returns the tasks so that the daemon reports them.
   :meth:`Store.can_transplant` and :meth:`Store.can_harvest` refuse ``unknown`` slots,
   so an interrupted task is never retried blindly and no slot is planted twice.

Schema changes are ordered migration scripts (:data:`MIGRATIONS`); the number applied is
the database's ``PRAGMA user_version``. A database newer than this code is refused (the
data are never downgraded).

Poses are stored as JSON ``{"position": [x, y, z], "quaternion": [qx, qy, qz, qw]}``
(metres, scalar-last unit quaternion), times as Unix seconds (float).

A :class:`Store` owns one connection, meant for one thread (or several behind one lock).
"""

from __future__ import annotations

import json
import math
import os
import sqlite3
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pinocchio as pin

from cvfd.errors import CvfdError, DataError
from cvfd.panel import SlotId
from cvfd.screw.se3 import pose_from_matrix, pose_from_xyz_quat, pose_to_json


class StoreError(CvfdError):
    """The store cannot do what was asked: the database file is unusable or too new, a
    record does not exist, or the request would break the store's rules (planting an
    occupied slot, finishing a task twice)."""


# --- vocabulary ---------------------------------------------------------------------

SLOT_EMPTY = "empty"
SLOT_PLANTED = "planted"
SLOT_HARVESTED = "harvested"
SLOT_UNKNOWN = "unknown"
#: A task's outcome was seen to fail (a pod on the rim, a slot not emptied, nothing to
#: see): the farmer looks, mends and clears it (:meth:`Store.clear_slot`); no task
#: begins on it before.
SLOT_NEEDS_ATTENTION = "needs_attention"
#: Every state a slot can be in.
SLOT_STATES = (SLOT_EMPTY, SLOT_PLANTED, SLOT_HARVESTED, SLOT_UNKNOWN, SLOT_NEEDS_ATTENTION)
#: The states the farmer may set by hand (after looking at the slot), and those a slot
#: must be in for that.
CLEARED_STATES = (SLOT_EMPTY, SLOT_PLANTED, SLOT_HARVESTED)
CLEARABLE_STATES = (SLOT_NEEDS_ATTENTION, SLOT_UNKNOWN)

TASK_TRANSPLANT = "transplant"
TASK_HARVEST = "harvest"
#: The kinds of robot task (and of demonstration).
TASK_KINDS = (TASK_TRANSPLANT, TASK_HARVEST)

STATUS_INTENT = "intent"
STATUS_RUNNING = "running"
STATUS_SUCCEEDED = "succeeded"
STATUS_FAILED = "failed"
STATUS_UNKNOWN = "unknown"
#: Every status a task can have.
TASK_STATUSES = (STATUS_INTENT, STATUS_RUNNING, STATUS_SUCCEEDED, STATUS_FAILED, STATUS_UNKNOWN)
#: Statuses of a task that was begun and not finished.
OPEN_STATUSES = (STATUS_INTENT, STATUS_RUNNING)

#: The slot state each kind of task needs before it may begin.
REQUIRED_SLOT_STATE = {TASK_TRANSPLANT: SLOT_EMPTY, TASK_HARVEST: SLOT_PLANTED}
#: The slot state a successful task of each kind leaves.
SUCCESS_SLOT_STATE = {TASK_TRANSPLANT: SLOT_PLANTED, TASK_HARVEST: SLOT_HARVESTED}

#: Event kind logged by :meth:`Store.recover_interrupted` for each interrupted task.
EVENT_TASK_INTERRUPTED = "task_interrupted"
#: Event kind logged by :meth:`Store.clear_slot`.
EVENT_SLOT_CLEARED = "slot_cleared"
#: ``outcome_reason`` of a task found open at start-up.
INTERRUPTED_REASON = "interrupted: cvfd stopped while the task was {status}; slot state unknown"

#: SQLite result codes meaning the file is not a (sound) database: SQLITE_CORRUPT, SQLITE_NOTADB.
_CORRUPT_ERROR_CODES = (11, 26)

#: How long a write waits for another connection's lock before failing (s).
BUSY_TIMEOUT_S = 10.0

# --- schema -------------------------------------------------------------------------

#: The slot states of schema versions 1 and 2 (a shipped migration never changes).
_SLOT_STATES_V1_SQL = "'empty', 'planted', 'harvested', 'unknown'"
_SLOT_STATES_SQL = ", ".join(f"'{s}'" for s in SLOT_STATES)
_TASK_KINDS_SQL = ", ".join(f"'{k}'" for k in TASK_KINDS)
_TASK_STATUSES_SQL = ", ".join(f"'{s}'" for s in TASK_STATUSES)

_MIGRATION_1 = f"""
CREATE TABLE panels (
    id          TEXT PRIMARY KEY CHECK (length(id) > 0),
    spec_name   TEXT NOT NULL,
    arrived_at  REAL NOT NULL,
    released_at REAL
);

CREATE TABLE slots (
    panel_id   TEXT NOT NULL REFERENCES panels(id),
    tube       INTEGER NOT NULL CHECK (tube >= 0),
    slot       INTEGER NOT NULL CHECK (slot >= 0),
    state      TEXT NOT NULL CHECK (state IN ({_SLOT_STATES_V1_SQL})),
    pose_json  TEXT,            -- estimated T_base_slot, NULL if not estimated
    quality    REAL,
    updated_at REAL NOT NULL,
    PRIMARY KEY (panel_id, tube, slot)
);

CREATE TABLE demonstrations (
    id         INTEGER PRIMARY KEY,
    kind       TEXT NOT NULL CHECK (kind IN ({_TASK_KINDS_SQL})),
    path       TEXT NOT NULL,
    active     INTEGER NOT NULL CHECK (active IN (0, 1)),
    created_at REAL NOT NULL
);
CREATE UNIQUE INDEX demonstrations_one_active_per_kind ON demonstrations(kind) WHERE active = 1;

CREATE TABLE tasks (
    id               INTEGER PRIMARY KEY,
    panel_id         TEXT NOT NULL,
    tube             INTEGER NOT NULL,
    slot             INTEGER NOT NULL,
    kind             TEXT NOT NULL CHECK (kind IN ({_TASK_KINDS_SQL})),
    demonstration_id INTEGER REFERENCES demonstrations(id),
    status           TEXT NOT NULL CHECK (status IN ({_TASK_STATUSES_SQL})),
    intent_at        REAL NOT NULL,
    finished_at      REAL,
    outcome_reason   TEXT,
    metrics_json     TEXT,      -- times per phase etc.
    captures_json    TEXT,      -- list of capture file paths
    FOREIGN KEY (panel_id, tube, slot) REFERENCES slots(panel_id, tube, slot)
);
CREATE INDEX tasks_by_status ON tasks(status);

CREATE TABLE slot_history (
    id        INTEGER PRIMARY KEY,
    panel_id  TEXT NOT NULL,
    tube      INTEGER NOT NULL,
    slot      INTEGER NOT NULL,
    state     TEXT NOT NULL CHECK (state IN ({_SLOT_STATES_V1_SQL})),
    pose_json TEXT,
    at        REAL NOT NULL,
    task_id   INTEGER REFERENCES tasks(id),
    FOREIGN KEY (panel_id, tube, slot) REFERENCES slots(panel_id, tube, slot)
);
CREATE INDEX slot_history_by_slot ON slot_history(panel_id, tube, slot);
CREATE TRIGGER slot_history_no_update BEFORE UPDATE ON slot_history
BEGIN
    SELECT RAISE(ABORT, 'slot_history is append-only');
END;
CREATE TRIGGER slot_history_no_delete BEFORE DELETE ON slot_history
BEGIN
    SELECT RAISE(ABORT, 'slot_history is append-only');
END;

CREATE TABLE events (
    id           INTEGER PRIMARY KEY AUTOINCREMENT,
    at           REAL NOT NULL,
    kind         TEXT NOT NULL CHECK (length(kind) > 0),
    payload_json TEXT NOT NULL
);
"""

#: Migration scripts in order; after applying the first ``n`` the database's
#: ``user_version`` is ``n``. Append new scripts; never edit one that has shipped.
#: Version 2: a small key-value table for the workstation's own facts (e.g. the next
#: sapling-tray cell), so that they survive a restart with the rest.
_MIGRATION_2 = """
CREATE TABLE workstation_values (
    key        TEXT PRIMARY KEY CHECK (length(key) > 0),
    value_json TEXT NOT NULL,
    updated_at REAL NOT NULL
);
"""

#: Version 3: slots may need attention (the state ``needs_attention``, and a ``note``
#: saying why or who cleared them); tasks keep what was observed of their outcome.
#: SQLite cannot change a CHECK: the two slot tables are rebuilt (SQLite's documented
#: procedure, foreign keys off meanwhile and checked before the commit).
_MIGRATION_3 = f"""
CREATE TABLE slots_v3 (
    panel_id   TEXT NOT NULL REFERENCES panels(id),
    tube       INTEGER NOT NULL CHECK (tube >= 0),
    slot       INTEGER NOT NULL CHECK (slot >= 0),
    state      TEXT NOT NULL CHECK (state IN ({_SLOT_STATES_SQL})),
    pose_json  TEXT,
    quality    REAL,
    updated_at REAL NOT NULL,
    note       TEXT,
    PRIMARY KEY (panel_id, tube, slot)
);
INSERT INTO slots_v3 (panel_id, tube, slot, state, pose_json, quality, updated_at)
    SELECT panel_id, tube, slot, state, pose_json, quality, updated_at FROM slots;
DROP TABLE slots;
ALTER TABLE slots_v3 RENAME TO slots;

CREATE TABLE slot_history_v3 (
    id        INTEGER PRIMARY KEY,
    panel_id  TEXT NOT NULL,
    tube      INTEGER NOT NULL,
    slot      INTEGER NOT NULL,
    state     TEXT NOT NULL CHECK (state IN ({_SLOT_STATES_SQL})),
    pose_json TEXT,
    at        REAL NOT NULL,
    task_id   INTEGER REFERENCES tasks(id),
    note      TEXT,
    FOREIGN KEY (panel_id, tube, slot) REFERENCES slots(panel_id, tube, slot)
);
INSERT INTO slot_history_v3 (id, panel_id, tube, slot, state, pose_json, at, task_id)
    SELECT id, panel_id, tube, slot, state, pose_json, at, task_id FROM slot_history;
DROP TABLE slot_history;
ALTER TABLE slot_history_v3 RENAME TO slot_history;
CREATE INDEX slot_history_by_slot ON slot_history(panel_id, tube, slot);
CREATE TRIGGER slot_history_no_update BEFORE UPDATE ON slot_history
BEGIN
    SELECT RAISE(ABORT, 'slot_history is append-only');
END;
CREATE TRIGGER slot_history_no_delete BEFORE DELETE ON slot_history
BEGIN
    SELECT RAISE(ABORT, 'slot_history is append-only');
END;

ALTER TABLE tasks ADD COLUMN observation_json TEXT;
"""

#: Version 4: where the panel was registered when its slots were estimated (the
#: reference its slots' poses are in), so that a returning panel's slots move with it.
_MIGRATION_4 = """
ALTER TABLE panels ADD COLUMN pose_json TEXT;
"""

#: Version 5: several active demonstrations of a kind (a job plans each slot with the
#: one taught nearest to it first): the one-active-per-kind index goes.
_MIGRATION_5 = """
DROP INDEX demonstrations_one_active_per_kind;
"""

MIGRATIONS: tuple[str, ...] = (_MIGRATION_1, _MIGRATION_2, _MIGRATION_3, _MIGRATION_4, _MIGRATION_5)
#: The schema version this code writes.
SCHEMA_VERSION = len(MIGRATIONS)


# --- records ------------------------------------------------------------------------


@dataclass(frozen=True)
class PanelRecord:
    """A panel known to the workstation; ``pose``: its registered ``T_base_panel`` when
    its slots were estimated (None: never registered)."""

    id: str
    spec_name: str
    arrived_at: float
    released_at: float | None
    pose: pin.SE3 | None = None


@dataclass(frozen=True)
class SlotRecord:
    """A slot's current state and estimated pose ``T_base_slot`` (None if not estimated);
    ``note``: why it needs attention, or who cleared it and how (None otherwise)."""

    panel_id: str
    slot_id: SlotId
    state: str
    pose: pin.SE3 | None
    quality: float | None
    updated_at: float
    note: str | None = None


@dataclass(frozen=True)
class SlotHistoryRecord:
    """One entry of a slot's append-only history; ``task_id`` is the task that caused it."""

    id: int
    panel_id: str
    slot_id: SlotId
    state: str
    pose: pin.SE3 | None
    at: float
    task_id: int | None


@dataclass(frozen=True)
class DemonstrationRecord:
    """A registered demonstration file."""

    id: int
    kind: str
    path: str
    active: bool
    created_at: float


@dataclass(frozen=True)
class TaskRecord:
    """A robot task: its intent, status and outcome."""

    id: int
    panel_id: str
    slot_id: SlotId
    kind: str
    demonstration_id: int | None
    status: str
    intent_at: float
    finished_at: float | None
    outcome_reason: str | None
    metrics: dict[str, Any]
    captures: list[str]
    #: What was observed of the outcome (verdict, the hand's widths, the camera's look).
    observation: dict[str, Any] | None = None


@dataclass(frozen=True)
class EventRecord:
    """A logged event."""

    id: int
    at: float
    kind: str
    payload: Any


# --- boundary checks ----------------------------------------------------------------


def _check_text(value: Any, what: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise DataError(f"{what} must be a non-empty string, got {value!r}")
    return value


def _check_choice(value: Any, choices: Sequence[str], what: str) -> str:
    if value not in choices:
        raise DataError(f"{what} must be one of {', '.join(choices)}; got {value!r}")
    return value


def _check_slot_id(slot_id: Any) -> SlotId:
    ok = (
        isinstance(slot_id, (tuple, list))
        and len(slot_id) == 2
        and all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in slot_id)
    )
    if not ok:
        raise DataError(f"slot id must be (tube, slot), two non-negative integers; got {slot_id!r}")
    return int(slot_id[0]), int(slot_id[1])


def _check_id(value: Any, what: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise DataError(f"{what} must be an integer id, got {value!r}")
    return value


def _pose_json(pose: Any, what: str) -> str | None:
    if pose is None:
        return None
    if not isinstance(pose, pin.SE3):
        raise DataError(f"{what} must be a pinocchio SE3 or None, got {type(pose).__name__}")
    pose_from_matrix(pose.homogeneous, what)  # finite, a proper rotation
    return json.dumps(pose_to_json(pose))


def _pose_from_json(text: str | None, what: str) -> pin.SE3 | None:
    if text is None:
        return None
    doc = json.loads(text)
    return pose_from_xyz_quat(list(doc["position"]) + list(doc["quaternion"]), what)


def _check_quality(quality: Any) -> float | None:
    if quality is None:
        return None
    if isinstance(quality, bool) or not isinstance(quality, (int, float)) or not math.isfinite(quality):
        raise DataError(f"slot quality must be a finite number or None, got {quality!r}")
    return float(quality)


def _to_json(value: Any, what: str) -> str:
    try:
        return json.dumps(value, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise DataError(
            f"{what} must be JSON-serialisable (str keys; numbers finite; lists, dicts, "
            f"strings, numbers, booleans, None): {exc}"
        ) from None


def _inserted_id(cur: sqlite3.Cursor) -> int:
    """The id of the row the INSERT on ``cur`` just made."""
    assert cur.lastrowid is not None, "sqlite sets lastrowid after an INSERT"
    return int(cur.lastrowid)


def _split_statements(script: str) -> list[str]:
    """SQL statements of a script, split where :func:`sqlite3.complete_statement` says
    a statement ends (so that trigger bodies stay whole)."""
    statements, buf = [], ""
    for line in script.splitlines(keepends=True):
        buf += line
        if sqlite3.complete_statement(buf):
            statements.append(buf.strip())
            buf = ""
    if buf.strip():
        raise StoreError(f"migration script ends with an incomplete statement: {buf.strip()[:80]!r}")
    return statements


# --- the store ----------------------------------------------------------------------


class Store:
    """The workstation's SQLite store.

    Parameters
    ----------
    path : str or Path
        Database file; created (with its schema) if absent. Its folder must exist.
    clock : callable
        Source of timestamps (Unix seconds); injectable for tests.

    Raises
    ------
    StoreError
        The file is not a usable SQLite database, or was written by a newer cvfd.
    """

    def __init__(self, path: str | os.PathLike, clock: Callable[[], float] = time.time,
                 check_same_thread: bool = True):
        """``check_same_thread=False`` lets other threads use the connection; the caller
        must then serialise every call (one lock around the store)."""
        self.path = Path(path)
        self._clock = clock
        self._conn: sqlite3.Connection | None = None
        try:
            conn = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None,
                                   check_same_thread=check_same_thread)
        except sqlite3.Error as exc:
            raise StoreError(f"cannot open the store {self.path}: {exc}") from None
        self._conn = conn
        try:
            conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            if mode.lower() != "wal":
                raise StoreError(f"the store {self.path} cannot use WAL journaling (got {mode!r})")
            conn.execute("PRAGMA synchronous = FULL")
            conn.execute("PRAGMA foreign_keys = ON")
            self._migrate()
        except sqlite3.Error as exc:
            self.close()
            if getattr(exc, "sqlite_errorcode", None) in _CORRUPT_ERROR_CODES:
                raise StoreError(
                    f"the store {self.path} is not a usable SQLite database ({exc}); move "
                    f"it aside and restore a backup, or let cvfd create a new one"
                ) from None
            raise StoreError(f"cannot open the store {self.path}: {exc}") from None
        except BaseException:
            self.close()
            raise

    # -- lifecycle --

    def close(self) -> None:
        """Close the connection (idempotent)."""
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def conn(self) -> sqlite3.Connection:
        """The open connection (for diagnostics and tests; write through the methods)."""
        if self._conn is None:
            raise StoreError(f"the store {self.path} is closed")
        return self._conn

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        """A write transaction (``BEGIN IMMEDIATE``): committed on success, rolled back
        on any exception; SQLite errors become :class:`StoreError` naming the file."""
        conn = self.conn
        try:
            conn.execute("BEGIN IMMEDIATE")
        except sqlite3.Error as exc:
            raise StoreError(f"the store {self.path} cannot start a write: {exc}") from None
        try:
            yield conn
            conn.execute("COMMIT")
        except BaseException as exc:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            if isinstance(exc, sqlite3.Error):
                raise StoreError(f"the store {self.path} refused a write: {exc}") from None
            raise

    def _read(self, sql: str, params: Sequence[Any] = ()) -> list[tuple]:
        try:
            return self.conn.execute(sql, params).fetchall()
        except sqlite3.Error as exc:
            raise StoreError(f"the store {self.path} cannot be read: {exc}") from None

    def _migrate(self) -> None:
        conn = self.conn
        # A migration may rebuild a table others refer to: foreign keys are off until the
        # commit (they cannot change inside a transaction) and checked before it.
        conn.execute("PRAGMA foreign_keys = OFF")
        conn.execute("BEGIN IMMEDIATE")  # re-read the version under the write lock
        try:
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            if version > SCHEMA_VERSION:
                raise StoreError(
                    f"the store {self.path} has schema version {version}, newer than this "
                    f"cvfd knows ({SCHEMA_VERSION}); upgrade cvfd (the data are never "
                    f"downgraded)"
                )
            for number in range(version + 1, SCHEMA_VERSION + 1):
                for statement in _split_statements(MIGRATIONS[number - 1]):
                    conn.execute(statement)
            broken = conn.execute("PRAGMA foreign_key_check").fetchall()
            if broken:
                raise StoreError(f"the store {self.path}: migrating to schema {SCHEMA_VERSION} would break "
                                 f"{len(broken)} reference(s) (e.g. {broken[0]}); nothing was changed")
            conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            conn.execute("COMMIT")
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise
        finally:
            conn.execute("PRAGMA foreign_keys = ON")

    def schema_version(self) -> int:
        """The database's schema version (``PRAGMA user_version``)."""
        return self._read("PRAGMA user_version")[0][0]

    def integrity_check(self) -> list[str]:
        """SQLite's ``PRAGMA integrity_check``: ``["ok"]`` for a sound database."""
        return [row[0] for row in self._read("PRAGMA integrity_check")]

    # -- panels --

    def add_panel(self, panel_id: str, spec_name: str) -> None:
        """Record a panel's arrival; ``spec_name`` names its :class:`cvfd.panel.PanelSpec`.

        A panel id that is already known (released or not) is refused."""
        _check_text(panel_id, "panel id")
        _check_text(spec_name, "panel spec name")
        with self._transaction() as conn:
            if conn.execute("SELECT 1 FROM panels WHERE id = ?", (panel_id,)).fetchone():
                raise StoreError(f"panel {panel_id!r} is already in the store {self.path}")
            conn.execute(
                "INSERT INTO panels (id, spec_name, arrived_at) VALUES (?, ?, ?)",
                (panel_id, spec_name, self._clock()),
            )

    def panel_arrived(self, panel_id: str, spec_name: str) -> bool:
        """Record that a panel is at the workstation: a new panel is added, a known one
        (coming back, e.g. to be harvested) is opened again. Returns True for a new
        panel. Refused if the known panel has another spec (a different panel under a
        reused id: its slots' records would not fit it)."""
        _check_text(panel_id, "panel id")
        _check_text(spec_name, "panel spec name")
        with self._transaction() as conn:
            row = conn.execute("SELECT spec_name FROM panels WHERE id = ?", (panel_id,)).fetchone()
            if row is None:
                conn.execute("INSERT INTO panels (id, spec_name, arrived_at) VALUES (?, ?, ?)",
                             (panel_id, spec_name, self._clock()))
                return True
            if row[0] != spec_name:
                raise StoreError(f"panel {panel_id!r} is known with spec {row[0]!r}, not {spec_name!r}: "
                                 "a different panel needs its own id")
            conn.execute("UPDATE panels SET arrived_at = ?, released_at = NULL WHERE id = ?",
                         (self._clock(), panel_id))
            return False

    def release_panel(self, panel_id: str) -> None:
        """Record that the panel left the workstation."""
        with self._transaction() as conn:
            panel = self._panel_row(conn, panel_id)
            if panel[3] is not None:
                raise StoreError(f"panel {panel_id!r} was already released")
            conn.execute("UPDATE panels SET released_at = ? WHERE id = ?", (self._clock(), panel_id))

    def panel(self, panel_id: str) -> PanelRecord | None:
        """The panel's record, or None if unknown."""
        rows = self._read(
            "SELECT id, spec_name, arrived_at, released_at, pose_json FROM panels WHERE id = ?", (panel_id,)
        )
        if not rows:
            return None
        id_, spec_name, arrived_at, released_at, pose_json = rows[0]
        return PanelRecord(id_, spec_name, arrived_at, released_at,
                           pose=_pose_from_json(pose_json, f"registered pose of panel {panel_id}"))

    def set_panel_pose(self, panel_id: str, T_base_panel: pin.SE3) -> None:
        """Record where the panel was registered (the reference of the slot poses
        estimated on this visit)."""
        pose_json = _pose_json(T_base_panel, "panel pose")
        with self._transaction() as conn:
            self._panel_row(conn, panel_id)
            conn.execute("UPDATE panels SET pose_json = ? WHERE id = ?", (pose_json, panel_id))

    def _panel_row(self, conn: sqlite3.Connection, panel_id: str) -> tuple:
        _check_text(panel_id, "panel id")
        row = conn.execute(
            "SELECT id, spec_name, arrived_at, released_at FROM panels WHERE id = ?", (panel_id,)
        ).fetchone()
        if row is None:
            raise StoreError(f"unknown panel {panel_id!r}: add it with add_panel first")
        return row

    # -- slots --

    def set_slot(
        self,
        panel_id: str,
        slot_id: SlotId,
        state: str,
        pose: pin.SE3 | None = None,
        quality: float | None = None,
        task_id: int | None = None,
    ) -> None:
        """Set a slot's state, estimated pose (None: not estimated) and fit quality, and
        append the change to its history, in one transaction. ``task_id`` names the task
        that caused the change, if any."""
        slot_id = _check_slot_id(slot_id)
        _check_choice(state, SLOT_STATES, "slot state")
        pose_json = _pose_json(pose, f"pose of slot {slot_id}")
        quality = _check_quality(quality)
        if task_id is not None:
            _check_id(task_id, "task id")
        with self._transaction() as conn:
            self._panel_row(conn, panel_id)
            self._write_slot(conn, panel_id, slot_id, state, pose_json, quality, task_id)

    def _write_slot(self, conn: sqlite3.Connection, panel_id: str, slot_id: SlotId, state: str,
                    pose_json: str | None, quality: float | None, task_id: int | None,
                    note: str | None = None) -> None:
        now = self._clock()
        conn.execute(
            "INSERT INTO slots (panel_id, tube, slot, state, pose_json, quality, updated_at, note) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?) "
            "ON CONFLICT (panel_id, tube, slot) DO UPDATE SET state = excluded.state, "
            "pose_json = excluded.pose_json, quality = excluded.quality, "
            "updated_at = excluded.updated_at, note = excluded.note",
            (panel_id, *slot_id, state, pose_json, quality, now, note),
        )
        conn.execute(
            "INSERT INTO slot_history (panel_id, tube, slot, state, pose_json, at, task_id, note) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            (panel_id, *slot_id, state, pose_json, now, task_id, note),
        )

    _SLOT_COLUMNS = "panel_id, tube, slot, state, pose_json, quality, updated_at, note"

    def _slot_record(self, row: tuple) -> SlotRecord:
        panel_id, tube, slot, state, pose_json, quality, updated_at, note = row
        pose = _pose_from_json(pose_json, f"stored pose of {panel_id} slot {(tube, slot)}")
        return SlotRecord(panel_id, (tube, slot), state, pose, quality, updated_at, note)

    def slot(self, panel_id: str, slot_id: SlotId) -> SlotRecord | None:
        """The slot's current record, or None if it was never set."""
        slot_id = _check_slot_id(slot_id)
        rows = self._read(
            f"SELECT {self._SLOT_COLUMNS} FROM slots WHERE panel_id = ? AND tube = ? AND slot = ?",
            (panel_id, *slot_id),
        )
        return self._slot_record(rows[0]) if rows else None

    def slots(self, panel_id: str) -> list[SlotRecord]:
        """Every recorded slot of the panel, ordered by (tube, slot)."""
        rows = self._read(
            f"SELECT {self._SLOT_COLUMNS} FROM slots WHERE panel_id = ? ORDER BY tube, slot",
            (panel_id,),
        )
        return [self._slot_record(r) for r in rows]

    def slot_history(self, panel_id: str, slot_id: SlotId) -> list[SlotHistoryRecord]:
        """The slot's history, oldest first."""
        slot_id = _check_slot_id(slot_id)
        rows = self._read(
            "SELECT id, panel_id, tube, slot, state, pose_json, at, task_id FROM slot_history "
            "WHERE panel_id = ? AND tube = ? AND slot = ? ORDER BY id",
            (panel_id, *slot_id),
        )
        return [
            SlotHistoryRecord(i, p, (t, s), st, _pose_from_json(pj, f"history pose of {p}"), at, tid)
            for i, p, t, s, st, pj, at, tid in rows
        ]

    def slots_needing_attention(self) -> list[SlotRecord]:
        """Every slot (of every panel) in ``needs_attention``, ordered by panel and slot."""
        rows = self._read(f"SELECT {self._SLOT_COLUMNS} FROM slots WHERE state = ? ORDER BY panel_id, tube, slot",
                          (SLOT_NEEDS_ATTENTION,))
        return [self._slot_record(r) for r in rows]

    def clear_slot(self, panel_id: str, slot_id: SlotId, state: str, note: str) -> SlotRecord:
        """The farmer has looked at a slot that needs attention (or whose state is
        unknown), mended it, and says what it now is: ``state`` one of
        :data:`CLEARED_STATES`; ``note`` who and what (kept in the history). The pose is
        kept. Refused while a task is open on the slot, or for a slot in another state
        (nothing to clear). Returns the new record; logs :data:`EVENT_SLOT_CLEARED`."""
        slot_id = _check_slot_id(slot_id)
        _check_choice(state, CLEARED_STATES, "cleared slot state")
        _check_text(note, "note")
        with self._transaction() as conn:
            self._panel_row(conn, panel_id)
            row = conn.execute("SELECT state, pose_json, quality, note FROM slots WHERE panel_id = ? AND tube = ? "
                               "AND slot = ?", (panel_id, *slot_id)).fetchone()
            if row is None:
                raise StoreError(f"slot {list(slot_id)} of panel {panel_id!r} is not in the store")
            if row[0] not in CLEARABLE_STATES:
                raise StoreError(f"slot {list(slot_id)} of panel {panel_id!r} is {row[0]!r}: only a slot that "
                                 f"{' or '.join(repr(s) for s in CLEARABLE_STATES)} is cleared")
            open_task = conn.execute(
                f"SELECT id FROM tasks WHERE panel_id = ? AND tube = ? AND slot = ? "
                f"AND status IN ({', '.join('?' * len(OPEN_STATUSES))})", (panel_id, *slot_id, *OPEN_STATUSES),
            ).fetchone()
            if open_task:
                raise StoreError(f"slot {list(slot_id)} of panel {panel_id!r} has open task {open_task[0]}")
            self._write_slot(conn, panel_id, slot_id, state, row[1], row[2], None, note)
            payload = {"panel_id": panel_id, "slot": list(slot_id), "was": row[0], "state": state, "note": note,
                       "reason_was": row[3]}
            conn.execute("INSERT INTO events (at, kind, payload_json) VALUES (?, ?, ?)",
                         (self._clock(), EVENT_SLOT_CLEARED, json.dumps(payload)))
            record = conn.execute(f"SELECT {self._SLOT_COLUMNS} FROM slots WHERE panel_id = ? AND tube = ? "
                                  f"AND slot = ?", (panel_id, *slot_id)).fetchone()
        return self._slot_record(record)

    def can_transplant(self, panel_id: str, slot_id: SlotId) -> bool:
        """True only for an ``empty`` slot with no open task: never plant twice, never
        retry an ``unknown`` slot blindly."""
        return self._can(panel_id, slot_id, TASK_TRANSPLANT)

    def can_harvest(self, panel_id: str, slot_id: SlotId) -> bool:
        """True only for a ``planted`` slot with no open task."""
        return self._can(panel_id, slot_id, TASK_HARVEST)

    def _can(self, panel_id: str, slot_id: SlotId, kind: str) -> bool:
        slot_id = _check_slot_id(slot_id)
        return self._refusal(self.conn, panel_id, slot_id, kind) is None

    def _refusal(self, conn: sqlite3.Connection, panel_id: str, slot_id: SlotId, kind: str) -> str | None:
        """Why a task of ``kind`` may not begin on the slot, or None if it may."""
        row = conn.execute(
            "SELECT state FROM slots WHERE panel_id = ? AND tube = ? AND slot = ?",
            (panel_id, *slot_id),
        ).fetchone()
        if row is None:
            return f"slot {slot_id} of panel {panel_id!r} is not in the store (set_slot first)"
        needed = REQUIRED_SLOT_STATE[kind]
        if row[0] != needed:
            return f"slot {slot_id} of panel {panel_id!r} is {row[0]!r}; a {kind} needs {needed!r}"
        open_task = conn.execute(
            f"SELECT id FROM tasks WHERE panel_id = ? AND tube = ? AND slot = ? "
            f"AND status IN ({', '.join('?' * len(OPEN_STATUSES))})",
            (panel_id, *slot_id, *OPEN_STATUSES),
        ).fetchone()
        if open_task:
            return f"slot {slot_id} of panel {panel_id!r} already has open task {open_task[0]}"
        return None

    # -- demonstrations --

    def register_demonstration(self, kind: str, path: str | os.PathLike, activate: bool = True) -> int:
        """Register a demonstration file; with ``activate`` it becomes the one active
        demonstration of its kind (the previous one is deactivated). Returns its id."""
        _check_choice(kind, TASK_KINDS, "demonstration kind")
        path = _check_text(os.fspath(path), "demonstration path")
        with self._transaction() as conn:
            if activate:
                conn.execute("UPDATE demonstrations SET active = 0 WHERE kind = ? AND active = 1", (kind,))
            cur = conn.execute(
                "INSERT INTO demonstrations (kind, path, active, created_at) VALUES (?, ?, ?, ?)",
                (kind, path, int(bool(activate)), self._clock()),
            )
            return _inserted_id(cur)

    def activate_demonstration(self, demonstration_id: int, alongside: bool = False) -> None:
        """Make a registered demonstration the active one of its kind, or with
        ``alongside`` one more active one (a job plans each slot with the active
        demonstration that fits it best: e.g. one taught high, one low)."""
        _check_id(demonstration_id, "demonstration id")
        with self._transaction() as conn:
            row = conn.execute("SELECT kind FROM demonstrations WHERE id = ?", (demonstration_id,)).fetchone()
            if row is None:
                raise StoreError(f"unknown demonstration {demonstration_id}")
            if not alongside:
                conn.execute("UPDATE demonstrations SET active = 0 WHERE kind = ? AND active = 1", (row[0],))
            conn.execute("UPDATE demonstrations SET active = 1 WHERE id = ?", (demonstration_id,))

    def deactivate_demonstration(self, demonstration_id: int) -> None:
        """Take a demonstration out of its kind's active ones (it stays registered)."""
        _check_id(demonstration_id, "demonstration id")
        with self._transaction() as conn:
            cur = conn.execute("UPDATE demonstrations SET active = 0 WHERE id = ?", (demonstration_id,))
            if cur.rowcount == 0:
                raise StoreError(f"unknown demonstration {demonstration_id}")

    def active_demonstrations(self, kind: str) -> list[DemonstrationRecord]:
        """The active demonstrations of the kind, the newest first (empty if none)."""
        _check_choice(kind, TASK_KINDS, "demonstration kind")
        rows = self._read(
            "SELECT id, kind, path, active, created_at FROM demonstrations WHERE kind = ? AND active = 1 "
            "ORDER BY id DESC",
            (kind,),
        )
        return [self._demo_record(r) for r in rows]

    def active_demonstration(self, kind: str) -> DemonstrationRecord | None:
        """The newest active demonstration of the kind, or None if none is active."""
        active = self.active_demonstrations(kind)
        return active[0] if active else None

    def demonstrations(self, kind: str | None = None) -> list[DemonstrationRecord]:
        """Registered demonstrations (of one kind, or all), oldest first."""
        if kind is not None:
            _check_choice(kind, TASK_KINDS, "demonstration kind")
        rows = self._read(
            "SELECT id, kind, path, active, created_at FROM demonstrations "
            "WHERE ? IS NULL OR kind = ? ORDER BY id",
            (kind, kind),
        )
        return [self._demo_record(r) for r in rows]

    @staticmethod
    def _demo_record(row: tuple) -> DemonstrationRecord:
        i, kind, path, active, created_at = row
        return DemonstrationRecord(i, kind, path, bool(active), created_at)

    # -- tasks --

    def begin_task(self, panel_id: str, slot_id: SlotId, kind: str, demonstration_id: int | None) -> int:
        """Write a task's intent (status ``intent``) and COMMIT it; only then may the
        robot move. Refused (:class:`StoreError`) unless the slot is in the state the
        kind needs (``empty`` for a transplant, ``planted`` for a harvest) with no open
        task, and the demonstration (if given) exists and is of the same kind.
        Returns the task id."""
        slot_id = _check_slot_id(slot_id)
        _check_choice(kind, TASK_KINDS, "task kind")
        if demonstration_id is not None:
            _check_id(demonstration_id, "demonstration id")
        with self._transaction() as conn:
            self._panel_row(conn, panel_id)
            refusal = self._refusal(conn, panel_id, slot_id, kind)
            if refusal:
                raise StoreError(f"cannot begin a {kind}: {refusal}")
            if demonstration_id is not None:
                row = conn.execute("SELECT kind FROM demonstrations WHERE id = ?", (demonstration_id,)).fetchone()
                if row is None:
                    raise StoreError(f"unknown demonstration {demonstration_id}")
                if row[0] != kind:
                    raise StoreError(f"demonstration {demonstration_id} is a {row[0]}, not a {kind}")
            cur = conn.execute(
                "INSERT INTO tasks (panel_id, tube, slot, kind, demonstration_id, status, intent_at) "
                "VALUES (?, ?, ?, ?, ?, ?, ?)",
                (panel_id, *slot_id, kind, demonstration_id, STATUS_INTENT, self._clock()),
            )
            return _inserted_id(cur)

    def task_running(self, task_id: int) -> None:
        """Mark a task in ``intent`` as ``running`` (the motion has started)."""
        with self._transaction() as conn:
            status = self._task_row(conn, task_id)[5]
            if status != STATUS_INTENT:
                raise StoreError(f"task {task_id} is {status!r}; only an 'intent' task can start running")
            conn.execute("UPDATE tasks SET status = ? WHERE id = ?", (STATUS_RUNNING, task_id))

    def finish_task(
        self,
        task_id: int,
        succeeded: bool,
        reason: str,
        metrics: dict[str, Any],
        captures: Sequence[str | os.PathLike],
        *,
        pose: pin.SE3 | None = None,
        slot_unknown: bool = False,
        attention: str | None = None,
        observation: dict[str, Any] | None = None,
    ) -> None:
        """Write a task's outcome and its slot's new state in one transaction.

        A successful transplant leaves the slot ``planted`` (with ``pose``, the slot pose
        the task used, or the slot's stored pose if None); a successful harvest leaves it
        ``harvested``. A failed task leaves the slot as it was, unless ``slot_unknown``
        says the failure left the slot's state unknown (e.g. a reflex mid-insertion);
        then the slot becomes ``unknown`` and is never retried blindly; or unless
        ``attention`` says why the farmer must look at it (an outcome seen to fail):
        then it becomes ``needs_attention`` with that note. ``observation``: what was
        observed of the outcome (JSON-serialisable), kept with the task.

        ``metrics`` (times per phase etc.) must be a JSON-serialisable dict with finite
        numbers; ``captures`` the paths of the task's capture files."""
        _check_id(task_id, "task id")
        if not isinstance(succeeded, bool):
            raise DataError(f"succeeded must be True or False, got {succeeded!r}")
        if not isinstance(reason, str):
            raise DataError(f"task outcome reason must be a string, got {reason!r}")
        if not isinstance(metrics, dict):
            raise DataError(f"task metrics must be a dict, got {type(metrics).__name__}")
        metrics_json = _to_json(metrics, f"metrics of task {task_id}")
        if isinstance(captures, (str, bytes)) or not isinstance(captures, Sequence):
            raise DataError(f"task captures must be a list of file paths, got {captures!r}")
        try:
            capture_paths = [_check_text(os.fspath(c), "capture path") for c in captures]
        except TypeError:
            raise DataError(f"task captures must be file paths, got {captures!r}") from None
        pose_json = _pose_json(pose, f"pose used by task {task_id}")
        if attention is not None:
            _check_text(attention, "attention note")
        observation_json = None if observation is None else _to_json(observation, f"observation of task {task_id}")
        with self._transaction() as conn:
            row = self._task_row(conn, task_id)
            _, panel_id, tube, slot, kind, status = row[:6]
            if status not in OPEN_STATUSES:
                raise StoreError(f"task {task_id} is already finished ({status!r})")
            conn.execute(
                "UPDATE tasks SET status = ?, finished_at = ?, outcome_reason = ?, "
                "metrics_json = ?, captures_json = ?, observation_json = ? WHERE id = ?",
                (STATUS_SUCCEEDED if succeeded else STATUS_FAILED, self._clock(), reason,
                 metrics_json, json.dumps(capture_paths), observation_json, task_id),
            )
            if not succeeded and not slot_unknown and attention is None:
                return
            old_pose, old_quality = conn.execute(
                "SELECT pose_json, quality FROM slots WHERE panel_id = ? AND tube = ? AND slot = ?",
                (panel_id, tube, slot),
            ).fetchone()
            if succeeded:
                new_state, note = SUCCESS_SLOT_STATE[kind], None
            elif slot_unknown:
                new_state, note = SLOT_UNKNOWN, reason
            else:
                new_state, note = SLOT_NEEDS_ATTENTION, attention
            self._write_slot(conn, panel_id, (tube, slot), new_state,
                             pose_json if pose_json is not None else old_pose, old_quality, task_id, note)

    def recover_interrupted(self) -> list[TaskRecord]:
        """Call once at start-up, before any task begins: every task still ``intent`` or
        ``running`` (the previous run died mid-task) becomes ``unknown``, its slot becomes
        ``unknown`` (pose kept), and an :data:`EVENT_TASK_INTERRUPTED` event is logged for
        each, in one transaction. Returns the tasks as they now stand, for the report."""
        with self._transaction() as conn:
            rows = conn.execute(
                f"SELECT id, panel_id, tube, slot, status FROM tasks "
                f"WHERE status IN ({', '.join('?' * len(OPEN_STATUSES))}) ORDER BY id",
                OPEN_STATUSES,
            ).fetchall()
            now = self._clock()
            for task_id, panel_id, tube, slot, status in rows:
                reason = INTERRUPTED_REASON.format(status=status)
                conn.execute(
                    "UPDATE tasks SET status = ?, finished_at = ?, outcome_reason = ? WHERE id = ?",
                    (STATUS_UNKNOWN, now, reason, task_id),
                )
                old_pose, old_quality = conn.execute(
                    "SELECT pose_json, quality FROM slots WHERE panel_id = ? AND tube = ? AND slot = ?",
                    (panel_id, tube, slot),
                ).fetchone()
                self._write_slot(conn, panel_id, (tube, slot), SLOT_UNKNOWN, old_pose, old_quality, task_id,
                                 reason)
                payload = {"task_id": task_id, "panel_id": panel_id, "slot": [tube, slot],
                           "was": status, "reason": reason}
                conn.execute(
                    "INSERT INTO events (at, kind, payload_json) VALUES (?, ?, ?)",
                    (now, EVENT_TASK_INTERRUPTED, json.dumps(payload)),
                )
            recovered = [self._task_record(self._task_row(conn, r[0])) for r in rows]
        return recovered

    _TASK_COLUMNS = ("id, panel_id, tube, slot, kind, status, demonstration_id, intent_at, "
                     "finished_at, outcome_reason, metrics_json, captures_json, observation_json")

    def _task_row(self, conn: sqlite3.Connection, task_id: int) -> tuple:
        _check_id(task_id, "task id")
        row = conn.execute(f"SELECT {self._TASK_COLUMNS} FROM tasks WHERE id = ?", (task_id,)).fetchone()
        if row is None:
            raise StoreError(f"unknown task {task_id}")
        return row

    @staticmethod
    def _task_record(row: tuple) -> TaskRecord:
        (i, panel_id, tube, slot, kind, status, demo_id, intent_at, finished_at, reason,
         metrics_json, captures_json, observation_json) = row
        return TaskRecord(
            id=i, panel_id=panel_id, slot_id=(tube, slot), kind=kind, demonstration_id=demo_id,
            status=status, intent_at=intent_at, finished_at=finished_at, outcome_reason=reason,
            metrics=json.loads(metrics_json) if metrics_json else {},
            captures=json.loads(captures_json) if captures_json else [],
            observation=json.loads(observation_json) if observation_json else None,
        )

    def task(self, task_id: int) -> TaskRecord | None:
        """The task's record, or None if unknown."""
        _check_id(task_id, "task id")
        rows = self._read(f"SELECT {self._TASK_COLUMNS} FROM tasks WHERE id = ?", (task_id,))
        return self._task_record(rows[0]) if rows else None

    def tasks(self, panel_id: str | None = None) -> list[TaskRecord]:
        """Tasks (of one panel, or all), oldest first."""
        rows = self._read(
            f"SELECT {self._TASK_COLUMNS} FROM tasks WHERE ? IS NULL OR panel_id = ? ORDER BY id",
            (panel_id, panel_id),
        )
        return [self._task_record(r) for r in rows]

    # -- workstation values --

    def value(self, key: str, default: Any = None) -> Any:
        """The stored value of ``key`` (JSON), or ``default`` if never set."""
        _check_text(key, "value key")
        rows = self._read("SELECT value_json FROM workstation_values WHERE key = ?", (key,))
        return json.loads(rows[0][0]) if rows else default

    def set_value(self, key: str, value: Any) -> None:
        """Store ``value`` (JSON-serialisable) under ``key``, committed."""
        _check_text(key, "value key")
        value_json = _to_json(value, f"value of {key!r}")
        with self._transaction() as conn:
            conn.execute(
                "INSERT INTO workstation_values (key, value_json, updated_at) VALUES (?, ?, ?) "
                "ON CONFLICT (key) DO UPDATE SET value_json = excluded.value_json, updated_at = excluded.updated_at",
                (key, value_json, self._clock()))

    # -- events --

    def log_event(self, kind: str, payload: Any = None) -> int:
        """Append an event; ``payload`` must be JSON-serialisable. Returns its id."""
        _check_text(kind, "event kind")
        payload_json = _to_json(payload, f"payload of event {kind!r}")
        with self._transaction() as conn:
            cur = conn.execute(
                "INSERT INTO events (at, kind, payload_json) VALUES (?, ?, ?)",
                (self._clock(), kind, payload_json),
            )
            return _inserted_id(cur)

    def events(self, since_id: int = 0) -> list[EventRecord]:
        """Events with an id greater than ``since_id``, oldest first."""
        _check_id(since_id, "since_id")
        rows = self._read(
            "SELECT id, at, kind, payload_json FROM events WHERE id > ? ORDER BY id", (since_id,)
        )
        return [EventRecord(i, at, kind, json.loads(p)) for i, at, kind, p in rows]
