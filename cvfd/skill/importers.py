"""Importers of demonstrations and task instances from plain text files.

- Joint CSV (a robot recording): columns ``t, q1..q7[, width]``; t in s, q in rad,
  width in m. TCP poses are the forward kinematics of the Panda model.
- Pose CSV (a motion tracker): columns ``t, x, y, z, qx, qy, qz, qw``; t in s, position
  in m, unit quaternion scalar last. No joints, no gripper signal.
- Stacked-matrix CSV: 4 rows of 4 numbers per 4x4 homogeneous transform (kinlib's
  demonstration files).
- Task-instance JSON: ``{"objects": {"pod": {"position": [x, y, z],
  "quaternion": [qx, qy, qz, qw]}, ...}}``.

A CSV may start with one header row (a first row without any number in it); blank
lines are ignored. Every problem raises :class:`DemonstrationError` naming the file and,
for CSVs, the line number (1-based, as an editor shows it).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from cvfd.errors import DataError, DemonstrationError
from cvfd.screw.se3 import pose_from_matrix, pose_from_xyz_quat, pose_to_json
from cvfd.skill.demo_io import atomic_write
from cvfd.skill.demonstration import ARM_JOINTS, ArmKinematics, Demonstration, TaskInstance, TaskKind

JOINT_COLUMNS = ("t", "q1", "q2", "q3", "q4", "q5", "q6", "q7")
JOINT_WIDTH_COLUMNS = JOINT_COLUMNS + ("width",)
POSE_COLUMNS = ("t", "x", "y", "z", "qx", "qy", "qz", "qw")
MATRIX_COLUMNS = ("c1", "c2", "c3", "c4")
#: Rows per stacked homogeneous matrix.
MATRIX_ROWS = 4
#: A demonstration needs at least this many samples (a start and an end).
MIN_SAMPLES = 2
#: Column of the timestamps in the demonstration CSVs.
T_COLUMN = 0
#: Columns of the joint angles in a joint CSV.
Q_SLICE = slice(1, 1 + len(ARM_JOINTS))
#: Column of the gripper width in a joint CSV that has one.
WIDTH_COLUMN = len(JOINT_COLUMNS)
#: Encoding of the text files; "-sig" drops the byte-order mark spreadsheets write.
TEXT_ENCODING = "utf-8-sig"
#: Indentation of the task-instance JSON files.
INDENT = "  "


@dataclass(frozen=True)
class _Table:
    """Numeric rows of a CSV: ``values`` (N, C) and the file line of each row."""

    path: Path
    columns: tuple[str, ...]
    values: np.ndarray
    lines: tuple[int, ...]

    def where(self, row: int) -> str:
        return f"{self.path}, line {self.lines[row]}"


# --- text and CSV --------------------------------------------------------------------


def _read_text(path: Path, what: str) -> str:
    try:
        return path.read_text(encoding=TEXT_ENCODING)
    except FileNotFoundError:
        raise DemonstrationError(f"{path}: no such {what} file") from None
    except IsADirectoryError:
        raise DemonstrationError(f"{path}: is a folder, not a {what} file") from None
    except UnicodeDecodeError as e:
        raise DemonstrationError(f"{path}: not a UTF-8 text file (byte {e.start}); expected a {what} file") from e
    except OSError as e:
        raise DemonstrationError(f"{path}: cannot be read ({e.strerror})") from e


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def _split_rows(text: str) -> list[tuple[int, list[str]]]:
    """(line number, cells) of the non-blank lines."""
    return [(n, [c.strip() for c in line.split(",")]) for n, line in enumerate(text.splitlines(), 1) if line.strip()]


def _column_names(path: Path, line: int, n_cells: int, layouts: Sequence[tuple[str, ...]]) -> tuple[str, ...]:
    for layout in layouts:
        if len(layout) == n_cells:
            return layout
    expected = " or ".join(f"{len(c)} ({','.join(c)})" for c in layouts)
    raise DemonstrationError(f"{path}, line {line}: expected {expected} columns, got {n_cells}")


def _parse_row(path: Path, line: int, cells: list[str], columns: tuple[str, ...]) -> list[float]:
    if len(cells) != len(columns):
        raise DemonstrationError(
            f"{path}, line {line}: expected {len(columns)} columns ({','.join(columns)}) "
            f"like the lines before, got {len(cells)}"
        )
    values = []
    for cell, column in zip(cells, columns):
        try:
            value = float(cell)
        except ValueError:
            raise DemonstrationError(f"{path}, line {line}, column {column}: {cell!r} is not a number") from None
        if not np.isfinite(value):
            raise DemonstrationError(f"{path}, line {line}, column {column}: {cell!r} is NaN or infinite")
        values.append(value)
    return values


def _read_table(path: Path, layouts: Sequence[tuple[str, ...]], what: str) -> _Table:
    """Numeric CSV rows whose column count matches one of ``layouts`` (names per column)."""
    rows = _split_rows(_read_text(path, what))
    # A header has no number at all; a first row with some numbers is data with a typo
    # and must be reported, not silently dropped.
    if rows and not any(_is_number(c) for c in rows[0][1]):
        rows = rows[1:]
    if not rows:
        raise DemonstrationError(f"{path}: the {what} file has no data rows")
    first_line, first_cells = rows[0]
    columns = _column_names(path, first_line, len(first_cells), layouts)
    values = np.array([_parse_row(path, n, cells, columns) for n, cells in rows], dtype=float)
    return _Table(path, columns, values.reshape(len(rows), len(columns)), tuple(n for n, _ in rows))


def _check_samples(table: _Table) -> np.ndarray:
    """Timestamps (N,) s of a demonstration table: at least 2, strictly increasing."""
    if len(table.values) < MIN_SAMPLES:
        raise DemonstrationError(
            f"{table.path}: {len(table.values)} data row(s); a demonstration needs at least {MIN_SAMPLES}"
        )
    t = table.values[:, T_COLUMN]
    not_after = np.flatnonzero(np.diff(t) <= 0.0)
    if not_after.size:
        k = not_after[0]
        raise DemonstrationError(
            f"{table.where(k + 1)}: t = {t[k + 1]:.6f} s does not come after "
            f"t = {t[k]:.6f} s on line {table.lines[k]}; timestamps must strictly increase"
        )
    return t


def _check_joint_limits(table: _Table, model: ArmKinematics) -> np.ndarray:
    q = table.values[:, Q_SLICE]
    lo, hi = np.asarray(model.limits.q_min), np.asarray(model.limits.q_max)
    outside = (q < lo) | (q > hi)
    if outside.any():
        row, j = np.argwhere(outside)[0]
        raise DemonstrationError(
            f"{table.where(row)}: joint {JOINT_COLUMNS[Q_SLICE][j]} ({ARM_JOINTS[j]}) = {q[row, j]:.4f} rad "
            f"is outside its range [{lo[j]:.4f}, {hi[j]:.4f}] rad"
        )
    return q


def _check_widths(table: _Table) -> np.ndarray | None:
    if table.columns != JOINT_WIDTH_COLUMNS:
        return None
    width = table.values[:, WIDTH_COLUMN]
    negative = np.flatnonzero(width < 0.0)
    if negative.size:
        row = negative[0]
        raise DemonstrationError(f"{table.where(row)}: gripper width {width[row]} m is negative")
    return width


def _demonstration(path: Path, **fields: Any) -> Demonstration:
    try:
        return Demonstration(**fields)
    except DemonstrationError as e:
        raise DemonstrationError(f"{path}: {e}") from e


# --- demonstrations ------------------------------------------------------------------


def import_joint_csv(
    path: str | os.PathLike,
    model: ArmKinematics,
    task: TaskInstance,
    kind: TaskKind = TaskKind.OTHER,
    metadata: dict[str, Any] | None = None,
) -> Demonstration:
    """Demonstration from a joint CSV: N rows ``t, q1..q7[, width]`` (s, rad, m).

    TCP poses are ``model.fk(q)`` per row. The result has ``q`` (N, 7) rad and
    ``gripper_width`` (N,) m (None without the width column). Raises
    :class:`DemonstrationError` naming file and line for a wrong column count, a
    non-numeric, NaN or infinite cell, timestamps that do not strictly increase, a
    joint outside ``model.limits``, a negative width, fewer than 2 rows or no rows.
    """
    path = Path(path)
    table = _read_table(path, (JOINT_COLUMNS, JOINT_WIDTH_COLUMNS), "joint CSV")
    t = _check_samples(table)
    q = _check_joint_limits(table, model)
    width = _check_widths(table)
    poses = tuple(model.fk(qk) for qk in q)
    return _demonstration(
        path, t=t, T_base_tcp=poses, task=task, kind=kind, q=q, gripper_width=width, metadata=dict(metadata or {})
    )


def import_pose_csv(
    path: str | os.PathLike,
    task: TaskInstance,
    kind: TaskKind = TaskKind.OTHER,
    metadata: dict[str, Any] | None = None,
) -> Demonstration:
    """Demonstration from a pose CSV: N rows ``t, x, y, z, qx, qy, qz, qw`` (s, m, unit
    quaternion scalar last), e.g. a motion tracker's export. No joints, no gripper.

    Quaternions within ``se3.QUATERNION_NORM_TOLERANCE`` of unit norm are normalised;
    others, and the problems :func:`import_joint_csv` lists, raise
    :class:`DemonstrationError` naming file and line.
    """
    path = Path(path)
    table = _read_table(path, (POSE_COLUMNS,), "pose CSV")
    t = _check_samples(table)
    poses = []
    for row, xyzquat in enumerate(table.values[:, T_COLUMN + 1 :]):
        try:
            poses.append(pose_from_xyz_quat(xyzquat, "pose"))
        except DataError as e:
            raise DemonstrationError(f"{table.where(row)}: {e}") from e
    return _demonstration(path, t=t, T_base_tcp=tuple(poses), task=task, kind=kind, metadata=dict(metadata or {}))


def read_stacked_matrices_csv(path: str | os.PathLike) -> list[pin.SE3]:
    """Poses from a CSV of stacked 4x4 homogeneous matrices (4 rows of 4 numbers each,
    translation in m), in file order. Raises :class:`DemonstrationError` if the number
    of rows is not a multiple of 4 or a matrix is not a rigid transform."""
    path = Path(path)
    table = _read_table(path, (MATRIX_COLUMNS,), "matrix CSV")
    n_rows = len(table.values)
    if n_rows % MATRIX_ROWS:
        raise DemonstrationError(
            f"{path}: {n_rows} rows is not a multiple of {MATRIX_ROWS}; each pose is a 4x4 matrix "
            f"(the last one, from line {table.lines[n_rows - n_rows % MATRIX_ROWS]}, is incomplete)"
        )
    poses = []
    for k, start in enumerate(range(0, n_rows, MATRIX_ROWS)):
        where = f"{path}, lines {table.lines[start]}-{table.lines[start + MATRIX_ROWS - 1]} (matrix {k})"
        try:
            poses.append(pose_from_matrix(table.values[start : start + MATRIX_ROWS], where))
        except DataError as e:
            raise DemonstrationError(str(e)) from e
    return poses


# --- task instances ------------------------------------------------------------------


def _vector(path: Path, name: str, entry: dict[str, Any], key: str, size: int) -> list[float]:
    value = entry.get(key)
    if not (
        isinstance(value, list)
        and len(value) == size
        and all(not isinstance(x, bool) and isinstance(x, (int, float)) for x in value)
    ):
        raise DemonstrationError(f"{path}: object {name!r}: '{key}' must be a list of {size} numbers, got {value!r}")
    return [float(x) for x in value]


def _object_pose(path: Path, name: str, entry: Any) -> pin.SE3:
    if not isinstance(entry, dict):
        raise DemonstrationError(f'{path}: object {name!r} must be {{"position": [...], "quaternion": [...]}}')
    xyz = _vector(path, name, entry, "position", 3)
    quat = _vector(path, name, entry, "quaternion", 4)
    try:
        return pose_from_xyz_quat(xyz + quat, f"object {name!r}")
    except DataError as e:
        raise DemonstrationError(f"{path}: {e}") from e


def read_task_instance_json(path: str | os.PathLike) -> TaskInstance:
    """Task instance from ``{"objects": {name: {"position": [x, y, z] (m),
    "quaternion": [qx, qy, qz, qw]}}}`` (robot base frame). Raises
    :class:`DemonstrationError` naming the file (and the object, where one is at fault)."""
    path = Path(path)
    text = _read_text(path, "task instance JSON")
    try:
        document = json.loads(text)
    except json.JSONDecodeError as e:
        raise DemonstrationError(f"{path}, line {e.lineno}: not valid JSON ({e.msg})") from e
    objects = document.get("objects") if isinstance(document, dict) else None
    if not isinstance(objects, dict):
        raise DemonstrationError(f"{path}: expected a JSON object with an 'objects' object of named poses")
    if not objects:
        raise DemonstrationError(f"{path}: a task instance needs at least one object pose")
    poses = {name: _object_pose(path, name, entry) for name, entry in objects.items()}
    try:
        return TaskInstance(poses)
    except DemonstrationError as e:
        raise DemonstrationError(f"{path}: {e}") from e


def write_task_instance_json(task: TaskInstance, path: str | os.PathLike) -> Path:
    """Write ``task`` in the format :func:`read_task_instance_json` reads (quaternions
    with ``qw >= 0``); atomic (temporary file + rename). Returns the path."""
    # One object per line: compact, yet readable and diffable by a person.
    lines = [f"{INDENT * 2}{json.dumps(name)}: {json.dumps(pose_to_json(T))}" for name, T in task.objects.items()]
    text = "{\n" + f'{INDENT}"objects": {{\n' + ",\n".join(lines) + f"\n{INDENT}}}\n}}\n"
    return atomic_write(path, lambda stream: stream.write(text.encode("utf-8")))
