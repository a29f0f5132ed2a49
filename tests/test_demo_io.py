"""Demonstration files (MCAP) and the CSV / JSON importers."""

from __future__ import annotations

import errno
import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from cvfd.errors import DemonstrationError
from cvfd.planning.robot_model import Q_READY, PandaModel
from cvfd.screw.se3 import pose_from_xyz_quat
from cvfd.skill import demo_io
from cvfd.skill.demo_io import read_demonstration, write_demonstration
from cvfd.skill.demonstration import ARM_JOINTS, Demonstration, TaskInstance, TaskKind
from cvfd.skill.importers import (
    import_joint_csv,
    import_pose_csv,
    read_stacked_matrices_csv,
    read_task_instance_json,
    write_task_instance_json,
)

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
POSE_TOL = 1e-9
N_SAMPLES = 6
#: Joint offsets from Q_READY per sample (rad): small, inside every limit.
JOINT_STEP = 0.03
SAMPLE_PERIOD_S = 0.01
#: A start time with digits below the nanosecond, to check the exact float round trip.
T_START_S = 0.123456789123
TRIAL1_ROWS = 538


# --- fixtures ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def model() -> PandaModel:
    return PandaModel()


@pytest.fixture(scope="module")
def task() -> TaskInstance:
    return TaskInstance(
        {
            "pod": pose_from_xyz_quat([0.45, -0.10, 0.05, 0.0, 0.0, 0.0, 1.0]),
            "slot": pose_from_xyz_quat([0.55, 0.10, 0.30, 0.0, 0.3826834, 0.0, 0.9238795]),
        }
    )


@pytest.fixture(scope="module")
def joint_demo(model, task) -> Demonstration:
    q = np.array([Q_READY + JOINT_STEP * k * np.linspace(-1.0, 1.0, 7) for k in range(N_SAMPLES)])
    return Demonstration(
        t=T_START_S + SAMPLE_PERIOD_S * np.arange(N_SAMPLES),
        T_base_tcp=tuple(model.fk(qk) for qk in q),
        task=task,
        kind=TaskKind.TRANSPLANT,
        q=q,
        gripper_width=np.linspace(0.08, 0.02, N_SAMPLES),
        metadata={"operator": "farmer A", "panel": 7, "notes": ["first", "try"], "speed": 0.5},
    )


@pytest.fixture(scope="module")
def pose_demo(joint_demo, task) -> Demonstration:
    return Demonstration(
        t=np.arange(N_SAMPLES) * SAMPLE_PERIOD_S,
        T_base_tcp=joint_demo.T_base_tcp,
        task=task,
        kind=TaskKind.HARVEST,
        metadata={"source": "tracker"},
    )


def assert_poses_equal(a, b, tol=POSE_TOL):
    assert len(a) == len(b)
    for Ta, Tb in zip(a, b):
        np.testing.assert_allclose(Ta.homogeneous, Tb.homogeneous, atol=tol)


def assert_same_demo(read: Demonstration, original: Demonstration):
    np.testing.assert_array_equal(read.t, original.t)
    assert_poses_equal(read.T_base_tcp, original.T_base_tcp)
    assert read.task.names == original.task.names
    assert_poses_equal(list(read.task.objects.values()), list(original.task.objects.values()))
    assert read.kind == original.kind
    assert read.metadata == original.metadata
    for mine, theirs in ((read.q, original.q), (read.gripper_width, original.gripper_width)):
        if theirs is None:
            assert mine is None
        else:
            np.testing.assert_array_equal(mine, theirs)


def raw_records(path: Path):
    """(schemas by topic, [(topic, log_time, data)], metadata by name) with a plain reader."""
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {ch.topic: (summary.schemas[ch.schema_id], ch.message_encoding) for ch in summary.channels.values()}
        messages = [(ch.topic, m.log_time, m.data) for _, ch, m in reader.iter_messages()]
        metadata = {r.name: dict(r.metadata) for r in reader.iter_metadata()}
    return channels, messages, metadata


