"""Writing a hand-eye result into a configuration file's ``[hal]`` table, safely.

Only the two values change (``hand_eye_position_m``, ``hand_eye_quaternion``); every
other line, comment and table stays as it was, which is checked by parsing the new
text and comparing it with the old before anything is written. A comment line with
the date and the residuals goes above the position (replacing the one an earlier
calibration left). The old file is copied next to it first (``NAME.YYYYmmddTHHMMSSZ.bak``),
then the new text goes to a temporary file in the same folder, is flushed to disk and
checked (``validate``), and atomically replaces the file: at every moment the file on
disk is either the old one or the new one, and the old one survives as the backup.
"""

from __future__ import annotations

import datetime as dt
import os
import re
import shutil
import tempfile
import tomllib
from pathlib import Path
from typing import Callable

import numpy as np
import pinocchio as pin

from cvfd.errors import ConfigError, DataError
from cvfd.screw.se3 import pose_to_xyz_quat

POSITION_KEY = "hand_eye_position_m"
QUATERNION_KEY = "hand_eye_quaternion"
#: The comment line a calibration leaves above the position.
STAMP_PREFIX = "# hand-eye calibrated"
#: Digits written: 1 um for the position, 1e-9 for the quaternion's components.
POSITION_DECIMALS = 6
QUATERNION_DECIMALS = 9

_TABLE_HEADER = re.compile(r"^\s*\[")
_HAL_HEADER = re.compile(r"^\s*\[\s*hal\s*\]\s*(#.*)?$")


def _key_line(key: str) -> re.Pattern:
    return re.compile(rf"^(\s*){key}\s*=")


def _hal_lines(lines: list[str], path: Path) -> range:
    """Indices of the lines of the ``[hal]`` table (its header excluded)."""
    starts = [i for i, line in enumerate(lines) if _HAL_HEADER.match(line)]
    if len(starts) != 1:
        raise ConfigError(f"{path}: expected one [hal] table, found {len(starts)}")
    end = next((i for i in range(starts[0] + 1, len(lines)) if _TABLE_HEADER.match(lines[i])), len(lines))
    return range(starts[0] + 1, end)


def _find_key(lines: list[str], table: range, key: str, path: Path) -> int:
    found = [i for i in table if _key_line(key).match(lines[i])]
    if len(found) != 1:
        raise ConfigError(f"{path}: [hal] should have one line '{key} = [...]', found {len(found)}")
    return found[0]


def _array(values: np.ndarray, decimals: int) -> str:
    return "[" + ", ".join(f"{v:.{decimals}f}" for v in values) + "]"


def updated_text(text: str, T_hand_cam: pin.SE3, note: str, path: Path) -> str:
    """``text`` of a configuration file with the ``[hal]`` hand-eye values set to
    ``T_hand_cam`` and a stamp comment ``note`` above them. Raises :class:`ConfigError`
    if the table lacks the keys, or if anything else would change."""
    try:
        old = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from e
    hal = old.get("hal")
    missing = [k for k in (POSITION_KEY, QUATERNION_KEY) if not isinstance(hal, dict) or k not in hal]
    if missing:
        raise ConfigError(
            f"{path}: the [hal] table has no {' or '.join(missing)}; add them (as in "
            "config/cvfd.toml) so that the calibration has a place to go, then run it again"
        )
    lines = text.splitlines(keepends=True)
    table = _hal_lines(lines, path)
    xyzquat = pose_to_xyz_quat(T_hand_cam)
    i_pos = _find_key(lines, table, POSITION_KEY, path)
    i_quat = _find_key(lines, table, QUATERNION_KEY, path)
    for i, key, values, decimals in (
        (i_pos, POSITION_KEY, xyzquat[:3], POSITION_DECIMALS),
        (i_quat, QUATERNION_KEY, xyzquat[3:], QUATERNION_DECIMALS),
    ):
        match = _key_line(key).match(lines[i])
        assert match is not None, "_find_key returned a line that matches"
        indent = match.group(1)
        newline = "\n" if lines[i].endswith("\n") else ""
        lines[i] = f"{indent}{key} = {_array(values, decimals)}{newline}"
    stamp = f"{STAMP_PREFIX} {note}\n"
    if i_pos > table.start and lines[i_pos - 1].lstrip().startswith(STAMP_PREFIX):
        lines[i_pos - 1] = stamp
    else:
        lines.insert(i_pos, stamp)
    new_text = "".join(lines)
    _check_only_hand_eye_changed(old, new_text, xyzquat, path)
    return new_text


