"""The store's panel and slot operations (:class:`SlotStore`, a layer of
:class:`cvfd.daemon.store.Store`): panels arrive, are registered and leave; each slot has a
state, an estimated pose and an append-only history; a slot that needs attention is
cleared by the farmer; and the rule of which task may begin on which slot
(:meth:`SlotStore.can_transplant`, :meth:`SlotStore.can_harvest`) lives here.
"""

from __future__ import annotations

import json
import sqlite3

import pinocchio as pin

from cvfd.skill.demonstration import TaskKind
from cvfd.cell.panel import SlotId
from cvfd.daemon.store_connection import StoreConnection, StoreError
from cvfd.daemon.store_records import (
    PanelRecord,
    SlotHistoryRecord,
    SlotRecord,
    _check_choice,
    _check_id,
    _check_quality,
    _check_slot_id,
    _check_text,
    _pose_from_json,
    _pose_json,
)
from cvfd.daemon.store_schema import (
    CLEARABLE_STATES,
    CLEARED_STATES,
    EVENT_SLOT_CLEARED,
    OPEN_STATUSES,
    REQUIRED_SLOT_STATE,
    SLOT_NEEDS_ATTENTION,
    SLOT_STATES,
)


class SlotStore(StoreConnection):
    """Panels and their slots; see :class:`cvfd.daemon.store.Store`."""

    # -- panels --

    def add_panel(self, panel_id: str, spec_name: str) -> None:
        """Record a panel's arrival; ``spec_name`` names its :class:`cvfd.cell.panel.PanelSpec`.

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
                conn.execute(
                    "INSERT INTO panels (id, spec_name, arrived_at) VALUES (?, ?, ?)",
                    (panel_id, spec_name, self._clock()),
                )
                return True
            if row[0] != spec_name:
                raise StoreError(
                    f"panel {panel_id!r} is known with spec {row[0]!r}, not {spec_name!r}: "
                    "a different panel needs its own id"
                )
            conn.execute("UPDATE panels SET arrived_at = ?, released_at = NULL WHERE id = ?", (self._clock(), panel_id))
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
        return PanelRecord(
            id_,
            spec_name,
            arrived_at,
            released_at,
            pose=_pose_from_json(pose_json, f"registered pose of panel {panel_id}"),
        )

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

    def _write_slot(
        self,
        conn: sqlite3.Connection,
        panel_id: str,
        slot_id: SlotId,
        state: str,
        pose_json: str | None,
        quality: float | None,
        task_id: int | None,
        note: str | None = None,
    ) -> None:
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
        rows = self._read(
            f"SELECT {self._SLOT_COLUMNS} FROM slots WHERE state = ? ORDER BY panel_id, tube, slot",
            (SLOT_NEEDS_ATTENTION,),
        )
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
            row = conn.execute(
                "SELECT state, pose_json, quality, note FROM slots WHERE panel_id = ? AND tube = ? AND slot = ?",
                (panel_id, *slot_id),
            ).fetchone()
            if row is None:
                raise StoreError(f"slot {list(slot_id)} of panel {panel_id!r} is not in the store")
            if row[0] not in CLEARABLE_STATES:
                raise StoreError(
                    f"slot {list(slot_id)} of panel {panel_id!r} is {row[0]!r}: only a slot that "
                    f"{' or '.join(repr(s) for s in CLEARABLE_STATES)} is cleared"
                )
            open_task = self._open_task(conn, panel_id, slot_id)
            if open_task is not None:
                raise StoreError(f"slot {list(slot_id)} of panel {panel_id!r} has open task {open_task}")
            self._write_slot(conn, panel_id, slot_id, state, row[1], row[2], None, note)
            payload = {
                "panel_id": panel_id,
                "slot": list(slot_id),
                "was": row[0],
                "state": state,
                "note": note,
                "reason_was": row[3],
            }
            conn.execute(
                "INSERT INTO events (at, kind, payload_json) VALUES (?, ?, ?)",
                (self._clock(), EVENT_SLOT_CLEARED, json.dumps(payload)),
            )
            record = conn.execute(
                f"SELECT {self._SLOT_COLUMNS} FROM slots WHERE panel_id = ? AND tube = ? AND slot = ?",
                (panel_id, *slot_id),
            ).fetchone()
        return self._slot_record(record)

    def can_transplant(self, panel_id: str, slot_id: SlotId) -> bool:
        """True only for an ``empty`` slot with no open task: never plant twice, never
        retry an ``unknown`` slot blindly."""
        return self._can(panel_id, slot_id, TaskKind.TRANSPLANT)

    def can_harvest(self, panel_id: str, slot_id: SlotId) -> bool:
        """True only for a ``planted`` slot with no open task."""
        return self._can(panel_id, slot_id, TaskKind.HARVEST)

    def _can(self, panel_id: str, slot_id: SlotId, kind: str) -> bool:
        slot_id = _check_slot_id(slot_id)
        return self._refusal(self.conn, panel_id, slot_id, kind) is None

    @staticmethod
    def _open_task(conn: sqlite3.Connection, panel_id: str, slot_id: SlotId) -> int | None:
        """The id of the slot's task that was begun and not finished, or None."""
        row = conn.execute(
            f"SELECT id FROM tasks WHERE panel_id = ? AND tube = ? AND slot = ? "
            f"AND status IN ({', '.join('?' * len(OPEN_STATUSES))})",
            (panel_id, *slot_id, *OPEN_STATUSES),
        ).fetchone()
        return None if row is None else int(row[0])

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
        open_task = self._open_task(conn, panel_id, slot_id)
        if open_task is not None:
            return f"slot {slot_id} of panel {panel_id!r} already has open task {open_task}"
        return None
