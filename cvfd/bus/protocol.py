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
| ``demonstrations`` | none |
| ``demonstration_activate`` | ``demonstration_id`` (int), ``alongside`` (optional bool: one more active one, not instead) |
| ``tasks`` | ``panel_id`` (optional), ``limit`` (optional int 1..500, default 50) |
| ``task_evidence`` | ``task_id`` (int) |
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
NO_FIELDS = (
    "pause",
    "resume",
    "abort",
    "reset",
    "recover",
    "tray_refilled",
    "teach_stop",
    "status",
    "health",
    "demonstrations",
)
#: Largest record id accepted (a task's, a demonstration's): JSON's exact integers.
MAX_RECORD_ID = 2**53 - 1
#: Most tasks one ``tasks`` reply lists.
MAX_TASKS_LISTED = 500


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


def _printable(text: str) -> str:
    """``text`` with control characters (newlines too) turned into spaces, stripped."""
    return "".join(c if c.isprintable() else " " for c in text).strip()


# --------------------------------------------------------------------------- field types
# Each field type checks a value (parse: the value the daemon gets, or a ProtocolError)
# and says the same as JSON Schema (schema): one definition for both.


@dataclass(frozen=True)
class Identifier:
    """A name of 1-64 ASCII letters, digits, '.', '_' or '-'."""

    pattern: re.Pattern = PANEL_ID

    def parse(self, where: str, value: Any) -> str:
        if not isinstance(value, str) or not self.pattern.fullmatch(value):
            raise ProtocolError(
                "bad_value",
                f"{where}: expected 1-64 characters of letters, digits, '.', '_' or '-', got {str(value)[:80]!r}",
            )
        return value

    def schema(self) -> dict:
        return {"type": "string", "pattern": f"^{self.pattern.pattern}$"}


@dataclass(frozen=True)
class Choice:
    """One of a few strings."""

    choices: tuple[str, ...]

    def parse(self, where: str, value: Any) -> str:
        if value not in self.choices:
            raise ProtocolError("bad_value", f"{where}: expected one of {list(self.choices)}, got {str(value)[:80]!r}")
        return value

    def schema(self) -> dict:
        return {"enum": list(self.choices)}


@dataclass(frozen=True)
class Slot:
    """``[tube, slot]``: two integers 0..MAX_INDEX - 1 (a tuple for the daemon)."""

    def parse(self, where: str, value: Any) -> tuple[int, int]:
        ok = (
            isinstance(value, list)
            and len(value) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v < MAX_INDEX for v in value)
        )
        if not ok:
            raise ProtocolError(
                "bad_value",
                f"{where}: a slot is [tube, slot], two integers 0..{MAX_INDEX - 1}, got {str(value)[:80]!r}",
            )
        return value[0], value[1]

    def schema(self) -> dict:
        index = {"type": "integer", "minimum": 0, "maximum": MAX_INDEX - 1}
        return {"type": "array", "items": index, "minItems": 2, "maxItems": 2}


@dataclass(frozen=True)
class Slots:
    """``"all"`` or a list of 1..MAX_SLOTS distinct slots."""

    def parse(self, where: str, value: Any) -> Any:
        if value == "all":
            return "all"
        if not isinstance(value, list) or not 0 < len(value) <= MAX_SLOTS:
            raise ProtocolError("bad_value", f'{where}: expected "all" or a list of 1..{MAX_SLOTS} [tube, slot]')
        parsed = [Slot().parse(f"{where}[{i}]", s) for i, s in enumerate(value)]
        if len(set(parsed)) != len(parsed):
            raise ProtocolError("bad_value", f"{where}: a slot is listed twice")
        return parsed

    def schema(self) -> dict:
        listed = {"type": "array", "items": Slot().schema(), "minItems": 1, "maxItems": MAX_SLOTS, "uniqueItems": True}
        return {"oneOf": [{"const": "all"}, listed]}


@dataclass(frozen=True)
class Text:
    """Free text of 1..MAX_REASON_CHARS characters, not only blanks (control characters
    become spaces)."""

    def parse(self, where: str, value: Any) -> str:
        if not isinstance(value, str) or not value.strip() or len(value) > MAX_REASON_CHARS:
            raise ProtocolError("bad_value", f"{where}: expected 1-{MAX_REASON_CHARS} characters of text")
        return _printable(value)

    def schema(self) -> dict:
        return {"type": "string", "minLength": 1, "maxLength": MAX_REASON_CHARS, "pattern": "\\S"}


