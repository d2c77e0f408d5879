"""The C header of controller gains compiled into the original firmware.

The authors printed their gains from MATLAB as C arrays; the chipKIT firmware includes them.
The layout written and read here::

    #define n 6          /* states */
    #define m 2          /* inputs: u1, u2 (V) */
    #define p 2          /* outputs: dP, Pavg (cmH2O) */
    #define Hp 5         /* prediction horizon (samples) */
    float G[6][6] = { a, b, ... };
    float H[6][2] = { ... };
    float C[2][6] = { ... };
    float L[6][2] = { ... };
    float Kca[10][6] = { ... };
    float K1[2][10] = { ... };

with G, H, C of Eq. 1, L of Eq. 8, Kca of Eq. 5 and K1 the applied rows of Eq. 7, row-major.
Values are the float32 nearest each designed value, printed with 9 significant digits, so
that a C compiler reading them gets exactly that float32. The parser accepts flat or nested
brace lists, ``f`` suffixes, ``const``/``static`` qualifiers and C comments.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from elps.acquisition.control.model import ModelDimensions
from elps.acquisition.control.mpc import MPCGains
from elps.errors import InputError

MATRICES = ("G", "H", "C", "L", "Kca", "K1")
DEFINES = ("n", "m", "p", "Hp")

_COMMENT = re.compile(r"/\*.*?\*/|//[^\n]*", re.S)
_DEFINE = re.compile(r"^\s*#\s*define\s+(\w+)\s+(\S+)", re.M)
_ARRAY = re.compile(
    r"(?:\b(?:static|const)\s+)*\bfloat\s+(\w+)\s*\[\s*(\d+)\s*\]\s*\[\s*(\d+)\s*\]\s*=\s*"
    r"\{(.*?)\}\s*;",
    re.S,
)
_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?[fF]?$")


@dataclass(frozen=True, eq=False)
class FirmwareGains(ModelDimensions):
    """The firmware's matrices: G (n, n), H (n, m), C (p, n), L (n, p), Kca (Hp*p, n),
    K1 (m, Hp*p), and the horizon Hp (samples)."""

    G: np.ndarray
    H: np.ndarray
    C: np.ndarray
    L: np.ndarray
    Kca: np.ndarray
    K1: np.ndarray
    Hp: int

    def __post_init__(self) -> None:
        n, m, p = self.G.shape[0], self.H.shape[1], self.C.shape[0]
        expected = {
            "G": (n, n),
            "H": (n, m),
            "C": (p, n),
            "L": (n, p),
            "Kca": (self.Hp * p, n),
            "K1": (m, self.Hp * p),
        }
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise InputError(
                    f"{name}: expected shape {shape} for n={n}, m={m}, p={p}, Hp={self.Hp}, "
                    f"got {getattr(self, name).shape}"
                )

    @classmethod
    def from_design(cls, gains: MPCGains, L: np.ndarray) -> FirmwareGains:
        """The firmware's matrices of an MPC design (``design_mpc``) and observer gain L."""
        model = gains.model
        return cls(
            G=np.asarray(model.G, float),
            H=np.asarray(model.H, float),
            C=np.asarray(model.C, float),
            L=np.asarray(L, float),
            Kca=np.asarray(gains.Kca, float),
            K1=np.asarray(gains.K1, float),
            Hp=gains.Hp,
        )


def format_header(gains: FirmwareGains, comment: str = "") -> str:
    """The C header text for ``gains``; ``comment`` (one or more lines) goes on top."""
    lines = [f"/* {line} */" for line in comment.splitlines() if line.strip()]
    lines += [
        f"#define n {gains.n}",
        f"#define m {gains.m}",
        f"#define p {gains.p}",
        f"#define Hp {gains.Hp}",
        "",
    ]
    for name in MATRICES:
        a = getattr(gains, name)
        rows = [", ".join(f"{v:.9g}" for v in row) for row in a.astype(np.float32)]
        body = ",\n    ".join(rows)
        lines.append(f"float {name}[{a.shape[0]}][{a.shape[1]}] = {{\n    {body}\n}};")
    return "\n".join(lines) + "\n"


def write_header(path: str | Path, gains: FirmwareGains, comment: str = "") -> Path:
    """Write ``format_header(gains, comment)`` to ``path``; returns the path."""
    path = Path(path)
    path.write_text(format_header(gains, comment))
    return path


def parse_header(text: str, source: str = "<header>") -> FirmwareGains:
    """Read G, H, C, L, Kca, K1 and Hp from C header text (``source`` names it in errors).

    The ``#define``s n, m, p, Hp are checked against the array sizes when present; Hp is
    required (or inferred from Kca and C when absent).
    """
    text = _COMMENT.sub(" ", text)
    defines: dict[str, int] = {}
    for name, value in _DEFINE.findall(text):
        if name in DEFINES:
            try:
                defines[name] = int(value)
            except ValueError:
                raise InputError(
                    f"{source}: #define {name}: expected an integer, got {value!r}"
                ) from None
    arrays: dict[str, np.ndarray] = {}
    for name, rows, cols, body in _ARRAY.findall(text):
        if name not in MATRICES:
            continue
        shape = (int(rows), int(cols))
        tokens = [t.strip() for t in body.replace("{", ",").replace("}", ",").split(",")]
        tokens = [t for t in tokens if t]
        bad = [t for t in tokens if not _NUMBER.match(t)]
        if bad:
            raise InputError(f"{source}: {name}: expected numbers, got {bad[0]!r}")
        if len(tokens) != shape[0] * shape[1]:
            raise InputError(
                f"{source}: {name}[{shape[0]}][{shape[1]}]: expected "
                f"{shape[0] * shape[1]} values, got {len(tokens)}"
            )
        arrays[name] = np.array([float(t.rstrip("fF")) for t in tokens]).reshape(shape)
    missing = [name for name in MATRICES if name not in arrays]
    if missing:
        raise InputError(
            f"{source}: expected float arrays {', '.join(MATRICES)}; missing {', '.join(missing)}"
        )
    p = arrays["C"].shape[0]
    Hp = defines.get("Hp", arrays["Kca"].shape[0] // p if p else 0)
    gains = FirmwareGains(Hp=Hp, **arrays)
    for name in ("n", "m", "p"):
        if name in defines and defines[name] != getattr(gains, name):
            raise InputError(
                f"{source}: #define {name} {defines[name]} does not match the arrays "
                f"({name} = {getattr(gains, name)})"
            )
    return gains


def read_header(path: str | Path) -> FirmwareGains:
    """``parse_header`` of a file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"{path}: cannot read the gains header ({exc.strerror})") from None
    return parse_header(text, str(path))
