"""The camera's scale calibration file: µm per pixel measured from an image of a stage
micrometer (``elps-calibrate-scale``, ``elps.processing.micrometer``), read back by a
protocol's ``camera.um_per_px: FILE`` (docs/calibration.md).

A small JSON object (format ``elps-scale``, version 1)::

    {"format": "elps-scale", "format_version": 1,
     "um_per_px": 1.2503, "standard_error_um_per_px": 0.0004,
     "ci95_um_per_px": [1.2495, 1.2511], "spacing_um": 10.0,
     "period_px": 7.998, "period_standard_error_px": 0.0025, "angle_deg": 12.4,
     "n_lines": 61, "image": "/abs/path/micrometer.png",
     "created_utc": "2026-12-16T18:00:00.000+00:00", "package_version": "0.1.0"}

``um_per_px`` is ``spacing_um / period_px``; the interval is the 95 % interval of that ratio.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from elps.errors import InputError
from elps.files import read_json
from elps.rundir import write_json_atomic

SCALE_FORMAT = "elps-scale"
SCALE_FORMAT_VERSION = 1


@dataclass(frozen=True)
class ScaleCalibration:
    """µm per pixel of a camera, with its uncertainty and how it was measured.

    um_per_px : the scale, µm per pixel.
    standard_error_um_per_px : its standard error, µm per pixel.
    ci95_um_per_px : its 95 % interval (low, high), µm per pixel.
    spacing_um : the micrometer's line spacing, µm (as given).
    period_px : the measured line period, px; period_standard_error_px its standard error.
    angle_deg : the direction across the lines (the normal to the ruling), degrees from the
        image's x axis (0-180).
    n_lines : ruling lines found.
    image : the micrometer image (absolute path).
    created_utc, package_version : when and by which version of elps.
    """

    um_per_px: float
    standard_error_um_per_px: float
    ci95_um_per_px: tuple[float, float]
    spacing_um: float
    period_px: float
    period_standard_error_px: float
    angle_deg: float
    n_lines: int
    image: str
    created_utc: str
    package_version: str

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of the file (format and version first)."""
        data = asdict(self)
        data["ci95_um_per_px"] = list(self.ci95_um_per_px)
        return {"format": SCALE_FORMAT, "format_version": SCALE_FORMAT_VERSION, **data}


_NUMBERS = (
    "um_per_px",
    "standard_error_um_per_px",
    "spacing_um",
    "period_px",
    "period_standard_error_px",
    "angle_deg",
)
_POSITIVE = ("um_per_px", "spacing_um", "period_px")
_NON_NEGATIVE = ("standard_error_um_per_px", "period_standard_error_px")


def save_scale(path: str | Path, scale: ScaleCalibration, *, force: bool = False) -> Path:
    """Write ``scale`` to ``path`` all or nothing (a temporary file renamed into place).

    An existing file is replaced only with ``force``; without it, InputError naming the file.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder; expected a JSON file to write (--out)")
    if path.exists() and not force:
        raise InputError(f"{path}: already exists; give --force to replace it")
    write_json_atomic(path, scale.to_dict())
    return path


def load_scale(path: str | Path) -> ScaleCalibration:
    """Read a scale calibration file; InputError naming the file and the field if it is not
    one (missing, not JSON, another format, a field missing or of the wrong type)."""
    path = Path(path)
    data = read_json(path, "scale calibration file")
    if not isinstance(data, dict) or data.get("format") != SCALE_FORMAT:
        raise InputError(
            f"{path}: not a scale calibration file; expected a JSON object with format "
            f"{SCALE_FORMAT!r} (written by elps-calibrate-scale)"
        )
    version = data.get("format_version")
    if version != SCALE_FORMAT_VERSION:
        raise InputError(
            f"{path}: format_version {version!r}; expected {SCALE_FORMAT_VERSION} (this elps "
            "reads that version)"
        )
    values: dict[str, Any] = {}
    for key in _NUMBERS:
        value = _field(path, data, key)
        if not _is_number(value) or not math.isfinite(value):
            raise InputError(f"{path}: {key} is {value!r}; expected a finite number")
        if key in _POSITIVE and value <= 0:
            raise InputError(f"{path}: {key} is {value!r}; expected a number > 0")
        if key in _NON_NEGATIVE and value < 0:
            raise InputError(f"{path}: {key} is {value!r}; expected a number >= 0")
        values[key] = float(value)
    ci = _field(path, data, "ci95_um_per_px")
    if not (
        isinstance(ci, list)
        and len(ci) == 2
        and all(_is_number(v) and math.isfinite(v) for v in ci)
        and ci[0] <= values["um_per_px"] <= ci[1]
    ):
        raise InputError(
            f"{path}: ci95_um_per_px is {ci!r}; expected [low, high] around um_per_px = "
            f"{values['um_per_px']:g}"
        )
    n_lines = _field(path, data, "n_lines")
    if not isinstance(n_lines, int) or isinstance(n_lines, bool) or n_lines < 2:
        raise InputError(f"{path}: n_lines is {n_lines!r}; expected an integer >= 2")
    texts = {key: _field(path, data, key) for key in ("image", "created_utc", "package_version")}
    for key, value in texts.items():
        if not isinstance(value, str):
            raise InputError(f"{path}: {key} is {value!r}; expected a text")
    return ScaleCalibration(
        **values,
        ci95_um_per_px=(float(ci[0]), float(ci[1])),
        n_lines=n_lines,
        **texts,
    )


def _field(path: Path, data: dict[str, Any], key: str) -> Any:
    if key not in data:
        raise InputError(f"{path}: field {key} missing; expected a scale calibration file")
    return data[key]


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)