def _check_only_hand_eye_changed(old: dict, new_text: str, xyzquat: np.ndarray, path: Path) -> None:
    try:
        new = tomllib.loads(new_text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(
            f"{path}: the hand-eye values could not be replaced line by line (is one of them "
            f"written over several lines?): {e}; edit them by hand"
        ) from e
    new_hal, old_hal = dict(new.get("hal", {})), dict(old["hal"])
    ok = np.allclose(new_hal.pop(POSITION_KEY), xyzquat[:3], atol=10.0**-POSITION_DECIMALS) and np.allclose(
        new_hal.pop(QUATERNION_KEY), xyzquat[3:], atol=10.0**-QUATERNION_DECIMALS
    )
    old_hal.pop(POSITION_KEY)
    old_hal.pop(QUATERNION_KEY)
    if (
        not ok
        or new_hal != old_hal
        or {k: v for k, v in new.items() if k != "hal"} != {k: v for k, v in old.items() if k != "hal"}
    ):
        raise ConfigError(f"{path}: replacing the hand-eye lines would change other settings; edit them by hand")


def _backup_path(path: Path, now: dt.datetime) -> Path:
    stamp = now.strftime("%Y%m%dT%H%M%SZ")
    candidate = path.with_name(f"{path.name}.{stamp}.bak")
    n = 1
    while candidate.exists():
        candidate = path.with_name(f"{path.name}.{stamp}-{n}.bak")
        n += 1
    return candidate


def write_hand_eye(
    path: str | Path,
    T_hand_cam: pin.SE3,
    note: str,
    validate: Callable[[Path], object] | None = None,
    now: dt.datetime | None = None,
) -> Path:
    """Set the ``[hal]`` hand-eye of the configuration file ``path`` to ``T_hand_cam``
    with the stamp ``note`` (see the module's description); returns the backup's path.

    ``validate(tmp_path)`` is called on the new file before it replaces the old one
    (e.g. the full configuration loader): if it raises, nothing changes but the backup.
    Raises :class:`ConfigError` (the file is left untouched) if the file cannot be
    read, lacks the keys, or would change elsewhere."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"configuration file {path} cannot be read: {e}") from e
    new_text = updated_text(text, T_hand_cam, note, path)
    now = now or dt.datetime.now(dt.timezone.utc)
    backup = _backup_path(path, now)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(new_text)
            f.flush()
            os.fsync(f.fileno())
        shutil.copymode(path, tmp)
        if validate is not None:
            validate(tmp)
        shutil.copy2(path, backup)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)
    return backup


def _fsync_folder(folder: Path) -> None:
    """Make the rename durable (POSIX: the folder entry is data of the folder)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def stamp_note(result, now: dt.datetime) -> str:
    """The stamp comment's text for a :class:`~cvfd.calibration.hand_eye.HandEyeResult`."""
    r = result.residuals
    return (
        f"{now.strftime('%Y-%m-%d %H:%M')} UTC by cvfd calibrate hand-eye: {result.method}, "
        f"{result.n_poses} views, board spread {r.translation_rms_m * 1e3:.2f} mm / "
        f"{np.degrees(r.rotation_rms_rad):.3f} deg RMS, reprojection {r.reprojection_rms_px:.2f} px RMS"
    )


def write_result(
    path: str | Path,
    result,
    config,
    force: bool = False,
    validate: Callable[[Path], object] | None = None,
    now: dt.datetime | None = None,
) -> Path:
    """Write a :class:`~cvfd.calibration.hand_eye.HandEyeResult` into ``path``'s
    ``[hal]`` table (:func:`write_hand_eye`), unless its residuals are above
    ``config``'s (a :class:`~cvfd.calibration.hand_eye.HandEyeConfig`) limits: then
    :class:`DataError` and nothing is written, unless ``force``. Returns the backup."""
    problems = result.problems(config)
    if problems and not force:
        raise DataError(
            "hand-eye: not written, the result is not good enough: "
            + "; ".join(problems)
            + ". Check that the board is flat and fixed and its spec matches the print, then calibrate "
            "again (or write it anyway with --force)"
        )
    now = now or dt.datetime.now(dt.timezone.utc)
    return write_hand_eye(path, result.T_hand_cam, stamp_note(result, now), validate, now)
