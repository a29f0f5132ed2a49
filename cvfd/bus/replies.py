"""The daemon's success replies, command by command, as JSON Schema fragments.

:data:`REPLIES` names, for every command, the fields of its ``{"ok": true, ...}`` reply
(every one listed is sent; a reply may carry more, e.g. ``payload_problem`` of an
e-stop, which :data:`OPTIONAL` lists). :func:`cvfd.bus.protocol.json_schema` puts them
under each command's ``reply``, and ``tests/test_protocol_replies.py`` sends every command
to a running daemon and validates what comes back against them, so that the schema a
gateway is written against is the one the daemon keeps. Units: SI, times Unix s.
"""

from __future__ import annotations

from typing import Any

_STR = {"type": "string"}
_INT = {"type": "integer"}
_NUM = {"type": "number"}
_BOOL = {"type": "boolean"}
_TIME = {"type": ["number", "null"], "description": "Unix s"}
_SLOT = {"type": "array", "items": {"type": "integer", "minimum": 0}, "minItems": 2, "maxItems": 2}
_STATE = {"type": "string", "description": "a leaf state of docs/state-machine.md"}
_NOTE = {"type": "string"}
_SLOT_STATE = {"enum": ["empty", "planted", "harvested", "unknown", "needs_attention"]}
_NULLABLE_STR = {"type": ["string", "null"]}


def _object(props: dict[str, Any], optional: tuple[str, ...] = ()) -> dict:
    return {"type": "object", "properties": props, "required": [k for k in props if k not in optional]}


_DEMONSTRATION = {
    "demonstration_id": _INT,
    "kind": {"enum": ["transplant", "harvest"]},
    "active": _BOOL,
    "created_at": _NUM,
    "file": _STR,
}
_TASK = _object(
    {
        "task_id": _INT,
        "panel_id": _STR,
        "slot": _SLOT,
        "kind": {"enum": ["transplant", "harvest"]},
        "status": {"enum": ["intent", "running", "succeeded", "failed", "unknown"]},
        "verdict": _NULLABLE_STR,
        "reason": _NULLABLE_STR,
        "demonstration_id": {"type": ["integer", "null"]},
        "started_at": _NUM,
        "finished_at": _TIME,
        "metrics": {"type": "object", "additionalProperties": _NUM, "description": "seconds"},
        "evidence": _INT,
    }
)
_DEVICE = {"type": "object", "properties": {"ok": _BOOL}, "required": ["ok"]}
_STATE_NOTE = {"state": _STATE, "note": _NOTE}

#: Command -> the fields of its success reply (beside ``ok``).
REPLIES: dict[str, dict[str, Any]] = {
    "panel_arrival": {
        "state": _STATE,
        "panel_id": _STR,
        "job": {"enum": ["transplant", "harvest"]},
        "slots": {"type": "array", "items": _SLOT, "description": "the slots the job works on, in order"},
        "excluded": {"type": "object", "additionalProperties": _STR, "description": '{"tube,slot": reason}'},
        "demonstration_id": _INT,
        "demonstration_ids": {"type": "array", "items": _INT},
    },
    "pause": _STATE_NOTE,
    "resume": _STATE_NOTE,
    "abort": _STATE_NOTE,
    "reset": _STATE_NOTE,
    "recover": _STATE_NOTE,
    "estop": {**_STATE_NOTE, "reason": _NULLABLE_STR, "payload_problem": _STR},
    "tray_refilled": {"pods": _INT},
    "teach_start": _STATE_NOTE,
    "teach_stop": {"note": _NOTE},
    "status": {
        "status": _object(
            {
                "workstation": _STR,
                "state": _STATE,
                "since": _NUM,
                "panel": _NULLABLE_STR,
                "job": _NULLABLE_STR,
                "slot": {"oneOf": [_SLOT, {"type": "null"}]},
                "progress": {"type": ["object", "null"]},
                "alerts": {"type": "array", "items": _STR},
                "needs_attention": _INT,
                "time": _NUM,
                "seq": _INT,
            }
        )
    },
    "health": {"robot": _DEVICE, "camera": _DEVICE, "store": _DEVICE, "worker_alive": _BOOL, "state": _STATE},
    "slot_registry": {
        "panel_id": _STR,
        "spec": _STR,
        "slots": {
            "type": "array",
            "items": _object(
                {
                    "slot": _SLOT,
                    "state": _SLOT_STATE,
                    "quality": {"type": ["number", "null"]},
                    "updated_at": _TIME,
                    "note": _NULLABLE_STR,
                    "pose": {"type": ["object", "array", "null"], "description": "the slot pose in the base frame"},
                }
            ),
        },
    },
    "slot_clear": {"panel_id": _STR, "slot": _SLOT, "state": _SLOT_STATE, "note": _NULLABLE_STR},
    "demonstrations": {"demonstrations": {"type": "array", "items": _object(_DEMONSTRATION)}},
    "demonstration_activate": {**_DEMONSTRATION, "active_ids": {"type": "array", "items": _INT}},
    "tasks": {
        "tasks": {"type": "array", "items": _TASK},
        "throughput": _object({"today_succeeded": _INT, "today_finished": _INT, "last_hour_succeeded": _INT}),
    },
    "task_evidence": {
        "task_id": _INT,
        "panel_id": _STR,
        "slot": _SLOT,
        "images": {
            "type": "array",
            "items": _object(
                {
                    "role": {"enum": ["fit", "after"]},
                    "file": _STR,
                    "media_type": {"const": "image/jpeg"},
                    "data_base64": {"type": "string", "contentEncoding": "base64"},
                }
            ),
        },
        "missing": {"type": "array", "items": _STR},
    },
}
#: Reply fields sent only sometimes.
OPTIONAL = {"estop": ("payload_problem",)}


def reply_schema(name: str) -> dict:
    """The JSON Schema of command ``name``'s success reply."""
    fields = REPLIES[name]
    props = {"ok": {"const": True}, **fields}
    return _object(props, OPTIONAL.get(name, ()))
