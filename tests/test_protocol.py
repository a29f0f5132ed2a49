import json

import numpy as np
import pytest

from cvfd.daemon.protocol import MAX_PAYLOAD_BYTES, ProtocolError, error_reply, ok_reply, parse_command


def test_valid_commands_parse():
    c = parse_command("panel_arrival", json.dumps({"panel_id": "P-0042", "spec": "default", "job": "transplant",
                                                   "slots": [[0, 1], [2, 3]]}).encode())
    assert c.args == {"panel_id": "P-0042", "spec": "default", "job": "transplant", "slots": [(0, 1), (2, 3)]}
    assert parse_command("panel_arrival", b'{"panel_id":"a","spec":"s","job":"harvest","slots":"all"}').args["slots"] == "all"
    assert parse_command("estop", b"").name == "estop"
    assert parse_command("teach_start", b'{"task": "harvest", "slot": [1, 2]}').args == {"task": "harvest", "slot": (1, 2)}


@pytest.mark.parametrize("name, payload, code", [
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
])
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
