"""The model library the emulated controller serves to libfranka (``LoadModelLibrary``).

libfranka never computes the Panda's kinematics or dynamics itself: on ``Robot::loadModel()`` it asks the
controller for a shared library, writes the bytes to a temporary file, ``dlopen``\\ s it and resolves 30 C
functions (``O_T_J1`` .. ``O_T_J9``, the Jacobians ``O_J_J*`` and ``Ji_J_J*``, ``M_NE``, ``c_NE``, ``g_NE``;
the signatures are libfranka's ``libfcimodels.h``). panda-python's ``Panda()`` loads it whatever it is
used for. This module writes a stand-in in C and compiles it with the machine's C compiler, once per
source (cached by its hash). Behind the emulator nothing uses it: cvfd computes its own kinematics with
pinocchio, and the simulated arm follows position commands exactly; so every frame is the identity, every
Jacobian zero, the mass matrix the identity, Coriolis and gravity zero (the real controller compensates
gravity itself). A controller that needs the model (panda-python's Cartesian impedance) would not work
against the emulator.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from cvfd.errors import ConfigError


def _source() -> str:
    """C source of the 30 functions libfranka 0.9.2 resolves (column-major outputs)."""
    lines = [
        "/* Stand-in Panda model for the emulated controller (sim_backend.franka_emulator). */",
        "#include <string.h>",
        "static void identity(double *out) { memset(out, 0, 16 * sizeof(double));"
        " out[0] = out[5] = out[10] = out[15] = 1.0; }",
        "static void zeros(double *out, int n) { memset(out, 0, (size_t)n * sizeof(double)); }",
        "void Ji_J_J1(double *out) { zeros(out, 42); }",
        "void O_J_J1(double *out) { zeros(out, 42); }",
    ]
    for k in range(2, 9):
        lines += [
            f"void Ji_J_J{k}(const double *q, double *out) {{ (void)q; zeros(out, 42); }}",
            f"void O_J_J{k}(const double *q, double *out) {{ (void)q; zeros(out, 42); }}",
        ]
    for k in range(1, 9):
        lines.append(f"void O_T_J{k}(const double *q, double *out) {{ (void)q; identity(out); }}")
    lines += [
        "void Ji_J_J9(const double *q, const double *F_T_EE, double *out) { (void)q; (void)F_T_EE; zeros(out, 42); }",
        "void O_J_J9(const double *q, const double *F_T_EE, double *out) { (void)q; (void)F_T_EE; zeros(out, 42); }",
        "void O_T_J9(const double *q, const double *F_T_EE, double *out) { (void)q; (void)F_T_EE; identity(out); }",
        "void M_NE(const double *q, const double *I_load, double m_load, const double *F_x_Cload, double *out)"
        " { (void)q; (void)I_load; (void)m_load; (void)F_x_Cload; zeros(out, 49);"
        " for (int i = 0; i < 7; ++i) out[i * 8] = 1.0; }",
        "void c_NE(const double *q, const double *dq, const double *I_load, double m_load,"
        " const double *F_x_Cload, double *out)"
        " { (void)q; (void)dq; (void)I_load; (void)m_load; (void)F_x_Cload; zeros(out, 7); }",
        "void g_NE(const double *q, const double *g_earth, double m_load, const double *F_x_Cload, double *out)"
        " { (void)q; (void)g_earth; (void)m_load; (void)F_x_Cload; zeros(out, 7); }",
    ]
    return "\n".join(lines) + "\n"


#: The C functions libfranka 0.9.2 looks up in the library (all 30 must be there).
SYMBOLS = (
    *(f"{family}{k}" for family in ("Ji_J_J", "O_J_J", "O_T_J") for k in range(1, 10)),
    "M_NE",
    "c_NE",
    "g_NE",
)


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "cvfd" / "franka-emulator"


def model_library_path(cache_dir: Path | None = None) -> Path:
    """The compiled library (built on first use, then reused while the source is the same).

    Raises :class:`~cvfd.errors.ConfigError` when no C compiler is found or it fails."""
    source = _source()
    digest = hashlib.sha256(source.encode()).hexdigest()[:16]
    folder = cache_dir if cache_dir is not None else _cache_dir()
    target = folder / f"libfcimodels-stub-{digest}.so"
    if target.is_file():
        return target
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        raise ConfigError(
            "the emulated Franka controller compiles the model library libfranka loads, and no C compiler "
            "was found: install one (apt-get install gcc) or set CC"
        )
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        c_file, built = Path(tmp) / "model.c", Path(tmp) / "model.so"
        c_file.write_text(source)
        done = subprocess.run(
            [compiler, "-shared", "-fPIC", "-O1", "-o", str(built), str(c_file)], capture_output=True, text=True
        )
        if done.returncode != 0:
            raise ConfigError(f"compiling the emulator's model library with {compiler} failed:\n{done.stderr}")
        os.replace(built, target)  # atomic: a parallel build loses nothing
    return target


def model_library_bytes(cache_dir: Path | None = None) -> bytes:
    """The library's bytes, as the controller sends them (:func:`model_library_path`)."""
    return model_library_path(cache_dir).read_bytes()