def rewrite(src: Path, dst: Path, edit=lambda topic, k, data: data, metadata_edit=lambda md: md) -> Path:
    """Copy a demonstration file, passing each message through ``edit`` (None drops it)."""
    channels, messages, metadata = raw_records(src)
    with dst.open("wb") as f:
        writer = Writer(f)
        writer.start()
        ids = {}
        for topic, (schema, encoding) in channels.items():
            sid = writer.register_schema(schema.name, schema.encoding, schema.data)
            ids[topic] = writer.register_channel(topic, encoding, sid)
        counts = dict.fromkeys(ids, 0)
        for topic, t_ns, data in messages:
            new = edit(topic, counts[topic], data)
            counts[topic] += 1
            if new is not None:
                writer.add_message(ids[topic], t_ns, new, t_ns)
        for name, md in metadata.items():
            writer.add_metadata(name, metadata_edit(dict(md)))
        writer.finish()
    return dst


# --- MCAP round trip -----------------------------------------------------------------


def test_joint_demo_round_trip(tmp_path, joint_demo):
    path = write_demonstration(joint_demo, tmp_path / "demo.mcap")
    assert path == tmp_path / "demo.mcap"
    assert_same_demo(read_demonstration(path), joint_demo)


def test_pose_only_demo_round_trip(tmp_path, pose_demo):
    path = write_demonstration(pose_demo, tmp_path / "tracker.mcap")
    back = read_demonstration(path)
    assert back.q is None and back.gripper_width is None
    assert_same_demo(back, pose_demo)


def test_plain_mcap_reader_sees_foxglove_channels(tmp_path, joint_demo):
    path = write_demonstration(joint_demo, tmp_path / "demo.mcap")
    channels, messages, metadata = raw_records(path)
    expected = {
        "/cvfd/tcp_pose": "foxglove.PoseInFrame",
        "/tf": "foxglove.FrameTransform",
        "/cvfd/joint_states": "foxglove.JointStates",
        "/cvfd/tcp_path": "foxglove.PosesInFrame",
        "/cvfd/gripper": "cvfd.GripperState",
        "/cvfd/task_instance": "cvfd.TaskInstance",
    }
    assert {topic: schema.name for topic, (schema, _) in channels.items()} == expected
    for schema, encoding in channels.values():
        assert schema.encoding == "jsonschema" and encoding == "json"
        assert json.loads(schema.data)["title"] == schema.name

    by_topic: dict[str, list] = {}
    for topic, t_ns, data in messages:
        by_topic.setdefault(topic, []).append((t_ns, json.loads(data)))
    n, n_objects = joint_demo.n_samples, len(joint_demo.task.objects)
    assert {t: len(v) for t, v in by_topic.items()} == {
        "/cvfd/tcp_pose": n,
        "/tf": n + n_objects,
        "/cvfd/joint_states": n,
        "/cvfd/gripper": n,
        "/cvfd/task_instance": 1,
        "/cvfd/tcp_path": 1,
    }
    t0_ns, pose0 = by_topic["/cvfd/tcp_pose"][0]
    assert t0_ns == round(joint_demo.t[0] * 1e9)
    assert pose0["frame_id"] == "panda_link0"
    assert pose0["timestamp"] == {"sec": 0, "nsec": round(joint_demo.t[0] * 1e9)}
    np.testing.assert_allclose([pose0["pose"]["position"][a] for a in "xyz"], joint_demo.T_base_tcp[0].translation)
    tf = [m for _, m in by_topic["/tf"]]
    assert {m["child_frame_id"] for m in tf} == {"panda_hand_tcp", "pod", "slot"}
    assert {m["parent_frame_id"] for m in tf} == {"panda_link0"}
    joints = by_topic["/cvfd/joint_states"][0][1]["joints"]
    assert [j["name"] for j in joints] == [*ARM_JOINTS, "panda_finger_joint1", "panda_finger_joint2"]
    assert joints[-1]["position"] == pytest.approx(joint_demo.gripper_width[0] / 2)
    (path_msg,) = [m for _, m in by_topic["/cvfd/tcp_path"]]
    assert len(path_msg["poses"]) == n and path_msg["frame_id"] == "panda_link0"
    assert by_topic["/cvfd/gripper"][-1][1]["width_m"] == pytest.approx(joint_demo.gripper_width[-1])
    header = metadata["cvfd.demonstration"]
    assert header["format_version"] == "2" and header["kind"] == "transplant"
    assert header["tcp_frame"] == "panda_hand_tcp" and header["n_samples"] == str(n)
    assert json.loads(header["metadata_json"]) == joint_demo.metadata


