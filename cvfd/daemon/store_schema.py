"""What the store's database looks like: the vocabulary of slot states, task kinds and
task statuses (with the slot state each kind of task needs and leaves), and the schema as
ordered migration scripts. :data:`MIGRATIONS` is append-only: after applying the first
``n`` scripts a database's ``PRAGMA user_version`` is ``n``; :data:`SCHEMA_VERSION` is the
version this code writes. Nothing here touches a database: :class:`cvfd.daemon.store.Store`
applies the scripts.
"""

from __future__ import annotations

from cvfd.skill.demonstration import TaskKind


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

#: The kinds of robot task (and of demonstration) the store keeps.
TASK_KINDS = (TaskKind.TRANSPLANT, TaskKind.HARVEST)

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
REQUIRED_SLOT_STATE: dict[str, str] = {TaskKind.TRANSPLANT: SLOT_EMPTY, TaskKind.HARVEST: SLOT_PLANTED}
#: The slot state a successful task of each kind leaves.
SUCCESS_SLOT_STATE: dict[str, str] = {TaskKind.TRANSPLANT: SLOT_PLANTED, TaskKind.HARVEST: SLOT_HARVESTED}

#: Event kind logged by :meth:`Store.recover_interrupted` for each interrupted task.
EVENT_TASK_INTERRUPTED = "task_interrupted"
#: Event kind logged by :meth:`Store.clear_slot`.
EVENT_SLOT_CLEARED = "slot_cleared"
#: ``outcome_reason`` of a task found open at start-up.
INTERRUPTED_REASON = "interrupted: cvfd stopped while the task was {status}; slot state unknown"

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
