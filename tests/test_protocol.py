import json

import numpy as np
import pytest

from cvfd.bus.protocol import MAX_PAYLOAD_BYTES, ProtocolError, error_reply, ok_reply, parse_command


def test_valid_commands_parse():
    c = parse_command(
        "panel_arrival",
        json.dumps({"panel_id": "P-0042", "spec": "default", "job": "transplant", "slots": [[0, 1], [2, 3]]}).encode(),
    )
    assert c.args == {"panel_id": "P-0042", "spec": "default", "job": "transplant", "slots": [(0, 1), (2, 3)]}
    assert (
        parse_command("panel_arrival", b'{"panel_id":"a","spec":"s","job":"harvest","slots":"all"}').args["slots"]
        == "all"
    )
    assert parse_command("estop", b"").name == "estop"
    assert parse_command("teach_start", b'{"task": "harvest", "slot": [1, 2]}').args == {
        "task": "harvest",
        "slot": (1, 2),
    }


@pytest.mark.parametrize(
    "name, payload, code",
    [
        ("panel_arrival", b"\xff\xfe\x00garbage", "not_json"),
        ("panel_arrival", b"[1, 2]", "not_object"),
        ("panel_arrival", b'{"panel_id": "a"}', "missing_field"),
        ("panel_arrival", b'{"panel_id":"a","spec":"s","job":"transplant","slots":"all","speed":9}', "unknown_field"),
        ("panel_arrival", b'{"panel_id":"a b; drop","spec":"s","job":"transplant","slots":"all"}', "bad_value"),
        ("panel_arrival", b'{"panel_id":"a","spec":"s","job":"plant","slots":"all"}', "bad_value"),
        ("panel_arrival", b'{"panel_id":"a","spec":"s","job":"transplant","slots":[[0,-1]]}', "bad_value"),
        ("panel_arrival", b'{"panel_id":"a","spec":"s","job":"transplant","slots":[[0,1],[0,1]]}', "bad_value"),
        ("panel_arrival", b'{"panel_id":"a","spec":"s","job":"transplant","slots":[[true,1]]}', "bad_value"),
        ("panel_arrival", b'{"panel_id":"a","spec":"s","job":"transplant","slots":[]}', "bad_value"),
        ("pause", b'{"now": true}', "unknown_field"),
        ("selfdestruct", b"{}", "unknown_command"),
        ("panel_arrival", b" " * (MAX_PAYLOAD_BYTES + 1), "too_large"),
        ("panel_arrival", b"[" * 100_000, "too_large"),
        ("status", b"[" * 50_000, "not_json"),
    ],
)
def test_bad_commands_are_typed_errors(name, payload, code):
    with pytest.raises(ProtocolError) as e:
        parse_command(name, payload)
    assert e.value.code == code and str(e.value)
    reply = json.loads(error_reply(e.value))
    assert reply == {"ok": False, "error": {"code": code, "message": str(e.value)}}


def test_random_bytes_never_escape_as_other_exceptions():
    rng = np.random.default_rng(0)
    for _ in range(1000):
        payload = rng.integers(0, 256, int(rng.integers(0, 200)), dtype=np.uint8).tobytes()
        name = ["panel_arrival", "teach_start", "status", "slot_registry"][int(rng.integers(4))]
        try:
            parse_command(name, payload)
        except ProtocolError:
            pass


def test_ok_reply_is_json():
    assert json.loads(ok_reply(state="idle")) == {"ok": True, "state": "idle"}


# --- the e-stop is never refused (issue 14.1) ------------------------------------------
@pytest.mark.parametrize(
    "payload, reason, problem",
    [
        (b"", None, None),
        (b"{}", None, None),
        (b'{"reason": "operator"}', "operator", None),
        (b'{"reason": "light curtain\\n\\u0000broken"}', "light curtain  broken", None),
        (json.dumps({"reason": "r" * 1000}).encode(), "r" * 200, None),
        (b"null", None, "not_object"),
        (b"[]", None, "not_object"),
        (b"\xff\xfe\x00 not utf-8", None, "not_json"),
        (b" " * (MAX_PAYLOAD_BYTES + 1), None, "too_large"),
        (b'{"n": ' + b"9" * 5000 + b"}", None, "bad_value"),
        (b'{"reason": 42}', None, "reason must be a string"),
        (b'{"reason": "operator", "force": true}', "operator", "unknown field(s) ['force']"),
        (b"[" * 100_000, None, "too_large"),
        (b"{" * 20_000, None, "not_json"),
    ],
)
def test_estop_is_never_refused_whatever_its_payload(payload, reason, problem):
    command = parse_command("estop", payload)
    assert command.name == "estop"
    assert command.args["reason"] == reason
    if problem is None:
        assert command.args["payload_problem"] is None
    else:
        assert problem in command.args["payload_problem"]


