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

The store is split by concern; this module holds :class:`Store` (opening, migrating,
workstation values, events) and re-exports, for its callers, what the others define:
:mod:`cvfd.daemon.store_schema` (vocabulary, schema), :mod:`cvfd.daemon.store_records`
(records, boundary checks), :mod:`cvfd.daemon.store_connection` (:class:`StoreError`,
transactions), :mod:`cvfd.daemon.store_slots` (panels, slots) and
:mod:`cvfd.daemon.store_tasks` (demonstrations, tasks).
"""

from __future__ import annotations

import json
import os
import sqlite3
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cvfd.daemon.store_connection import StoreError
from cvfd.daemon.store_records import (
    DemonstrationRecord,
    EventRecord,
    PanelRecord,
    SlotHistoryRecord,
    SlotRecord,
    TaskRecord,
    _check_id,
    _check_text,
    _inserted_id,
    _to_json,
)
from cvfd.daemon.store_schema import (
    CLEARABLE_STATES,
    CLEARED_STATES,
    EVENT_SLOT_CLEARED,
    EVENT_TASK_INTERRUPTED,
    INTERRUPTED_REASON,
    MIGRATIONS,
    OPEN_STATUSES,
    REQUIRED_SLOT_STATE,
    SCHEMA_VERSION,
    SLOT_EMPTY,
    SLOT_HARVESTED,
    SLOT_NEEDS_ATTENTION,
    SLOT_PLANTED,
    SLOT_STATES,
    SLOT_UNKNOWN,
    STATUS_FAILED,
    STATUS_INTENT,
    STATUS_RUNNING,
    STATUS_SUCCEEDED,
    STATUS_UNKNOWN,
    SUCCESS_SLOT_STATE,
    TASK_KINDS,
    TASK_STATUSES,
)
from cvfd.daemon.store_tasks import TaskStore

__all__ = [
    "BUSY_TIMEOUT_S",
    "CLEARABLE_STATES",
    "CLEARED_STATES",
    "DemonstrationRecord",
    "EVENT_SLOT_CLEARED",
    "EVENT_TASK_INTERRUPTED",
    "EventRecord",
    "INTERRUPTED_REASON",
    "MIGRATIONS",
    "OPEN_STATUSES",
    "PanelRecord",
    "REQUIRED_SLOT_STATE",
    "SCHEMA_VERSION",
    "SLOT_EMPTY",
    "SLOT_HARVESTED",
    "SLOT_NEEDS_ATTENTION",
    "SLOT_PLANTED",
    "SLOT_STATES",
    "SLOT_UNKNOWN",
    "STATUS_FAILED",
    "STATUS_INTENT",
    "STATUS_RUNNING",
    "STATUS_SUCCEEDED",
    "STATUS_UNKNOWN",
    "SUCCESS_SLOT_STATE",
    "SlotHistoryRecord",
    "SlotRecord",
    "Store",
    "StoreError",
    "TASK_KINDS",
    "TASK_STATUSES",
    "TaskRecord",
]

#: SQLite result codes meaning the file is not a (sound) database: SQLITE_CORRUPT, SQLITE_NOTADB.
_CORRUPT_ERROR_CODES = (11, 26)

#: How long a write waits for another connection's lock before failing (s).
BUSY_TIMEOUT_S = 10.0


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


class Store(TaskStore):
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

    def __init__(self, path: str | os.PathLike, clock: Callable[[], float] = time.time, check_same_thread: bool = True):
        """``check_same_thread=False`` lets other threads use the connection; the caller
        must then serialise every call (one lock around the store)."""
        self.path = Path(path)
        self._clock = clock
        self._conn: sqlite3.Connection | None = None
        try:
            conn = sqlite3.connect(
                self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None, check_same_thread=check_same_thread
            )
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
                raise StoreError(
                    f"the store {self.path}: migrating to schema {SCHEMA_VERSION} would break "
                    f"{len(broken)} reference(s) (e.g. {broken[0]}); nothing was changed"
                )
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
                (key, value_json, self._clock()),
            )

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
        rows = self._read("SELECT id, at, kind, payload_json FROM events WHERE id > ? ORDER BY id", (since_id,))
        return [EventRecord(i, at, kind, json.loads(p)) for i, at, kind, p in rows]
