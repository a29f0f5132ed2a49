"""The read-only commands of the store: the demonstrations, the task history and a task's
evidence pictures, as the dashboard (``cvfd web``) and ``cvfd job`` show them.

Each function takes the open :class:`~cvfd.daemon.store.Store` and returns the reply's
fields (JSON-ready: Unix seconds, durations in s). Quick: a few rows and at most
:data:`MAX_EVIDENCE_IMAGES` small JPEG files read, because they answer on the bus's thread.
"""

from __future__ import annotations

import base64
import time
from pathlib import Path

from cvfd.daemon.store import Store
from cvfd.daemon.store_schema import STATUS_SUCCEEDED
from cvfd.daemon.store_records import DemonstrationRecord, TaskRecord
from cvfd.errors import DataError
from cvfd.perception.captures import evidence_role

#: Most pictures one ``task_evidence`` reply carries, and the largest file sent (bytes):
#: the daemon writes them at most 640 px wide (tens of kB), so these only bound a reply.
MAX_EVIDENCE_IMAGES = 6
MAX_EVIDENCE_BYTES = 512 * 1024
#: The task metrics a history row carries (seconds; the rest is in ``cvfd job`` of the task).
HISTORY_METRICS = ("cycle_s", "view_motion_s", "planning_s", "motion_s", "gripper_s", "observe_s")


def demonstration_row(record: DemonstrationRecord) -> dict:
    """One demonstration: ``demonstration_id``, ``kind``, ``active``, ``created_at`` (Unix s:
    when it was registered, i.e. taught), ``file`` (its name in the daemon's data folder)."""
    return {
        "demonstration_id": record.id,
        "kind": record.kind,
        "active": record.active,
        "created_at": record.created_at,
        "file": Path(record.path).name,
    }


def demonstrations(store: Store) -> dict:
    """``demonstrations``: every registered one, the newest first."""
    return {"demonstrations": [demonstration_row(r) for r in reversed(store.demonstrations())]}


def task_row(record: TaskRecord) -> dict:
    """One task of the history: ids, slot, kind, ``status``, the observed ``verdict`` (or
    None), ``reason``, its start and end (Unix s), :data:`HISTORY_METRICS` and how many
    evidence pictures it has."""
    observation = record.observation or {}
    return {
        "task_id": record.id,
        "panel_id": record.panel_id,
        "slot": list(record.slot_id),
        "kind": record.kind,
        "status": record.status,
        "verdict": observation.get("verdict"),
        "reason": record.outcome_reason,
        "demonstration_id": record.demonstration_id,
        "started_at": record.intent_at,
        "finished_at": record.finished_at,
        "metrics": {k: record.metrics[k] for k in HISTORY_METRICS if isinstance(record.metrics.get(k), (int, float))},
        "evidence": sum(evidence_role(p) is not None for p in record.captures),
    }


def tasks(store: Store, limit: int, panel_id: str | None = None, now: float | None = None) -> dict:
    """``tasks``: the ``limit`` newest tasks (of one panel, or all), the newest first, and
    ``throughput``: the tasks (of all panels) seen to succeed and those finished since the
    daemon's local midnight, and those seen to succeed in the last hour."""
    now = time.time() if now is None else now
    midnight = time.mktime(time.localtime(now)[:3] + (0, 0, 0, 0, 0, -1))
    today, last_hour = store.finished_since(midnight), store.finished_since(now - 3600)
    return {
        "tasks": [task_row(r) for r in store.recent_tasks(limit, panel_id)],
        "throughput": {
            "today_succeeded": today.get(STATUS_SUCCEEDED, 0),
            "today_finished": sum(today.values()),
            "last_hour_succeeded": last_hour.get(STATUS_SUCCEEDED, 0),
        },
    }


def task_evidence(store: Store, task_id: int) -> dict:
    """``task_evidence``: the task's evidence pictures as ``images``: ``[{"role", "file",
    "media_type", "data_base64"}]`` in the order taken (``fit`` before the motion,
    ``after`` for each look after it); ``missing``: files the record names that are gone
    from disk. A :class:`DataError` for an unknown task."""
    record = store.task(task_id)
    if record is None:
        raise DataError(f"unknown task {task_id}")
    images, missing = [], []
    for name in [p for p in record.captures if evidence_role(p) is not None][:MAX_EVIDENCE_IMAGES]:
        path = Path(name)
        try:
            if path.stat().st_size > MAX_EVIDENCE_BYTES:
                missing.append(path.name)
                continue
            data = path.read_bytes()
        except OSError:
            missing.append(path.name)
            continue
        images.append(
            {
                "role": evidence_role(path),
                "file": path.name,
                "media_type": "image/jpeg",
                "data_base64": base64.b64encode(data).decode("ascii"),
            }
        )
    return {
        "task_id": task_id,
        "panel_id": record.panel_id,
        "slot": list(record.slot_id),
        "images": images,
        "missing": missing,
    }