def test_a_taught_recording_is_on_the_wall_clock_of_its_teaching(tmp_path, joint_demo):
    """recorded_at_unix_s puts the file's timeline at the hour of the teaching (Foxglove
    shows it there, not at 1970); the sample times read back exactly, with or without
    the exact-seconds field."""
    from dataclasses import replace

    taught_at = 1_766_592_000.25  # 2025-12-24 16:00:00.25 UTC
    demo = replace(joint_demo, metadata={**joint_demo.metadata, "recorded_at_unix_s": taught_at})
    path = write_demonstration(demo, tmp_path / "taught.mcap")
    _, messages, _ = raw_records(path)
    poses = [(t_ns, json.loads(data)) for topic, t_ns, data in messages if topic == "/cvfd/tcp_pose"]
    start_ns = round(taught_at * 1e9)
    assert poses[0][0] == start_ns + round(demo.t[0] * 1e9)
    assert poses[0][1]["timestamp"]["sec"] == (start_ns + round(demo.t[0] * 1e9)) // 10**9
    back = read_demonstration(path)
    assert_same_demo(back, demo)
    assert back.metadata["recorded_at_unix_s"] == taught_at
    # a reader of the log times alone (no t_s) gets the same sample times to the nanosecond
    k = len(demo.t) // 2
    assert (poses[k][0] - start_ns) / 1e9 == pytest.approx(demo.t[k], abs=1e-9)
    bad = replace(joint_demo, metadata={"recorded_at_unix_s": "yesterday"})
    with pytest.raises(DemonstrationError, match="recorded_at_unix_s"):
        write_demonstration(bad, tmp_path / "bad.mcap")
    assert not (tmp_path / "bad.mcap").exists()


def test_pose_only_file_has_no_joint_or_gripper_channel(tmp_path, pose_demo):
    channels, _, _ = raw_records(write_demonstration(pose_demo, tmp_path / "p.mcap"))
    assert set(channels) == {"/cvfd/tcp_pose", "/tf", "/cvfd/task_instance", "/cvfd/tcp_path"}


def test_key_poses_named_in_the_metadata_are_a_channel(tmp_path, joint_demo):
    from dataclasses import replace

    demo = replace(joint_demo, metadata={**joint_demo.metadata, "key_pose_indices": [0, 3, joint_demo.n_samples - 1]})
    channels, messages, _ = raw_records(write_demonstration(demo, tmp_path / "k.mcap"))
    assert channels["/cvfd/key_poses"][0].name == "foxglove.PosesInFrame"
    ((_, _, data),) = [m for m in messages if m[0] == "/cvfd/key_poses"]
    poses = json.loads(data)["poses"]
    np.testing.assert_allclose([poses[1]["position"][a] for a in "xyz"], demo.T_base_tcp[3].translation)
    assert read_demonstration(tmp_path / "k.mcap").metadata["key_pose_indices"] == [0, 3, demo.n_samples - 1]


def test_a_version_1_file_is_still_read(tmp_path, joint_demo, monkeypatch):
    """Files taught before version 2 (joint states as cvfd.JointState: name and position
    arrays) read back the same."""
    import cvfd.skill.demo_io as demo_io

    def v1(stamp, q, width=None):
        return {"timestamp": stamp, "name": list(ARM_JOINTS), "position": [float(x) for x in q]}

    monkeypatch.setattr(demo_io, "joint_states_message", v1)
    monkeypatch.setattr(demo_io, "FORMAT_VERSION", "1")
    path = write_demonstration(joint_demo, tmp_path / "v1.mcap")
    assert raw_records(path)[2]["cvfd.demonstration"]["format_version"] == "1"
    monkeypatch.undo()
    assert_same_demo(read_demonstration(path), joint_demo)


# --- damaged and foreign files -------------------------------------------------------


