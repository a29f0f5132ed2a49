"""The store's demonstration and task operations (:class:`TaskStore`, a layer of
:class:`cvfd.daemon.store.Store` above its slots): demonstrations are registered and made
active; a robot task is begun (its intent committed before the robot moves), marked
running, and finished with its slot's new state in one transaction; and at start-up the
tasks a crash left open are recovered as ``unknown`` (the protocol in
:mod:`cvfd.daemon.store`).
"""

from __future__ import annotations

import json
import os
import sqlite3
from collections.abc import Sequence
from typing import Any

import pinocchio as pin

from cvfd.errors import DataError
from cvfd.cell.panel import SlotId
from cvfd.daemon.store_connection import StoreError
from cvfd.daemon.store_records import (
    DemonstrationRecord,
    TaskRecord,
    _check_choice,
    _check_id,
    _check_slot_id,
    _check_text,
    _inserted_id,
    _pose_json,
    _to_json,
)
from cvfd.daemon.store_schema import (
    EVENT_TASK_INTERRUPTED,
    INTERRUPTED_REASON,
    OPEN_STATUSES,
    SLOT_NEEDS_ATTENTION,
    SLOT_UNKNOWN,
    STATUS_FAILED,
    STATUS_INTENT,
    STATUS_RUNNING,
    STATUS_SUCCEEDED,
    STATUS_UNKNOWN,
    SUCCESS_SLOT_STATE,
    TASK_KINDS,
)
from cvfd.daemon.store_slots import SlotStore


class TaskStore(SlotStore):
    """Demonstrations and robot tasks; see :class:`cvfd.daemon.store.Store`."""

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
            "SELECT id, kind, path, active, created_at FROM demonstrations WHERE ? IS NULL OR kind = ? ORDER BY id",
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
                (
                    STATUS_SUCCEEDED if succeeded else STATUS_FAILED,
                    self._clock(),
                    reason,
                    metrics_json,
                    json.dumps(capture_paths),
                    observation_json,
                    task_id,
                ),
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
            self._write_slot(
                conn,
                panel_id,
                (tube, slot),
                new_state,
                pose_json if pose_json is not None else old_pose,
                old_quality,
                task_id,
                note,
            )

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
                self._write_slot(conn, panel_id, (tube, slot), SLOT_UNKNOWN, old_pose, old_quality, task_id, reason)
                payload = {
                    "task_id": task_id,
                    "panel_id": panel_id,
                    "slot": [tube, slot],
                    "was": status,
                    "reason": reason,
                }
                conn.execute(
                    "INSERT INTO events (at, kind, payload_json) VALUES (?, ?, ?)",
                    (now, EVENT_TASK_INTERRUPTED, json.dumps(payload)),
                )
            recovered = [self._task_record(self._task_row(conn, r[0])) for r in rows]
        return recovered

    _TASK_COLUMNS = (
        "id, panel_id, tube, slot, kind, status, demonstration_id, intent_at, "
        "finished_at, outcome_reason, metrics_json, captures_json, observation_json"
    )

    def _task_row(self, conn: sqlite3.Connection, task_id: int) -> tuple:
        _check_id(task_id, "task id")
        row = conn.execute(f"SELECT {self._TASK_COLUMNS} FROM tasks WHERE id = ?", (task_id,)).fetchone()
        if row is None:
            raise StoreError(f"unknown task {task_id}")
        return row

    @staticmethod
    def _task_record(row: tuple) -> TaskRecord:
        (
            i,
            panel_id,
            tube,
            slot,
            kind,
            status,
            demo_id,
            intent_at,
            finished_at,
            reason,
            metrics_json,
            captures_json,
            observation_json,
        ) = row
        return TaskRecord(
            id=i,
            panel_id=panel_id,
            slot_id=(tube, slot),
            kind=kind,
            demonstration_id=demo_id,
            status=status,
            intent_at=intent_at,
            finished_at=finished_at,
            outcome_reason=reason,
            metrics=json.loads(metrics_json) if metrics_json else {},
            captures=json.loads(captures_json) if captures_json else [],
            observation=json.loads(observation_json) if observation_json else None,
        )

    def task(self, task_id: int) -> TaskRecord | None:
        """The task's record, or None if unknown."""
        _check_id(task_id, "task id")
        rows = self._read(f"SELECT {self._TASK_COLUMNS} FROM tasks WHERE id = ?", (task_id,))
        return self._task_record(rows[0]) if rows else None

    def finished_since(self, since: float) -> dict[str, int]:
        """How many tasks finished at or after ``since`` (Unix s), per status."""
        rows = self._read("SELECT status, COUNT(*) FROM tasks WHERE finished_at >= ? GROUP BY status", (since,))
        return {status: int(n) for status, n in rows}

    def recent_tasks(self, limit: int, panel_id: str | None = None) -> list[TaskRecord]:
        """The ``limit`` newest tasks (of one panel, or all), the newest first."""
        _check_id(limit, "task limit")
        rows = self._read(
            f"SELECT {self._TASK_COLUMNS} FROM tasks WHERE ? IS NULL OR panel_id = ? ORDER BY id DESC LIMIT ?",
            (panel_id, panel_id, limit),
        )
        return [self._task_record(r) for r in rows]

    def tasks(self, panel_id: str | None = None) -> list[TaskRecord]:
        """Tasks (of one panel, or all), oldest first."""
        rows = self._read(
            f"SELECT {self._TASK_COLUMNS} FROM tasks WHERE ? IS NULL OR panel_id = ? ORDER BY id",
            (panel_id, panel_id),
        )
        return [self._task_record(r) for r in rows]
