"""Task logs for Foxglove (``[daemon] task_logs``): one MCAP per task with the commanded
joints in ``foxglove.JointStates``, the TCP path, the pictures and the slot pose, on the
wall clock; and the layout file that opens them."""

from __future__ import annotations

import base64
import json
import time
from pathlib import Path

import cv2
import numpy as np
from mcap.reader import make_reader

from cvfd.skill.demonstration import ARM_JOINTS
from workstation_fixtures import PANEL

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = ROOT / "docs" / "foxglove" / "cvfd.layout.json"


def _read(path: Path):
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
        messages: dict[str, list] = {}
        for _, ch, m in reader.iter_messages():
            messages.setdefault(ch.topic, []).append((m.log_time, json.loads(m.data)))
        metadata = {r.name: dict(r.metadata) for r in reader.iter_metadata()}
    return schemas, messages, metadata


def test_each_task_leaves_a_log_foxglove_can_show(make_cell):
    t_before = time.time()
    cell = make_cell(save_captures=True, task_logs=True)
    _, done = cell.run_panel([(1, 1)])
    (result,) = cell.of("task_result")
    path = Path(cell.settings.daemon.data_dir) / "task_logs" / PANEL / f"{result['task_id']}.mcap"
    schemas, messages, metadata = _read(path)
    assert schemas == {
        "/cvfd/joint_states": "foxglove.JointStates",
        "/tf": "foxglove.FrameTransform",
        "/cvfd/tcp_path": "foxglove.PosesInFrame",
        "/cvfd/camera": "foxglove.CompressedImage",
        "/cvfd/slot_pose": "foxglove.PoseInFrame",
    }
    info = {k: json.loads(v) for k, v in metadata["cvfd.task_log"].items()}
    assert info["task_id"] == result["task_id"] and info["slot"] == [1, 1] and info["succeeded"] is True
    # the joints at the log rate, on the wall clock, as the Panda's URDF names them
    joints = messages["/cvfd/joint_states"]
    assert [j["name"] for j in joints[0][1]["joints"]] == list(ARM_JOINTS)
    times = np.array([t for t, _ in joints]) * 1e-9
    assert t_before - 1 < times[0] < time.time() + 1 and np.all(
        np.diff(times) >= 0
    )  # the robot's timeline (a motion starts where the last ended)
    motion_s = result["metrics"]["motion_s"]
    assert len(joints) >= 0.8 * 50 * motion_s  # 50 Hz over at least the task's own motion
    # the TCP path of each motion follows the arm: its last pose is the TCP at its last joint state
    paths = messages["/cvfd/tcp_path"]
    assert len(paths) >= 2 and all(len(p["poses"]) >= 2 for _, p in paths)
    tcp = [m for _, m in messages["/tf"] if m["child_frame_id"] == "panda_hand_tcp"]
    assert len(tcp) == len(joints)
    q_last = [j["position"] for j in joints[-1][1]["joints"]]
    last = cell.ws.model.fk(np.array(q_last)).translation
    np.testing.assert_allclose([tcp[-1]["translation"][a] for a in "xyz"], last, atol=1e-9)
    # the pictures: the fit and the look after, decodable JPEGs
    pictures = [m for _, m in messages["/cvfd/camera"]]
    assert [p["frame_id"] for p in pictures][:1] == ["fit"] and "after" in [p["frame_id"] for p in pictures]
    image = cv2.imdecode(np.frombuffer(base64.b64decode(pictures[0]["data"]), np.uint8), cv2.IMREAD_COLOR)
    assert pictures[0]["format"] == "jpeg" and image is not None and image.shape[1] == 640
    (slot_pose,) = [m for _, m in messages["/cvfd/slot_pose"]]
    np.testing.assert_allclose([slot_pose["pose"]["position"][a] for a in "xyz"], result["pose"]["position"], atol=1e-9)


def test_without_task_logs_no_file_is_written(make_cell):
    cell = make_cell()
    cell.run_panel([(1, 1)])
    assert not (Path(cell.settings.daemon.data_dir) / "task_logs").exists()


def test_the_layout_opens_the_channels_the_files_have():
    """The Foxglove layout in the repository names only channels a demonstration or a
    task log has, with the schemas they have."""
    from cvfd.skill.mcap_layout import CHANNEL_SCHEMAS

    layout = json.loads(LAYOUT.read_text())
    three_d = next(v for k, v in layout["configById"].items() if k.startswith("3D!"))
    assert set(three_d["topics"]) <= set(CHANNEL_SCHEMAS)
    (urdf,) = [layer for layer in three_d["layers"].values() if layer["layerId"] == "foxglove.Urdf"]
    assert urdf["sourceType"] == "url" and urdf["url"].endswith("panda.urdf")
    image = next(v for k, v in layout["configById"].items() if k.startswith("Image!"))
    assert image["imageMode"]["imageTopic"] in CHANNEL_SCHEMAS
    plots = [v for k, v in layout["configById"].items() if k.startswith("Plot!")]
    paths = [p["value"] for plot in plots for p in plot["paths"]]
    assert paths and all(p.split(".")[0] in CHANNEL_SCHEMAS for p in paths)


def test_evidence_pictures_are_small_and_never_stop_the_work(tmp_path, caplog):
    from cvfd.perception.captures import evidence_role, save_evidence, try_save_evidence

    image = np.zeros((960, 1280, 3), np.uint8)
    path = save_evidence(tmp_path, "transplant_1_1_5", "fit", image)
    assert path.name == "transplant_1_1_5_fit.jpg" and evidence_role(path) == "fit"
    assert cv2.imread(str(path)).shape == (480, 640, 3)  # scaled to 640 px wide
    assert evidence_role(tmp_path / "transplant_1_1_5_color.png") is None
    (tmp_path / "blocked").write_text("a file where the folder should be")
    assert try_save_evidence(tmp_path / "blocked", "x", "after", image) == []
    assert "evidence picture x_after not written" in caplog.text