def test_truncated_file(tmp_path, joint_demo):
    path = write_demonstration(joint_demo, tmp_path / "demo.mcap")
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(DemonstrationError, match="cut.mcap.*damaged or truncated"):
        read_demonstration(cut)


def test_random_bytes(tmp_path):
    path = tmp_path / "noise.mcap"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(DemonstrationError, match="noise.mcap.*not an MCAP file"):
        read_demonstration(path)


def test_missing_file(tmp_path):
    with pytest.raises(DemonstrationError, match="absent.mcap.*no such"):
        read_demonstration(tmp_path / "absent.mcap")


@pytest.mark.parametrize("topic", ["/cvfd/tcp_pose", "/cvfd/task_instance"])
def test_missing_required_channel(tmp_path, joint_demo, topic):
    src = write_demonstration(joint_demo, tmp_path / "demo.mcap")
    dst = rewrite(src, tmp_path / "bad.mcap", lambda t, k, d: None if t == topic else d)
    with pytest.raises(DemonstrationError, match=f"bad.mcap.*{topic}"):
        read_demonstration(dst)


@pytest.mark.parametrize("topic", ["/cvfd/joint_states", "/cvfd/gripper"])
def test_sample_counts_disagree(tmp_path, joint_demo, topic):
    src = write_demonstration(joint_demo, tmp_path / "demo.mcap")
    dst = rewrite(src, tmp_path / "bad.mcap", lambda t, k, d: None if t == topic and k == 2 else d)
    with pytest.raises(DemonstrationError, match=f"bad.mcap.*{topic} has {N_SAMPLES - 1} messages"):
        read_demonstration(dst)


def test_declared_sample_count_disagrees(tmp_path, joint_demo):
    src = write_demonstration(joint_demo, tmp_path / "demo.mcap")
    dst = rewrite(src, tmp_path / "bad.mcap", metadata_edit=lambda md: {**md, "n_samples": "99"})
    with pytest.raises(DemonstrationError, match="bad.mcap.*declares 99 samples"):
        read_demonstration(dst)


def test_malformed_json_payload(tmp_path, joint_demo):
    src = write_demonstration(joint_demo, tmp_path / "demo.mcap")
    dst = rewrite(src, tmp_path / "bad.mcap", lambda t, k, d: d[:-5] if t == "/cvfd/tcp_pose" and k == 3 else d)
    with pytest.raises(DemonstrationError, match="bad.mcap.*message 3 on /cvfd/tcp_pose is not valid JSON"):
        read_demonstration(dst)


def _edit_orientation(data: bytes, w) -> bytes:
    message = json.loads(data)
    message["pose"]["orientation"]["w"] = w
    return json.dumps(message).encode()


@pytest.mark.parametrize("w, problem", [(2.0, "unit norm"), (float("nan"), "NaN")])
def test_bad_pose_in_file(tmp_path, joint_demo, w, problem):
    src = write_demonstration(joint_demo, tmp_path / "demo.mcap")
    dst = rewrite(
        src, tmp_path / "bad.mcap", lambda t, k, d: _edit_orientation(d, w) if t == "/cvfd/tcp_pose" and k == 1 else d
    )
    with pytest.raises(DemonstrationError, match=f"bad.mcap.*message 1.*{problem}"):
        read_demonstration(dst)


def test_invalid_samples_in_file_name_the_file(tmp_path, joint_demo):
    """Demonstration's own validation (here: time going backwards) gets the file name."""

    def backwards(topic, k, data):
        if topic != "/cvfd/tcp_pose" or k != 4:
            return data
        message = json.loads(data)
        message["t_s"] = 0.0
        return json.dumps(message).encode()

    dst = rewrite(write_demonstration(joint_demo, tmp_path / "demo.mcap"), tmp_path / "bad.mcap", backwards)
    with pytest.raises(DemonstrationError, match="bad.mcap: timestamps must strictly increase"):
        read_demonstration(dst)


# --- atomic writes -------------------------------------------------------------------


def _mutated_in_place(demo: Demonstration) -> Demonstration:
    broken = Demonstration(
        t=demo.t.copy(), T_base_tcp=demo.T_base_tcp, task=demo.task, q=demo.q.copy(), metadata=dict(demo.metadata)
    )
    broken.t[2] = broken.t[1]  # numpy arrays stay writable after validation
    return broken