def test_estop_with_random_bytes_is_always_an_estop():
    rng = np.random.default_rng(1)
    for _ in range(500):
        payload = rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8).tobytes()
        assert parse_command("estop", payload).name == "estop"


# --- numbers Python cannot convert, and NaN (issue 14.4) --------------------------------
@pytest.mark.parametrize(
    "payload",
    [
        b'{"panel_id": ' + b"1" * 4301 + b', "spec": "s", "job": "transplant", "slots": "all"}',
        b'{"panel_id": "P1", "spec": "s", "job": "transplant", "slots": [[' + b"7" * 5000 + b", 1]]}",
        b'{"panel_id": "P1", "spec": "s", "job": "transplant", "slots": [[1.' + b"5" * 5000 + b", 1]]}",
        b'{"panel_id": NaN, "spec": "s", "job": "transplant", "slots": "all"}',
        b'{"panel_id": "P1", "spec": "s", "job": "transplant", "slots": [[Infinity, 1]]}',
    ],
)
def test_huge_numbers_and_nan_are_bad_values(payload):
    with pytest.raises(ProtocolError) as e:
        parse_command("panel_arrival", payload)
    assert e.value.code == "bad_value", e.value


# --- identifiers match whole (issue 14.5) -----------------------------------------------
def _arrival(panel_id: object, spec: object = "default") -> bytes:
    return json.dumps({"panel_id": panel_id, "spec": spec, "job": "transplant", "slots": "all"}).encode()


@pytest.mark.parametrize(
    "panel_id",
    [
        "NL1\n",
        "NL1\r\n",
        "\nNL1",
        "NL1 ",
        "",
        "P\u0421",  # Cyrillic capital ES, looks like C
        "P\uff11",  # fullwidth digit one
        "P\u0661",  # Arabic-Indic digit one (str.isdigit() is true)
        "caf\u00e9",
        "P1\u200b",  # accented letter, zero-width space
        "x" * 65,
    ],
)
def test_identifiers_outside_the_pattern_are_refused(panel_id):
    for payload in (_arrival(panel_id), _arrival("P1", spec=panel_id)):
        with pytest.raises(ProtocolError) as e:
            parse_command("panel_arrival", payload)
        assert e.value.code == "bad_value"
    with pytest.raises(ProtocolError):
        parse_command("slot_registry", json.dumps({"panel_id": panel_id}).encode())


@pytest.mark.parametrize("panel_id", ["x" * 64, "a", "P-0042_b.c", "0"])
def test_identifiers_inside_the_pattern_pass(panel_id):
    assert parse_command("panel_arrival", _arrival(panel_id)).args["panel_id"] == panel_id


def _documents():
    """Payload objects, valid and not, for every command with fields: the fuzz corpus of
    the schema test (mutations of valid payloads, one field at a time)."""
    valid = {
        "panel_arrival": {"panel_id": "P-0042", "spec": "default", "job": "transplant", "slots": [[0, 1], [2, 3]]},
        "teach_start": {"task": "harvest", "slot": [1, 2], "panel_id": "P1", "spec": "default"},
        "slot_registry": {"panel_id": "P1"},
        "slot_clear": {"panel_id": "P1", "slot": [1, 2], "state": "empty", "note": "pod re-seated"},
        "pause": {},
        "demonstration_activate": {"demonstration_id": 3, "alongside": True},
        "tasks": {"panel_id": "P1", "limit": 10},
        "task_evidence": {"task_id": 7},
    }
    values = [
        0,
        7,
        500,
        501,
        2**53,
        True,
        False,
        "all",
        "P 1",
        "",
        "x" * 65,
        "harvest",
        "seed",
        [1, 2],
        [1, 2, 3],
        [[0, 0], [0, 0]],
        [[0, 0]],
        [],
        [-1, 0],
        [True, 1],
        [10_000, 0],
        3,
        None,
        "   ",
        "ok\nnote",
        "n" * 201,
        {"a": 1},
        1.5,
    ]
    for name, doc in valid.items():
        yield name, doc
        for key in list(doc) + ["extra"]:
            yield name, {k: v for k, v in doc.items() if k != key}
            for value in values:
                yield name, {**doc, key: value}


def test_the_json_schema_accepts_exactly_what_the_daemon_accepts():
    """The schema is generated from the definition the daemon validates with: on every
    payload of the corpus, the schema and parse_command agree."""
    jsonschema = pytest.importorskip("jsonschema")
    from cvfd.bus.protocol import COMMANDS, json_schema

    schema = json_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    assert set(schema["commands"]) == set(COMMANDS)
    checked = accepted = 0
    for name, doc in _documents():
        validator = jsonschema.Draft202012Validator(schema["commands"][name]["payload"])
        try:
            parse_command(name, json.dumps(doc).encode())
            daemon_ok = True
        except ProtocolError:
            daemon_ok = False
        assert validator.is_valid(doc) == daemon_ok, (name, doc)
        checked += 1
        accepted += daemon_ok
    assert checked > 300 and 0 < accepted < checked