@dataclass(frozen=True)
class Count:
    """An integer in ``[low, high]`` (not a bool, not a float)."""

    low: int
    high: int

    def parse(self, where: str, value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or not self.low <= value <= self.high:
            raise ProtocolError(
                "bad_value", f"{where}: expected an integer {self.low}..{self.high}, got {str(value)[:80]!r}"
            )
        return value

    def schema(self) -> dict:
        return {"type": "integer", "minimum": self.low, "maximum": self.high}


@dataclass(frozen=True)
class Flag:
    """``true`` or ``false``."""

    def parse(self, where: str, value: Any) -> bool:
        if not isinstance(value, bool):
            raise ProtocolError("bad_value", f"{where}: expected true or false, got {str(value)[:80]!r}")
        return value

    def schema(self) -> dict:
        return {"type": "boolean"}


Field = Identifier | Choice | Slot | Slots | Text | Count | Flag
RECORD_ID = Count(1, MAX_RECORD_ID)


@dataclass(frozen=True)
class Fields:
    """A command's payload: its required and optional fields, each with its type."""

    required: dict[str, Field] = field(default_factory=dict)
    optional: dict[str, Field] = field(default_factory=dict)


#: Every command but the e-stop (:func:`parse_estop`), with its payload: what
#: :func:`parse_command` accepts and :func:`json_schema` describes.
PAYLOADS: dict[str, Fields] = {
    **{name: Fields() for name in NO_FIELDS},
    "panel_arrival": Fields(
        {"panel_id": Identifier(PANEL_ID), "spec": Identifier(SPEC_NAME), "job": Choice(JOBS), "slots": Slots()}
    ),
    # The daemon needs all four; the last three are optional here so that its refusal
    # can say what is missing.
    "teach_start": Fields(
        {"task": Choice(JOBS)}, {"slot": Slot(), "panel_id": Identifier(PANEL_ID), "spec": Identifier(SPEC_NAME)}
    ),
    "slot_registry": Fields({"panel_id": Identifier(PANEL_ID)}),
    "slot_clear": Fields(
        {"panel_id": Identifier(PANEL_ID), "slot": Slot(), "state": Choice(CLEARED)}, {"note": Text()}
    ),
    "demonstration_activate": Fields({"demonstration_id": RECORD_ID}, {"alongside": Flag()}),
    "tasks": Fields(optional={"panel_id": Identifier(PANEL_ID), "limit": Count(1, MAX_TASKS_LISTED)}),
    "task_evidence": Fields({"task_id": RECORD_ID}),
}


def _parse_args(name: str, doc: dict) -> dict:
    if name not in PAYLOADS:
        raise ProtocolError("unknown_command", f"unknown command {name[:64]!r}; known: {sorted(COMMANDS)}")
    spec = PAYLOADS[name]
    _fields(name, doc, tuple(spec.required), tuple(spec.optional))
    every = {**spec.required, **spec.optional}
    return {key: every[key].parse(f"{name}.{key}", doc[key]) for key in every if key in doc}


COMMANDS = frozenset(PAYLOADS) | {ESTOP}
#: The codes of :class:`ProtocolError` (the ``code`` of an error reply to a bad payload).
ERROR_CODES = ("too_large", "not_json", "not_object", "unknown_command", "unknown_field", "missing_field", "bad_value")


def json_schema() -> dict:
    """The protocol as JSON Schema (draft 2020-12): each command's payload, generated from
    :data:`PAYLOADS` (the definition :func:`parse_command` validates with), the e-stop's
    (anything: never refused), each command's success reply
    (:mod:`cvfd.bus.replies`) and the two reply forms. A payload the schema accepts is one
    :func:`parse_command` accepts, and the other way round; the daemon's replies are
    validated against theirs (both tested)."""

    def payload(spec: Fields) -> dict:
        props = {key: f.schema() for key, f in {**spec.required, **spec.optional}.items()}
        return {"type": "object", "properties": props, "required": list(spec.required), "additionalProperties": False}

    from cvfd.bus.replies import reply_schema

    commands = {
        name: {"payload": payload(spec), "reply": reply_schema(name)} for name, spec in sorted(PAYLOADS.items())
    }
    commands[ESTOP] = {
        "reply": reply_schema(ESTOP),
        "payload": {
            "description": "anything: the e-stop is never refused; a reason (string) is kept, "
            "what else was wrong comes back as payload_problem",
            "type": "object",
            "properties": {"reason": {"type": "string"}},
        },
    }
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "cvfd workstation bus protocol",
        "description": f"Queries on <prefix>/cmd/<name>, a UTF-8 JSON object as payload (at most {MAX_PAYLOAD_BYTES} "
        "bytes; empty = {}); one reply each, ok or error.",
        "commands": commands,
        "replies": {
            "ok": {"type": "object", "properties": {"ok": {"const": True}}, "required": ["ok"]},
            "error": {
                "type": "object",
                "properties": {
                    "ok": {"const": False},
                    "error": {
                        "type": "object",
                        "properties": {
                            "code": {
                                "type": "string",
                                "description": f"one of {list(ERROR_CODES)} for a bad payload, else the daemon's "
                                "error type (StateError, DataError, ...)",
                            },
                            "message": {"type": "string"},
                        },
                        "required": ["code", "message"],
                    },
                },
                "required": ["ok", "error"],
            },
        },
    }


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
