"""What the store hands out and takes in: the frozen record dataclasses its queries
return, and the checks and conversions at its boundary. A ``_check_*`` helper raises
:class:`cvfd.errors.DataError` for a malformed argument, before anything is written;
poses cross into the database as JSON ``{"position": [...], "quaternion": [...]}`` and
other values as strict JSON (finite numbers only).
"""

from __future__ import annotations

import json
import math
import sqlite3
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import pinocchio as pin

from cvfd.errors import DataError
from cvfd.cell.panel import SlotId
from cvfd.screw.se3 import pose_from_matrix, pose_from_xyz_quat, pose_to_json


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
