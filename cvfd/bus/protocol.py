"""The daemon's bus protocol: command payloads, their validation, replies.

Commands arrive as Zenoh queries under ``<prefix>/cmd/<name>`` with a JSON object as
payload; every query gets exactly one reply: ``{"ok": true, ...}`` or
``{"ok": false, "error": {"code": ..., "message": ...}}``. Nothing a payload contains
can raise out of :func:`parse_command`: malformed, oversized, wrong-typed or
out-of-range input becomes a :class:`ProtocolError` with a code a PLC gateway can
switch on and a message a person can read. Units: SI; slots are ``[tube, slot]``
integer pairs. Identifiers are matched whole (a trailing newline is not part of the
pattern), numbers have at most :data:`MAX_NUMBER_DIGITS` digits, and ``NaN`` /
``Infinity`` are not JSON.

The e-stop is the exception: :func:`parse_estop` never refuses. Whatever an ``estop``
query carries (nothing, a reason, junk, megabytes), it is an e-stop; what was wrong with
the payload comes back as ``payload_problem`` beside the optional ``reason``.

Commands (payload fields; all others refused):

| name | fields |
| --- | --- |
| ``panel_arrival`` | ``panel_id`` (str, 1–64 of ``[A-Za-z0-9._-]``), ``spec`` (str, a panel spec name), ``job`` ("transplant" or "harvest"), ``slots`` ("all" or a list of ``[tube, slot]``, at most 1000) |
| ``estop`` | ``reason`` (optional str, at most 200 characters kept); never refused, see :func:`parse_estop` |
| ``pause``, ``resume``, ``abort``, ``reset``, ``recover``, ``tray_refilled``, ``teach_stop``, ``status``, ``health`` | none |
| ``teach_start`` | ``task`` ("transplant" or "harvest"), ``slot`` ``[tube, slot]``, ``panel_id``, ``spec`` (the daemon needs all four; the parser takes the last three as optional so that the daemon's refusal can say what is missing) |
| ``slot_registry`` | ``panel_id`` |
| ``slot_clear`` | ``panel_id``, ``slot`` ``[tube, slot]``, ``state`` ("empty", "planted" or "harvested": what the farmer found and left), ``note`` (optional str, at most 200 characters) |
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from typing import Any, Callable

from cvfd.errors import CvfdError

#: Largest accepted payload (bytes): a panel arrival with 1000 slots fits many times.
MAX_PAYLOAD_BYTES = 64 * 1024
MAX_SLOTS = 1000
MAX_INDEX = 10_000
#: Longest number accepted in a payload (digits): far above any valid field, far below
#: Python's int-conversion limit (4300 digits), so a long number is ``bad_value``.
MAX_NUMBER_DIGITS = 20
#: Matched with ``fullmatch``: ASCII letters, digits, '.', '_', '-' and nothing else.
PANEL_ID = re.compile(r"[A-Za-z0-9._-]{1,64}")
SPEC_NAME = re.compile(r"[A-Za-z0-9._-]{1,64}")
JOBS = ("transplant", "harvest")
#: What the farmer may say a mended slot now is (``slot_clear``).
CLEARED = ("empty", "planted", "harvested")
ESTOP = "estop"
#: Longest e-stop reason kept (characters); the rest is cut.
MAX_REASON_CHARS = 200
NO_FIELDS = ("pause", "resume", "abort", "reset", "recover", "tray_refilled", "teach_stop", "status", "health")


class ProtocolError(CvfdError):
    """A command that cannot be accepted; ``code`` is one of ``too_large``,
    ``not_json``, ``not_object``, ``unknown_command``, ``unknown_field``,
    ``missing_field``, ``bad_value``."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class Command:
    name: str
    args: dict[str, Any] = field(default_factory=dict)


