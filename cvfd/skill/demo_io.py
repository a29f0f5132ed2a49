"""Demonstration files: one demonstration per MCAP file, viewable in Foxglove.

Layout of a file (schema encoding ``jsonschema``, message encoding ``json``):

=========================  =========================  =====================================
channel                    schema                     messages
=========================  =========================  =====================================
``/cvfd/tcp_pose``         ``foxglove.PoseInFrame``   one per sample, frame ``panda_link0``
``/tf``                    ``foxglove.FrameTransform`` one per sample (base -> TCP), plus one
                                                      per task object at the first sample
``/cvfd/tcp_path``         ``foxglove.PosesInFrame``  one, at the first sample: the whole TCP path
``/cvfd/key_poses``        ``foxglove.PosesInFrame``  one, at the first sample, if the metadata
                                                      names them (``key_pose_indices``: teach
                                                      mode's segmentation)
``/cvfd/joint_states``     ``foxglove.JointStates``   one per sample, if the demo has joints (the
                                                      fingers at half the opening each, if it
                                                      has a gripper signal)
``/cvfd/gripper``          ``cvfd.GripperState``      one per sample, if it has a gripper signal
``/cvfd/task_instance``    ``cvfd.TaskInstance``      one, at the first sample
=========================  =========================  =====================================

and a metadata record ``cvfd.demonstration`` (string values): ``format_version``,
``kind``, ``tcp_frame``, ``n_samples``, ``metadata_json``. Version 1 files (joint states
as ``cvfd.JointState``: ``name`` and ``position`` arrays; no TCP path) are read too.

Time: sample time ``t`` (float s) becomes the message log time in integer nanoseconds
(MCAP times are unsigned, so ``t`` must be >= 0), counted from the wall clock of the
recording when its metadata says it (``recorded_at_unix_s``, Unix s; teach mode does). The pose messages also carry the exact
float seconds in an extra field ``t_s`` (Foxglove ignores fields it does not know), so
reading a file back reproduces ``t`` bit for bit; files without it fall back to the
nanosecond timestamp.

On the reading side every failure, whatever its origin (missing file, foreign or damaged
file, inconsistent channels, invalid poses), is a :class:`DemonstrationError` whose
message starts with the file's path.
"""

from __future__ import annotations

import dataclasses
import json
import os
import stat
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import pinocchio as pin
from mcap.records import Channel, Footer, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import Writer

from cvfd.errors import DataError, DemonstrationError
from cvfd.screw.se3 import pose_from_xyz_quat
from cvfd.skill.demonstration import TCP_FRAME, Demonstration, TaskInstance, TaskKind
from cvfd.skill.mcap_layout import (
    BASE_FRAME,
    CHANNEL_SCHEMAS,
    SCHEMAS,
    FORMAT_VERSION,
    MCAP_MAGIC,
    METADATA_RECORD,
    NEW_FILE_MODE,
    NS_PER_S,
    N_JOINTS,
    REQUIRED_TOPICS,
    TOPIC_GRIPPER,
    TOPIC_JOINT_STATES,
    TOPIC_KEY_POSES,
    TOPIC_TASK_INSTANCE,
    TOPIC_TCP_PATH,
    TOPIC_TCP_POSE,
    TOPIC_TF,
    READABLE_VERSIONS,
    arm_positions,
    joint_states_message,
    pose_message,
    stamp_message,
    thinned,
    transform_message,
)

# --- encoding ------------------------------------------------------------------------


def seconds_to_ns(t: float) -> int:
    """Float seconds (>= 0) -> integer nanoseconds, rounded to the nearest ns."""
    return int(round(float(t) * NS_PER_S))