@pytest.mark.parametrize(
    "make_bad, problem",
    [
        (_mutated_in_place, "strictly increase"),
        (lambda d: Demonstration(t=d.t, T_base_tcp=d.T_base_tcp, task=d.task, metadata={"x": object()}), "JSON"),
        (lambda d: Demonstration(t=d.t - 1.0, T_base_tcp=d.T_base_tcp, task=d.task), "negative"),
    ],
)
def test_failed_write_leaves_old_file_intact(tmp_path, joint_demo, make_bad, problem):
    path = write_demonstration(joint_demo, tmp_path / "demo.mcap")
    before = path.read_bytes()
    with pytest.raises(DemonstrationError, match=problem) as excinfo:
        write_demonstration(make_bad(joint_demo), path)
    assert "demo.mcap: not written" in str(excinfo.value)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["demo.mcap"]


def test_crash_during_write_leaves_old_file_intact(tmp_path, joint_demo, pose_demo, monkeypatch):
    path = write_demonstration(joint_demo, tmp_path / "demo.mcap")
    before = path.read_bytes()

    def crash(demo, metadata_json, stream):
        stream.write(b"\x89MCAP0\r\npartial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(demo_io, "_write_mcap", crash)
    with pytest.raises(DemonstrationError, match="demo.mcap: cannot write .No space left on device.*unchanged"):
        write_demonstration(pose_demo, path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["demo.mcap"]


def test_write_into_missing_folder(tmp_path, joint_demo):
    with pytest.raises(DemonstrationError, match="does not exist"):
        write_demonstration(joint_demo, tmp_path / "no" / "demo.mcap")


def test_wrong_tcp_frame(tmp_path, joint_demo):
    src = write_demonstration(joint_demo, tmp_path / "demo.mcap")
    dst = rewrite(src, tmp_path / "bad.mcap", metadata_edit=lambda md: {**md, "tcp_frame": "panda_hand"})
    with pytest.raises(DemonstrationError, match="bad.mcap: poses are of the frame 'panda_hand'"):
        read_demonstration(dst)


def test_empty_file(tmp_path):
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(DemonstrationError, match="empty.mcap: the file is empty"):
        read_demonstration(tmp_path / "empty.mcap")


def test_overwrite_replaces_file(tmp_path, joint_demo, pose_demo):
    path = write_demonstration(joint_demo, tmp_path / "demo.mcap")
    write_demonstration(pose_demo, path)
    assert_same_demo(read_demonstration(path), pose_demo)


# --- joint CSV -----------------------------------------------------------------------


def _joint_rows(n=4, width=True) -> list[str]:
    rows = []
    for k in range(n):
        q = Q_READY + JOINT_STEP * k
        cells = [f"{k * SAMPLE_PERIOD_S}"] + [repr(float(x)) for x in q] + (["0.04"] if width else [])
        rows.append(",".join(cells))
    return rows


def _write(tmp_path: Path, lines: list[str], name="demo.csv") -> Path:
    path = tmp_path / name
    path.write_text("\n".join(lines) + ("\n" if lines else ""))
    return path


def test_import_joint_csv_with_header(tmp_path, model, task):
    path = _write(tmp_path, ["t,q1,q2,q3,q4,q5,q6,q7,width"] + _joint_rows())
    demo = import_joint_csv(path, model, task, kind=TaskKind.HARVEST, metadata={"who": "A"})
    assert demo.n_samples == 4 and demo.kind == TaskKind.HARVEST and demo.metadata == {"who": "A"}
    np.testing.assert_allclose(demo.q[2], Q_READY + 2 * JOINT_STEP)
    np.testing.assert_allclose(demo.gripper_width, 0.04)
    assert_poses_equal(demo.T_base_tcp, [model.fk(q) for q in demo.q])


def test_import_joint_csv_without_width(tmp_path, model, task):
    demo = import_joint_csv(_write(tmp_path, _joint_rows(width=False)), model, task)
    assert demo.gripper_width is None and demo.q.shape == (4, 7)


def _replace_cell(rows: list[str], row: int, col: int, value: str) -> list[str]:
    cells = rows[row].split(",")
    cells[col] = value
    return rows[:row] + [",".join(cells)] + rows[row + 1 :]


JOINT_CSV_ERRORS = {
    # name: (lines of the file, expected words in the message)
    "column count": (_joint_rows()[:2] + [",".join(_joint_rows()[2].split(",")[:6])], r"line 3: expected 9 columns"),
    "first row column count": (["1,2,3"], r"line 1: expected 8 \(t,q1,.*\) or 9 .* columns, got 3"),
    "non-numeric": (_replace_cell(_joint_rows(), 1, 3, "abc"), r"line 2, column q3: 'abc' is not a number"),
    "nan": (_replace_cell(_joint_rows(), 2, 1, "nan"), r"line 3, column q1: 'nan' is NaN or infinite"),
    "inf": (_replace_cell(_joint_rows(), 3, 8, "inf"), r"line 4, column width: 'inf' is NaN or infinite"),
    "time order": (_replace_cell(_joint_rows(), 2, 0, "0.005"), r"line 3: t = 0.005000 s does not come after"),
    "joint limit": (
        _replace_cell(_joint_rows(), 1, 4, "-0.01"),
        r"line 2: joint q4 \(panda_joint4\) = -0.0100 rad is outside its range \[-3.0718, -0.0698\] rad",
    ),
    "negative width": (_replace_cell(_joint_rows(), 3, 8, "-0.001"), r"line 4: gripper width -0.001 m is negative"),
    "one row": (_joint_rows(1), r"1 data row\(s\); a demonstration needs at least 2"),
    "empty": ([], r"no data rows"),
    "header only": (["t,q1,q2,q3,q4,q5,q6,q7"], r"no data rows"),
}


@pytest.mark.parametrize("case", list(JOINT_CSV_ERRORS))
def test_joint_csv_errors(tmp_path, model, task, case):
    lines, message = JOINT_CSV_ERRORS[case]
    path = _write(tmp_path, lines)
    with pytest.raises(DemonstrationError, match=f"demo.csv.*{message}"):
        import_joint_csv(path, model, task)


def test_joint_csv_line_numbers_count_header_and_blank_lines(tmp_path, model, task):
    rows = _joint_rows()
    path = _write(tmp_path, ["t,q1,q2,q3,q4,q5,q6,q7,width", rows[0], "", rows[1], "x" + rows[2]])
    with pytest.raises(DemonstrationError, match="line 5, column t"):
        import_joint_csv(path, model, task)


def test_joint_csv_missing_file(tmp_path, model, task):
    with pytest.raises(DemonstrationError, match="nothing.csv: no such"):
        import_joint_csv(tmp_path / "nothing.csv", model, task)


# --- pose CSV ------------------------------------------------------------------------

POSE_ROWS = ["0.0,0.4,0.0,0.3,0,0,0,1", "0.1,0.41,0.0,0.3,0,0,0.0499792,0.9987503", "0.2,0.42,0.0,0.3,0,0,0,1"]


def test_import_pose_csv(tmp_path, task):
    demo = import_pose_csv(_write(tmp_path, ["t,x,y,z,qx,qy,qz,qw"] + POSE_ROWS), task)
    assert demo.q is None and demo.gripper_width is None
    np.testing.assert_allclose(demo.positions()[:, 0], [0.4, 0.41, 0.42])


@pytest.mark.parametrize(
    "lines, message",
    [
        (_replace_cell(POSE_ROWS, 1, 7, "0.5"), r"line 2: pose: quaternion .* is not of unit norm"),
        (_replace_cell(POSE_ROWS, 2, 0, "0.1"), r"line 3: t = 0.100000 s does not come after"),
        (_replace_cell(POSE_ROWS, 0, 2, "y?"), r"line 1, column y: 'y\?' is not a number"),
        (POSE_ROWS[:1] + ["0.1,0.4,0.0,0.3,0,0,1"], r"line 2: expected 8 columns"),
    ],
)
def test_pose_csv_errors(tmp_path, task, lines, message):
    with pytest.raises(DemonstrationError, match=f"demo.csv.*{message}"):
        import_pose_csv(_write(tmp_path, lines), task)


def _shared(relative: str) -> Path:
    path = SHARED_DATA / relative
    if not path.exists():
        pytest.skip(f"shared reference data not found at {path}")
    return path


def test_import_recorded_motion(task):
    path = _shared("recorded-motions/Trial1_translation.csv")
    demo = import_pose_csv(path, task, metadata={"source": path.name})
    assert demo.n_samples == TRIAL1_ROWS
    assert demo.q is None
    assert 0.0 < demo.t[0] < demo.t[-1]


def test_all_recorded_motions_import(task):
    folder = _shared("recorded-motions")
    files = sorted(folder.glob("*.csv"))
    assert files
    for path in files:
        assert import_pose_csv(path, task).n_samples > TRIAL1_ROWS // 2


def test_recorded_motion_round_trips_through_mcap(tmp_path, task):
    demo = import_pose_csv(_shared("recorded-motions/Trial1_translation.csv"), task)
    assert_same_demo(read_demonstration(write_demonstration(demo, tmp_path / "t1.mcap")), demo)


# --- stacked matrices ----------------------------------------------------------------


def test_read_stacked_matrices_reference():
    poses = read_stacked_matrices_csv(_shared("scoop-and-pour/ee_trajectory.csv"))
    assert len(poses) == 220
    assert all(isinstance(T, pin.SE3) for T in poses)
    np.testing.assert_allclose(poses[0].translation, [0.420785107614933, 0.779728887737466, 0.190639655371766])


def _matrix_rows(T: pin.SE3) -> list[str]:
    return [",".join(repr(float(x)) for x in row) for row in T.homogeneous]


def test_read_stacked_matrices_round_trip(tmp_path):
    poses = [pin.SE3.Random() for _ in range(3)]
    path = _write(tmp_path, [r for T in poses for r in _matrix_rows(T)], "m.csv")
    assert_poses_equal(read_stacked_matrices_csv(path), poses)


def test_stacked_matrices_incomplete(tmp_path):
    path = _write(tmp_path, _matrix_rows(pin.SE3.Identity()) * 2 + ["0,0,0,1"], "m.csv")
    with pytest.raises(DemonstrationError, match="m.csv: 9 rows is not a multiple of 4.*from line 9"):
        read_stacked_matrices_csv(path)


def test_stacked_matrices_not_rigid(tmp_path):
    scaled = _matrix_rows(pin.SE3.Identity())
    scaled[0] = "2,0,0,0"
    path = _write(tmp_path, _matrix_rows(pin.SE3.Identity()) + scaled, "m.csv")
    with pytest.raises(DemonstrationError, match=r"m.csv, lines 5-8 \(matrix 1\): rotation part is not"):
        read_stacked_matrices_csv(path)


# --- task-instance JSON --------------------------------------------------------------


def test_task_instance_json_round_trip(tmp_path, task):
    path = write_task_instance_json(task, tmp_path / "task.json")
    back = read_task_instance_json(path)
    assert back.names == task.names
    assert_poses_equal(list(back.objects.values()), list(task.objects.values()))
    document = json.loads(path.read_text())
    assert set(document["objects"]["pod"]) == {"position", "quaternion"}


@pytest.mark.parametrize(
    "document, message",
    [
        ('{"objects": {"pod": {"position": [0, 0], "quaternion": [0, 0, 0, 1]}}}', r"object 'pod': 'position'"),
        ('{"objects": {"slot": {"position": [0, 0, 0], "quaternion": [0, 0, 0, 3]}}}', r"object 'slot'.*unit norm"),
        ('{"objects": {"tray": {"position": [0, 0, 0]}}}', r"object 'tray': 'quaternion'"),
        ('{"objects": {"tray": [1, 2]}}', r"object 'tray' must be"),
        ('{"objects": {}}', r"at least one object"),
        ('{"things": {}}', r"'objects'"),
        ('{"objects": \n {"pod": ', r"line 2: not valid JSON"),
    ],
)
def test_task_instance_json_errors(tmp_path, document, message):
    path = tmp_path / "task.json"
    path.write_text(document)
    with pytest.raises(DemonstrationError, match=f"task.json.*{message}"):
        read_task_instance_json(path)
