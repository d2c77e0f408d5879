"""The offset-free law for a firmware: its gains as a C header and one tick in plain C.

The explicit law of ``control.offset_free`` is, per tick (no command delay, as on the board):

    u  = clamp(Fy Yd - Fx xa, +-U_LIMIT_V)            Yd: references k+1..k+Hp, (Hp p,)
    xa = Ad xa + B u + L y                            Ad = A - L Ca

with xa = [x~; d~; z~] the augmented estimate (NA = n + nd + nf values; z~ the past outputs
of the moving average on y that the observer models, ``offset_free._observer_model``: y is
the firmware's averaged p1, p2, as the host loop's is). ``format_offset_free_header``
writes Fy, Fx, Ad, B, L, Ca and the sizes as C arrays of ``elps_real`` (``double`` unless the
firmware defines ``ELPS_REAL`` before including it, e.g. as float) printed with 17 significant
digits, so that a double reads back exactly the designed value. ``C_SOURCE`` is the tick
(``elps_offset_free_step``) and the start (``elps_offset_free_init``: xa at the observer's
fixed point for constant outputs, given as ``X0_PER_Y``, the (NA, p) matrix
(I - Ad)^-1 L). ``write_c_reference`` writes both files into a folder; the tests compile them
with gcc and check them against ``OffsetFreeMPC`` within 1e-9.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from elps.acquisition.control.offset_free import OffsetFreeDesign

HEADER_NAME = "elps_offset_free.h"
SOURCE_NAME = "elps_offset_free.c"

C_SOURCE = """\
/* One tick of the ELPS offset-free MPC (elps.acquisition.control.offset_free_c). */
#include "elps_offset_free.h"

/* xa = X0_PER_Y y: the observer's fixed point for constant outputs y and u = 0. */
void elps_offset_free_init(elps_real xa[NA], const elps_real y[P])
{
    for (int i = 0; i < NA; i++) {
        elps_real s = 0;
        for (int j = 0; j < P; j++) s += X0_PER_Y[i][j] * y[j];
        xa[i] = s;
    }
}

/* u = clamp(Fy Yd - Fx xa), then xa = Ad xa + B u + L y. Yd holds the references of the
   next HP ticks, [dP, Pavg] each, in order. */
void elps_offset_free_step(elps_real xa[NA], const elps_real y[P], const elps_real Yd[HP * P],
                           elps_real u[M])
{
    for (int i = 0; i < M; i++) {
        elps_real s = 0;
        for (int j = 0; j < HP * P; j++) s += Fy[i][j] * Yd[j];
        for (int j = 0; j < NA; j++) s -= Fx[i][j] * xa[j];
        u[i] = s > U_LIMIT_V ? U_LIMIT_V : (s < -U_LIMIT_V ? -U_LIMIT_V : s);
    }
    elps_real next[NA];
    for (int i = 0; i < NA; i++) {
        elps_real s = 0;
        for (int j = 0; j < NA; j++) s += Ad[i][j] * xa[j];
        for (int j = 0; j < M; j++) s += B[i][j] * u[j];
        for (int j = 0; j < P; j++) s += L[i][j] * y[j];
        next[i] = s;
    }
    for (int i = 0; i < NA; i++) xa[i] = next[i];
}
"""


def _array(name: str, a: np.ndarray) -> str:
    rows = [", ".join(f"{v:.17g}" for v in row) for row in np.atleast_2d(a)]
    body = ",\n    ".join("{" + row + "}" for row in rows)
    shape = np.atleast_2d(a).shape
    return f"static const elps_real {name}[{shape[0]}][{shape[1]}] = {{\n    {body}\n}};"


def format_offset_free_header(design: OffsetFreeDesign, u_limit_V: float, comment: str = "") -> str:
    """The C header of ``design``'s explicit law (module docstring); ``comment`` on top."""
    na, m = design.B.shape
    p = design.Ca.shape[0]
    Ad = design.A - design.L @ design.Ca
    X0_PER_Y = np.linalg.solve(np.eye(na) - Ad, design.L)
    lines = [f"/* {line} */" for line in comment.splitlines() if line.strip()]
    lines += [
        "#ifndef ELPS_OFFSET_FREE_H",
        "#define ELPS_OFFSET_FREE_H",
        "#ifndef ELPS_REAL",
        "#define ELPS_REAL double",
        "#endif",
        "typedef ELPS_REAL elps_real;",
        f"#define NA {na}  /* augmented states: model, disturbances, moving average */",
        f"#define M {m}   /* inputs u1, u2 (V) */",
        f"#define P {p}   /* outputs dP, Pavg (cmH2O) */",
        f"#define HP {design.Hp}  /* prediction horizon (ticks) */",
        f"#define U_LIMIT_V {float(u_limit_V):.17g}",
        "",
    ]
    for name, a in (
        ("Fy", design.Fy),
        ("Fx", design.Fx),
        ("Ad", Ad),
        ("B", design.B),
        ("L", design.L),
        ("Ca", design.Ca),
        ("X0_PER_Y", X0_PER_Y),
    ):
        lines.append(_array(name, a))
    lines += [
        "",
        "void elps_offset_free_init(elps_real xa[NA], const elps_real y[P]);",
        "void elps_offset_free_step(elps_real xa[NA], const elps_real y[P],",
        "                           const elps_real Yd[HP * P], elps_real u[M]);",
        "#endif",
    ]
    return "\n".join(lines) + "\n"


def write_c_reference(
    design: OffsetFreeDesign, folder: str | Path, u_limit_V: float = 10.0, comment: str = ""
) -> tuple[Path, Path]:
    """Write ``elps_offset_free.h`` (the gains) and ``elps_offset_free.c`` (one tick) into
    ``folder``; returns their paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    header = folder / HEADER_NAME
    source = folder / SOURCE_NAME
    header.write_text(format_offset_free_header(design, u_limit_V, comment))
    source.write_text(C_SOURCE)
    return header, source


__all__ = ["C_SOURCE", "format_offset_free_header", "write_c_reference"]