def _json_default(value: Any) -> Any:
    # numpy scalars and arrays end up in metadata easily; store them as plain JSON.
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def _encode_metadata(metadata: dict[str, Any]) -> str:
    try:
        return json.dumps(metadata, default=_json_default, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise DemonstrationError(
            f"the demonstration's metadata cannot be stored as JSON ({e}); use strings, finite numbers, lists and dicts"
        ) from e


def recording_start_ns(metadata: dict[str, Any]) -> int:
    """The wall clock (Unix ns) of sample time 0: ``metadata["recorded_at_unix_s"]`` where
    the recording says when it was made (teach mode does), else 0 (a file imported from
    CSV keeps its own time base)."""
    start = metadata.get("recorded_at_unix_s", 0.0)
    if isinstance(start, bool) or not isinstance(start, (int, float)) or not 0.0 <= start < 1e11:
        raise DemonstrationError(f"metadata recorded_at_unix_s must be Unix seconds, got {start!r}")
    return seconds_to_ns(float(start))


def _messages(demo: Demonstration) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """(topic, log time ns, message) of a demonstration, in time order: the log times on
    the wall clock of the recording (a timeline Foxglove shows at the hour it was taught)."""
    start_ns = recording_start_ns(demo.metadata)
    t_ns = [start_ns + seconds_to_ns(t) for t in demo.t]
    yield (
        TOPIC_TASK_INSTANCE,
        t_ns[0],
        {"objects": [{"name": name, "pose": pose_message(T)} for name, T in demo.task.objects.items()]},
    )
    for name, T in demo.task.objects.items():
        yield TOPIC_TF, t_ns[0], transform_message(t_ns[0], name, T)
    path = [pose_message(demo.T_base_tcp[k]) for k in thinned(demo.n_samples)]
    yield TOPIC_TCP_PATH, t_ns[0], {"timestamp": stamp_message(t_ns[0]), "frame_id": BASE_FRAME, "poses": path}
    keys = demo.metadata.get("key_pose_indices")
    if isinstance(keys, list) and keys and all(isinstance(k, int) and 0 <= k < demo.n_samples for k in keys):
        poses = [pose_message(demo.T_base_tcp[k]) for k in keys]
        yield TOPIC_KEY_POSES, t_ns[0], {"timestamp": stamp_message(t_ns[0]), "frame_id": BASE_FRAME, "poses": poses}
    for k, T in enumerate(demo.T_base_tcp):
        stamp = stamp_message(t_ns[k])
        yield (
            TOPIC_TCP_POSE,
            t_ns[k],
            {
                "timestamp": stamp,
                "frame_id": BASE_FRAME,
                "pose": pose_message(T),
                "t_s": float(demo.t[k]),
            },
        )
        yield TOPIC_TF, t_ns[k], transform_message(t_ns[k], TCP_FRAME, T)
        if demo.q is not None:
            width = None if demo.gripper_width is None else demo.gripper_width[k]
            yield TOPIC_JOINT_STATES, t_ns[k], joint_states_message(stamp, demo.q[k], width)
        if demo.gripper_width is not None:
            yield TOPIC_GRIPPER, t_ns[k], {"timestamp": stamp, "width_m": float(demo.gripper_width[k])}


def _checked_for_writing(demo: Demonstration) -> Demonstration:
    """Re-run the Demonstration's validation (its arrays may have been changed in place
    since construction) and check what the file format adds."""
    if not isinstance(demo, Demonstration):
        raise DemonstrationError(f"expected a Demonstration, got {type(demo).__name__}")
    demo = dataclasses.replace(demo)
    if demo.t[0] < 0.0:
        raise DemonstrationError(
            f"the first timestamp is {demo.t[0]:.6f} s; MCAP times cannot be negative: "
            "shift t so that it starts at 0 or later"
        )
    recording_start_ns(demo.metadata)
    return demo


def write_json_mcap(
    stream: BinaryIO, messages: Iterable[tuple[str, int, dict[str, Any]]], record: str, metadata: dict[str, str]
) -> None:
    """Write an MCAP of JSON ``messages`` ((topic, log time ns, message) in time order;
    each topic's schema is :data:`CHANNEL_SCHEMAS`'s, registered when first used) and
    one metadata ``record``. Demonstrations and task logs are written by it."""
    writer = Writer(stream, enable_data_crcs=True)
    writer.start()
    channel_ids: dict[str, int] = {}
    sequence: dict[str, int] = {}
    for topic, t_ns, message in messages:
        if topic not in channel_ids:
            name = CHANNEL_SCHEMAS[topic]
            schema_id = writer.register_schema(
                name=name, encoding=SchemaEncoding.JSONSchema, data=json.dumps(SCHEMAS[name]).encode()
            )
            channel_ids[topic] = writer.register_channel(
                topic=topic, message_encoding=MessageEncoding.JSON, schema_id=schema_id
            )
            sequence[topic] = 0
        writer.add_message(
            channel_id=channel_ids[topic],
            log_time=t_ns,
            publish_time=t_ns,
            sequence=sequence[topic],
            data=json.dumps(message, allow_nan=False).encode(),
        )
        sequence[topic] += 1
    writer.add_metadata(record, metadata)
    writer.finish()


def _write_mcap(demo: Demonstration, metadata_json: str, stream: BinaryIO) -> None:
    header = {
        "format_version": FORMAT_VERSION,
        "kind": demo.kind.value,
        "tcp_frame": TCP_FRAME,
        "n_samples": str(demo.n_samples),
        "metadata_json": metadata_json,
    }
    write_json_mcap(stream, _messages(demo), METADATA_RECORD, header)


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], object]) -> Path:
    """Create or replace the file ``path`` with what ``write(stream)`` writes, atomically.

    The bytes go to a temporary file in the same folder (same file system, so the
    rename is atomic), are flushed to disk, and the file is renamed over ``path``. If
    ``write`` raises, the temporary file is removed and ``path`` is untouched. A
    replaced file keeps its permission bits; a new one gets ``NEW_FILE_MODE``.
    File-system errors are raised as :class:`DemonstrationError` naming the path.
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise DemonstrationError(f"{path}: cannot write, the folder {path.parent} does not exist")
    try:
        _replace_file(path, write)
    except OSError as e:
        raise DemonstrationError(f"{path}: cannot write ({e.strerror or e}); the old file, if any, is unchanged") from e
    return path


def _replace_file(path: Path, write: Callable[[BinaryIO], object]) -> None:
    mode = stat.S_IMODE(path.stat().st_mode) if path.exists() else NEW_FILE_MODE
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as stream:
            write(stream)
            stream.flush()
            os.fsync(stream.fileno())  # the data is on disk before the name points to it
        os.chmod(tmp_name, mode)  # mkstemp creates 0600 files
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise


def write_demonstration(demo: Demonstration, path: str | os.PathLike) -> Path:
    """Write ``demo`` to the MCAP file ``path`` (conventionally ``*.mcap``); returns the path.

    Atomic: the file is written under a temporary name in the same folder and renamed
    over ``path`` only when complete, so an existing file is either left untouched or
    fully replaced. Raises :class:`DemonstrationError` if the demonstration is invalid
    (its validation is re-run), starts before t = 0 s, or its metadata is not JSON.
    """
    path = Path(path)
    try:
        demo = _checked_for_writing(demo)
        metadata_json = _encode_metadata(demo.metadata)
    except DemonstrationError as e:
        raise DemonstrationError(f"{path}: not written: {e}") from e
    return atomic_write(path, lambda stream: _write_mcap(demo, metadata_json, stream))


# --- decoding ------------------------------------------------------------------------


@dataclasses.dataclass
class _RawFile:
    """What an MCAP file holds, before interpretation."""

    messages: dict[str, list[tuple[int, bytes]]]  # topic -> [(log time ns, payload)]
    metadata: dict[str, dict[str, str]]  # record name -> key/value pairs


def _check_magic(path: Path) -> None:
    try:
        with path.open("rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except FileNotFoundError:
        raise DemonstrationError(f"{path}: no such demonstration file") from None
    except IsADirectoryError:
        raise DemonstrationError(f"{path}: is a folder, not a demonstration file") from None
    except OSError as e:
        raise DemonstrationError(f"{path}: cannot be opened ({e.strerror})") from e
    if not head:
        raise DemonstrationError(f"{path}: the file is empty; record the demonstration again")
    if head != MCAP_MAGIC:
        raise DemonstrationError(
            f"{path}: not an MCAP file (it does not start with the MCAP magic bytes); "
            "choose a demonstration file (.mcap)"
        )


def _read_raw(path: Path) -> _RawFile:
    """All messages and metadata of the file, in one linear pass.

    Linear on purpose: mcap's seeking reader (``make_reader`` on a file) goes through
    the summary's indexes and never checks the data section's CRC, so a damaged
    metadata record would be read silently. The stream reader checks every chunk CRC
    and the data-section CRC, and must reach the footer, so a file cut anywhere fails.
    """
    _check_magic(path)
    messages: dict[str, list[tuple[int, bytes]]] = {}
    metadata: dict[str, dict[str, str]] = {}
    topics: dict[int, str] = {}
    complete = False
    try:
        with path.open("rb") as f:
            # No record can be longer than the file: refuse absurd lengths early.
            reader = StreamReader(f, validate_crcs=True, record_size_limit=path.stat().st_size)
            for record in reader.records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message):
                    messages.setdefault(topics[record.channel_id], []).append((record.log_time, record.data))
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    complete = True
    except Exception as e:  # noqa: BLE001 - the mcap reader raises many types (McapError,
        # EndOfFile, CRCValidationError, struct.error, zstd/lz4 errors, KeyError, ...).
        raise DemonstrationError(
            f"{path}: the MCAP file is damaged or truncated and cannot be read "
            f"({type(e).__name__}: {e}); record the demonstration again or restore a copy"
        ) from e
    if not complete:
        raise DemonstrationError(f"{path}: the MCAP file is truncated (it ends before its footer)")
    for per_topic in messages.values():
        per_topic.sort(key=lambda item: item[0])  # stable: equal times keep file order
    return _RawFile(messages, metadata)


def _decode(path: Path, topic: str, index: int, payload: bytes) -> dict[str, Any]:
    try:
        message = json.loads(payload)
    except (UnicodeDecodeError, ValueError) as e:
        raise DemonstrationError(f"{path}: message {index} on {topic} is not valid JSON ({e})") from e
    if not isinstance(message, dict):
        raise DemonstrationError(f"{path}: message {index} on {topic} is not a JSON object")
    return message


def _field(path: Path, where: str, message: dict[str, Any], *keys: str) -> Any:
    """``message[k0][k1]...``, or a DemonstrationError naming the missing field."""
    value: Any = message
    for depth, key in enumerate(keys):
        if not isinstance(value, dict) or key not in value:
            name = ".".join(keys[: depth + 1])
            raise DemonstrationError(f"{path}: {where} has no field '{name}'")
        value = value[key]
    return value


def _number(path: Path, where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DemonstrationError(f"{path}: {where}: expected a number, got {value!r}")
    return float(value)


def _pose_from_json(path: Path, where: str, pose: Any, position_key: str, orientation_key: str) -> pin.SE3:
    p = _field(path, where, pose, position_key)
    o = _field(path, where, pose, orientation_key)
    xyz = [_number(path, where, _field(path, where, p, a)) for a in "xyz"]
    quat = [_number(path, where, _field(path, where, o, a)) for a in "xyzw"]
    try:
        return pose_from_xyz_quat(xyz + quat, where)
    except DataError as e:
        raise DemonstrationError(f"{path}: {e}") from e


def _channel(path: Path, raw: _RawFile, topic: str) -> list[tuple[int, dict[str, Any]]]:
    return [(t_ns, _decode(path, topic, i, data)) for i, (t_ns, data) in enumerate(raw.messages.get(topic, []))]


def _require_topics(path: Path, raw: _RawFile) -> None:
    missing = [topic for topic in REQUIRED_TOPICS if not raw.messages.get(topic)]
    if missing:
        raise DemonstrationError(
            f"{path}: no messages on the required channel(s) {', '.join(missing)}; "
            "the file is not a cvfd demonstration or was cut short"
        )


def _header(path: Path, raw: _RawFile) -> dict[str, str]:
    header = raw.metadata.get(METADATA_RECORD)
    if header is None:
        raise DemonstrationError(f"{path}: no '{METADATA_RECORD}' metadata record; not a cvfd demonstration")
    version = header.get("format_version")
    if version not in READABLE_VERSIONS:
        raise DemonstrationError(
            f"{path}: format version {version!r}, this cvfd reads versions {list(READABLE_VERSIONS)}; "
            "update cvfd or convert the file"
        )
    if header.get("tcp_frame") != TCP_FRAME:
        raise DemonstrationError(
            f"{path}: poses are of the frame {header.get('tcp_frame')!r}, cvfd needs {TCP_FRAME!r}"
        )
    return header


def _kind(path: Path, header: dict[str, str]) -> TaskKind:
    try:
        return TaskKind(header.get("kind", ""))
    except ValueError:
        valid = ", ".join(k.value for k in TaskKind)
        raise DemonstrationError(
            f"{path}: unknown task kind {header.get('kind')!r} (expected one of {valid})"
        ) from None


def _user_metadata(path: Path, header: dict[str, str]) -> dict[str, Any]:
    try:
        metadata = json.loads(header.get("metadata_json", "{}"))
    except ValueError as e:
        raise DemonstrationError(f"{path}: metadata_json is not valid JSON ({e})") from e
    if not isinstance(metadata, dict):
        raise DemonstrationError(f"{path}: metadata_json must be a JSON object, got {type(metadata).__name__}")
    return metadata


def _check_n_samples(path: Path, header: dict[str, str], n: int) -> None:
    declared = header.get("n_samples")
    if declared != str(n):
        raise DemonstrationError(
            f"{path}: the metadata declares {declared} samples but {TOPIC_TCP_POSE} has {n} messages; "
            "the file is inconsistent"
        )


def _samples(path: Path, raw: _RawFile, start_ns: int) -> tuple[np.ndarray, list[int], list[pin.SE3]]:
    """Sample times (s), log times (ns) and TCP poses from ``/cvfd/tcp_pose``; ``start_ns``:
    the log time of sample time 0 (:func:`recording_start_ns`)."""
    t, t_ns, poses = [], [], []
    for k, (log_ns, msg) in enumerate(_channel(path, raw, TOPIC_TCP_POSE)):
        where = f"{TOPIC_TCP_POSE} message {k}"
        poses.append(_pose_from_json(path, where, _field(path, where, msg, "pose"), "position", "orientation"))
        t.append(_number(path, where, msg["t_s"]) if "t_s" in msg else (log_ns - start_ns) / NS_PER_S)
        t_ns.append(log_ns)
    return np.array(t, dtype=float), t_ns, poses


def _aligned(path: Path, raw: _RawFile, topic: str, t_ns: list[int]) -> list[dict[str, Any]] | None:
    """Messages of an optional per-sample channel, checked one-to-one against the poses."""
    if topic not in raw.messages:
        return None
    messages = _channel(path, raw, topic)
    if len(messages) != len(t_ns):
        raise DemonstrationError(
            f"{path}: {topic} has {len(messages)} messages but {TOPIC_TCP_POSE} has {len(t_ns)}; "
            "every sample needs one of each"
        )
    for k, ((log_ns, _), expected) in enumerate(zip(messages, t_ns)):
        if log_ns != expected:
            raise DemonstrationError(
                f"{path}: {topic} message {k} is at {log_ns / NS_PER_S:.9f} s but pose {k} "
                f"at {expected / NS_PER_S:.9f} s; the channels are out of step"
            )
    return [msg for _, msg in messages]


def _joints(path: Path, raw: _RawFile, t_ns: list[int], version: str) -> np.ndarray | None:
    messages = _aligned(path, raw, TOPIC_JOINT_STATES, t_ns)
    if messages is None:
        return None
    q = np.empty((len(messages), N_JOINTS))
    for k, msg in enumerate(messages):
        where = f"{TOPIC_JOINT_STATES} message {k}"
        try:
            position = arm_positions(msg, version)
        except ValueError as e:
            raise DemonstrationError(f"{path}: {where}: {e}") from None
        q[k] = [_number(path, where, x) for x in position]
    return q


def _gripper(path: Path, raw: _RawFile, t_ns: list[int]) -> np.ndarray | None:
    messages = _aligned(path, raw, TOPIC_GRIPPER, t_ns)
    if messages is None:
        return None
    return np.array(
        [
            _number(path, f"{TOPIC_GRIPPER} message {k}", _field(path, f"{TOPIC_GRIPPER} message {k}", m, "width_m"))
            for k, m in enumerate(messages)
        ]
    )


def _task(path: Path, raw: _RawFile) -> TaskInstance:
    messages = _channel(path, raw, TOPIC_TASK_INSTANCE)
    if len(messages) != 1:
        raise DemonstrationError(f"{path}: {TOPIC_TASK_INSTANCE} must hold exactly 1 message, found {len(messages)}")
    entries = _field(path, TOPIC_TASK_INSTANCE, messages[0][1], "objects")
    if not isinstance(entries, list):
        raise DemonstrationError(f"{path}: {TOPIC_TASK_INSTANCE}: 'objects' must be a list")
    objects: dict[str, pin.SE3] = {}
    for i, entry in enumerate(entries):
        name = _field(path, f"{TOPIC_TASK_INSTANCE} object {i}", entry, "name")
        where = f"{TOPIC_TASK_INSTANCE} object {name!r}"
        if name in objects:
            raise DemonstrationError(f"{path}: {where} appears twice")
        objects[name] = _pose_from_json(path, where, _field(path, where, entry, "pose"), "position", "orientation")
    try:
        return TaskInstance(objects)
    except DemonstrationError as e:
        raise DemonstrationError(f"{path}: {TOPIC_TASK_INSTANCE}: {e}") from e


def read_demonstration(path: str | os.PathLike) -> Demonstration:
    """Read a demonstration written by :func:`write_demonstration`.

    Returns a validated :class:`Demonstration`: ``t`` (N,) s, N TCP poses, the task
    instance, ``q`` (N, 7) rad or None, ``gripper_width`` (N,) m or None, kind and
    metadata. Raises :class:`DemonstrationError`, its message starting with the path,
    for any problem: missing file, not MCAP, damaged or truncated, missing channels,
    channels that disagree, malformed messages, invalid poses or samples.
    """
    path = Path(path)
    raw = _read_raw(path)
    _require_topics(path, raw)
    header = _header(path, raw)
    metadata = _user_metadata(path, header)
    try:
        start_ns = recording_start_ns(metadata)
    except DemonstrationError as e:
        raise DemonstrationError(f"{path}: {e}") from e
    t, t_ns, poses = _samples(path, raw, start_ns)
    _check_n_samples(path, header, len(t))
    q = _joints(path, raw, t_ns, header["format_version"])
    width = _gripper(path, raw, t_ns)
    task = _task(path, raw)
    kind = _kind(path, header)
    try:
        return Demonstration(
            t=t, T_base_tcp=tuple(poses), task=task, kind=kind, q=q, gripper_width=width, metadata=metadata
        )
    except DemonstrationError as e:
        raise DemonstrationError(f"{path}: {e}") from e