def _fields(name: str, doc: dict, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> None:
    unknown = sorted(set(doc) - set(required) - set(optional))
    if unknown:
        raise ProtocolError(
            "unknown_field", f"{name}: unknown field(s) {unknown}; expected {list(required + optional)}"
        )
    missing = [k for k in required if k not in doc]
    if missing:
        raise ProtocolError("missing_field", f"{name}: missing field(s) {missing}")


def _string(name: str, key: str, value: Any, pattern: re.Pattern) -> str:
    if not isinstance(value, str) or not pattern.fullmatch(value):
        raise ProtocolError(
            "bad_value",
            f"{name}.{key}: expected 1-64 characters of letters, digits, '.', '_' or '-', got {str(value)[:80]!r}",
        )
    return value


def _choice(name: str, key: str, value: Any, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ProtocolError("bad_value", f"{name}.{key}: expected one of {list(choices)}, got {str(value)[:80]!r}")
    return value


def _slot(name: str, value: Any) -> tuple[int, int]:
    ok = (
        isinstance(value, list)
        and len(value) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v < MAX_INDEX for v in value)
    )
    if not ok:
        raise ProtocolError(
            "bad_value", f"{name}: a slot is [tube, slot], two integers 0..{MAX_INDEX - 1}, got {str(value)[:80]!r}"
        )
    return value[0], value[1]


def _printable(text: str) -> str:
    """``text`` with control characters (newlines too) turned into spaces, stripped."""
    return "".join(c if c.isprintable() else " " for c in text).strip()


def _parse_args(name: str, doc: dict) -> dict:
    if name in NO_FIELDS:
        _fields(name, doc, ())
        return {}
    if name == "panel_arrival":
        _fields(name, doc, ("panel_id", "spec", "job", "slots"))
        slots = doc["slots"]
        if slots == "all":
            parsed: Any = "all"
        elif isinstance(slots, list) and 0 < len(slots) <= MAX_SLOTS:
            parsed = [_slot(f"{name}.slots[{i}]", s) for i, s in enumerate(slots)]
            if len(set(parsed)) != len(parsed):
                raise ProtocolError("bad_value", f"{name}.slots: a slot is listed twice")
        else:
            raise ProtocolError("bad_value", f'{name}.slots: expected "all" or a list of 1..{MAX_SLOTS} [tube, slot]')
        return {
            "panel_id": _string(name, "panel_id", doc["panel_id"], PANEL_ID),
            "spec": _string(name, "spec", doc["spec"], SPEC_NAME),
            "job": _choice(name, "job", doc["job"], JOBS),
            "slots": parsed,
        }
    if name == "teach_start":
        _fields(name, doc, ("task",), ("slot", "panel_id", "spec"))
        args: dict[str, Any] = {"task": _choice(name, "task", doc["task"], JOBS)}
        if "slot" in doc:
            args["slot"] = _slot(f"{name}.slot", doc["slot"])
        if "panel_id" in doc:
            args["panel_id"] = _string(name, "panel_id", doc["panel_id"], PANEL_ID)
        if "spec" in doc:
            args["spec"] = _string(name, "spec", doc["spec"], SPEC_NAME)
        return args
    if name == "slot_registry":
        _fields(name, doc, ("panel_id",))
        return {"panel_id": _string(name, "panel_id", doc["panel_id"], PANEL_ID)}
    if name == "slot_clear":
        _fields(name, doc, ("panel_id", "slot", "state"), ("note",))
        args = {
            "panel_id": _string(name, "panel_id", doc["panel_id"], PANEL_ID),
            "slot": _slot(f"{name}.slot", doc["slot"]),
            "state": _choice(name, "state", doc["state"], CLEARED),
        }
        if "note" in doc:
            note = doc["note"]
            if not isinstance(note, str) or not note.strip() or len(note) > MAX_REASON_CHARS:
                raise ProtocolError("bad_value", f"{name}.note: expected 1-{MAX_REASON_CHARS} characters of text")
            args["note"] = _printable(note)
        return args
    raise ProtocolError("unknown_command", f"unknown command {name[:64]!r}; known: {sorted(COMMANDS)}")


COMMANDS = frozenset(NO_FIELDS) | {ESTOP, "panel_arrival", "teach_start", "slot_registry", "slot_clear"}


def _bounded(convert: Callable[[str], Any]) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        if len(text) > MAX_NUMBER_DIGITS + 8:  # sign, point, exponent
            raise ProtocolError(
                "bad_value",
                f"a number of {len(text)} characters; numbers in commands have at most {MAX_NUMBER_DIGITS} digits",
            )
        return convert(text)

    return parse


def _not_json_constant(text: str) -> Any:
    raise ProtocolError("bad_value", f"{text} is not a JSON number")


def _object(name: str, payload: bytes | bytearray | memoryview | None) -> dict:
    """The payload as a JSON object (empty = ``{}``), or a ProtocolError."""
    raw = bytes(payload or b"")
    if len(raw) > MAX_PAYLOAD_BYTES:
        raise ProtocolError("too_large", f"{name}: payload of {len(raw)} bytes, at most {MAX_PAYLOAD_BYTES}")
    if not raw.strip():
        return {}
    try:
        doc = json.loads(
            raw.decode("utf-8"), parse_int=_bounded(int), parse_float=_bounded(float), parse_constant=_not_json_constant
        )
    except ProtocolError as e:
        raise ProtocolError(e.code, f"{name}: {e}") from None
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise ProtocolError("not_json", f"{name}: payload is not UTF-8 JSON ({type(e).__name__})") from None
    except ValueError as e:  # any other conversion the decoder refuses
        raise ProtocolError("bad_value", f"{name}: {str(e)[:120]}") from None
    if not isinstance(doc, dict):
        raise ProtocolError("not_object", f"{name}: payload must be a JSON object, got {type(doc).__name__}")
    return doc


def parse_command(name: str, payload: bytes | bytearray | memoryview | None) -> Command:
    """The validated command ``name`` with ``payload`` (UTF-8 JSON object; empty = ``{}``).
    Raises :class:`ProtocolError` for anything else, never another exception; ``estop``
    never raises (:func:`parse_estop`)."""
    if not isinstance(name, str) or name not in COMMANDS:
        raise ProtocolError("unknown_command", f"unknown command {str(name)[:64]!r}; known: {sorted(COMMANDS)}")
    if name == ESTOP:
        return parse_estop(payload)
    return Command(name, _parse_args(name, _object(name, payload)))


def parse_estop(payload: bytes | bytearray | memoryview | None) -> Command:
    """The e-stop, whatever ``payload`` is: never raises, never refuses.

    ``args["reason"]``: the payload's ``reason`` string (control characters replaced,
    at most :data:`MAX_REASON_CHARS`), or None. ``args["payload_problem"]``: what was
    wrong with the payload (not JSON, too large, not an object, unknown fields, a reason
    that is not a string), or None. A payload over :data:`MAX_PAYLOAD_BYTES` is not
    read."""
    reason: str | None = None
    problems: list[str] = []
    try:
        doc = _object(ESTOP, payload)
    except ProtocolError as e:
        doc = {}
        problems.append(f"{e.code}: {e}")
    unknown = sorted(str(k)[:40] for k in doc if k != "reason")
    if unknown:
        problems.append(f"unknown field(s) {unknown[:10]} ignored")
    if "reason" in doc:
        value = doc["reason"]
        if isinstance(value, str):
            reason = _printable(value[:MAX_REASON_CHARS]) or None
        else:
            problems.append(f"reason must be a string, got {type(value).__name__}; ignored")
    return Command(ESTOP, {"reason": reason, "payload_problem": "; ".join(problems) or None})


def ok_reply(**fields: Any) -> bytes:
    return json.dumps({"ok": True, **fields}).encode()


def error_reply(error: ProtocolError | CvfdError) -> bytes:
    code = getattr(error, "code", type(error).__name__)
    return json.dumps({"ok": False, "error": {"code": code, "message": str(error)}}).encode()
