"""Reference waveforms of a protocol stage: the dP and Pavg set-points the MPC tracks (Eqs. 2-7).

Every waveform is a frozen pydantic model, discriminated by its ``type`` key, with

- ``evaluate(t_s)``: the set-point in cmH2O at times ``t_s`` (s, any shape, measured from the
  start of the stage), vectorised over numpy arrays;
- ``max_frequency_hz()``: the highest frequency the waveform asks the loop to follow, which the
  protocol checks against ``safety.max_waveform_hz`` and ``loop_rate_hz / 10``.

Kinds (all values in cmH2O, times in s, frequencies in Hz, phases in degrees):

- ``constant``: ``value``. A bare number in a protocol is shorthand for it.
- ``step``: ``before`` for t < ``at_s``, ``after`` from t = ``at_s`` on.
- ``ramp``: ``start`` until ``start_s``, linear to ``end`` at ``end_s``, then held. Inside a
  stage, ``end_s`` defaults to the stage's ``duration_s``.
- ``sines``: ``offset + sum_j amplitude_j * sin(2 pi frequency_hz_j t + phase_deg_j)``.
- ``harmonics``: a Fourier series, ``offset + sum_k A_k sin(2 pi k f0 t + phi_k)`` with
  k = 1..K, ``f0 = fundamental_hz``, ``A = amplitudes``, ``phi = phases_deg``.
- ``table``: values read from a CSV file, interpolated linearly in time, holding the first
  value before the first row and the last value after the last row.

Phase convention (sines and harmonics): a component of phase 0 starts at the offset and rises,
phase 90 starts at its crest (a cosine), phase -90 at its trough.

A step or a ramp has no periodic component, so its ``max_frequency_hz`` is 0: like a change of
stage, the controller follows it as a step (Appendix A: settles in about 0.3 s). For a table,
``max_frequency_hz`` is the spectral bandwidth of the data, see ``spectral_bandwidth_hz``.
"""

from __future__ import annotations

import csv
import logging
import math
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    FiniteFloat,
    PrivateAttr,
    ValidationInfo,
    field_serializer,
    model_validator,
)
from pydantic_core import PydanticCustomError

from elps.errors import InputError
from elps.files import read_text

logger = logging.getLogger(__name__)

NonNegativeFinite = Annotated[float, Field(ge=0, allow_inf_nan=False)]
PositiveFinite = Annotated[float, Field(gt=0, allow_inf_nan=False)]

TABLE_ENERGY_FRACTION = 0.99
"""Share of a table's spectral energy (mean removed) that must lie below its max frequency."""

_MAX_SPECTRUM_SAMPLES = 2**22


def field_error(field: str | None, message: str) -> PydanticCustomError:
    """A validation error raised by a validator, about one of the model's fields.

    pydantic places a model validator's error at the model itself; ``ctx["field"]`` (unless
    ``None``) lets the protocol loader point at the field, and its line in the YAML, instead.
    ``message`` should say what was found and what was expected.
    """
    return PydanticCustomError("elps", "{message}", {"message": message, "field": field})


class _Waveform(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    def evaluate(self, t_s: np.ndarray) -> np.ndarray:
        """Set-point in cmH2O at times ``t_s`` (s from the start of the stage), same shape."""
        raise NotImplementedError

    def max_frequency_hz(self) -> float:
        """Highest frequency (Hz) of the waveform's periodic content; 0 for none."""
        return 0.0


class Constant(_Waveform):
    """A constant set-point."""

    type: Literal["constant"] = "constant"
    value: FiniteFloat

    def evaluate(self, t_s: np.ndarray) -> np.ndarray:
        return np.full(np.shape(t_s), self.value, dtype=float)


class Step(_Waveform):
    """``before`` for t < ``at_s``, ``after`` for t >= ``at_s``."""

    type: Literal["step"] = "step"
    before: FiniteFloat
    after: FiniteFloat
    at_s: NonNegativeFinite

    def evaluate(self, t_s: np.ndarray) -> np.ndarray:
        return np.where(np.asarray(t_s, dtype=float) < self.at_s, self.before, self.after)


class Ramp(_Waveform):
    """``start`` until ``start_s``, linear to ``end`` at ``end_s``, held afterwards."""

    type: Literal["ramp"] = "ramp"
    start: FiniteFloat
    end: FiniteFloat
    start_s: NonNegativeFinite = 0.0
    end_s: PositiveFinite

    @model_validator(mode="after")
    def _end_after_start(self) -> Ramp:
        if self.end_s <= self.start_s:
            raise field_error(
                "end_s",
                f"ramp ends at {self.end_s:g} s, not after its start_s = {self.start_s:g} s; "
                "expected end_s > start_s (use a step for an instantaneous change)",
            )
        return self

    def evaluate(self, t_s: np.ndarray) -> np.ndarray:
        return np.interp(t_s, [self.start_s, self.end_s], [self.start, self.end])


class SineComponent(BaseModel):
    """One sinusoid ``amplitude * sin(2 pi frequency_hz t + phase_deg)`` of a ``sines`` wave."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    amplitude: FiniteFloat
    frequency_hz: NonNegativeFinite
    phase_deg: FiniteFloat = 0.0


def _sum_of_sines(
    t_s: np.ndarray,
    offset: float,
    amplitudes: np.ndarray,
    frequencies_hz: np.ndarray,
    phases_deg: np.ndarray,
) -> np.ndarray:
    """``offset + sum_j a_j sin(2 pi f_j t + phi_j)``; t of any shape, a, f, phi of shape (J,)."""
    t = np.asarray(t_s, dtype=float)
    angle = 2 * np.pi * np.multiply.outer(t, frequencies_hz) + np.deg2rad(phases_deg)
    return offset + np.sin(angle) @ amplitudes


class Sines(_Waveform):
    """``offset + sum_j amplitude_j sin(2 pi frequency_hz_j t + phase_deg_j)``."""

    type: Literal["sines"] = "sines"
    offset: FiniteFloat = 0.0
    components: tuple[SineComponent, ...] = Field(min_length=1)

    def evaluate(self, t_s: np.ndarray) -> np.ndarray:
        return _sum_of_sines(
            t_s,
            self.offset,
            np.array([c.amplitude for c in self.components]),
            np.array([c.frequency_hz for c in self.components]),
            np.array([c.phase_deg for c in self.components]),
        )

    def max_frequency_hz(self) -> float:
        return max((c.frequency_hz for c in self.components if c.amplitude != 0), default=0.0)


class Harmonics(_Waveform):
    """Fourier series ``offset + sum_k amplitudes[k-1] sin(2 pi k f0 t + phases_deg[k-1])``."""

    type: Literal["harmonics"] = "harmonics"
    offset: FiniteFloat = 0.0
    fundamental_hz: PositiveFinite
    amplitudes: tuple[FiniteFloat, ...] = Field(min_length=1)
    phases_deg: tuple[FiniteFloat, ...] = Field(min_length=1)

    @model_validator(mode="after")
    def _equal_lengths(self) -> Harmonics:
        if len(self.phases_deg) != len(self.amplitudes):
            raise field_error(
                "phases_deg",
                f"{len(self.phases_deg)} phases for {len(self.amplitudes)} amplitudes; "
                "expected one phase per harmonic (lists of equal length)",
            )
        return self

    def evaluate(self, t_s: np.ndarray) -> np.ndarray:
        k = np.arange(1, len(self.amplitudes) + 1)
        return _sum_of_sines(
            t_s,
            self.offset,
            np.array(self.amplitudes),
            k * self.fundamental_hz,
            np.array(self.phases_deg),
        )

    def max_frequency_hz(self) -> float:
        nonzero = [k for k, a in enumerate(self.amplitudes, start=1) if a != 0]
        return max(nonzero, default=0) * self.fundamental_hz


class Table(_Waveform):
    """Values from a CSV file, linear in time between rows, holding the end values outside.

    ``file`` is relative to the protocol file (the validation context's ``base_dir``; the
    current directory when there is none). The data are read and checked when the model is
    validated; ``path`` is the resolved file.
    """

    type: Literal["table"] = "table"
    file: str = Field(min_length=1)
    time_column: str = "t_s"
    value_column: str

    _path: Path = PrivateAttr()
    _t_s: tuple[float, ...] = PrivateAttr()
    _values: tuple[float, ...] = PrivateAttr()
    _max_frequency_hz: float = PrivateAttr()

    @model_validator(mode="after")
    def _read(self, info: ValidationInfo) -> Table:
        base_dir = Path((info.context or {}).get("base_dir") or Path.cwd())
        self._path = (base_dir / self.file).resolve()
        try:
            t_s, values = read_table_csv(self._path, self.time_column, self.value_column)
        except InputError as exc:
            raise field_error("file", str(exc)) from None
        # tuples, not arrays, so that models compare with ==
        self._t_s, self._values = tuple(t_s.tolist()), tuple(values.tolist())
        self._max_frequency_hz = spectral_bandwidth_hz(t_s, values)
        return self

    @field_serializer("file")
    def _resolved_file(self, file: str) -> str:
        return str(self._path)

    @property
    def path(self) -> Path:
        """The resolved CSV file."""
        return self._path

    @property
    def data(self) -> tuple[np.ndarray, np.ndarray]:
        """The table as read: (time in s (R,), value in cmH2O (R,)), time strictly increasing."""
        return np.array(self._t_s), np.array(self._values)

    def evaluate(self, t_s: np.ndarray) -> np.ndarray:
        return np.interp(t_s, self._t_s, self._values)

    def max_frequency_hz(self) -> float:
        return self._max_frequency_hz


WAVEFORM_TYPES = ("constant", "step", "ramp", "sines", "harmonics", "table")
_EXPECTED_WAVEFORM = (
    "expected a number (a constant, cmH2O) or a mapping with a 'type' key, one of: "
    + ", ".join(WAVEFORM_TYPES)
)


def _number_or_mapping(value: Any) -> Any:
    """Turn the shorthand ``dP: 3`` into a constant and refuse what is no waveform at all."""
    if isinstance(value, _Waveform):
        return value
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return {"type": "constant", "value": value}
    if not isinstance(value, dict):
        raise field_error(None, f"got {value!r}; {_EXPECTED_WAVEFORM}")
    if "type" not in value:
        raise field_error(None, f"no 'type' key; {_EXPECTED_WAVEFORM}")
    if value["type"] not in WAVEFORM_TYPES:
        raise field_error("type", f"unknown waveform type {value['type']!r}; {_EXPECTED_WAVEFORM}")
    return value


Waveform = Annotated[
    Constant | Step | Ramp | Sines | Harmonics | Table,
    Field(discriminator="type"),
    BeforeValidator(_number_or_mapping),
]
"""A waveform field: a bare number (constant) or a mapping discriminated by ``type``."""


def read_table_csv(
    path: str | Path, time_column: str, value_column: str
) -> tuple[np.ndarray, np.ndarray]:
    """Read the time (s) and value columns of a waveform table.

    The file has a header row naming the columns; blank lines and lines starting with ``#`` are
    skipped. Returns (t_s (R,), values (R,)) with R >= 2. Raises InputError naming the file and,
    for a bad row, its line number, when the file is missing, a column is absent, a cell is not
    a finite number, or the time is not strictly increasing.
    """
    path = Path(path)
    text = read_text(path, "table file", "a CSV file", encoding="utf-8-sig")
    rows = [
        (line_no, row)
        for line_no, row in enumerate(csv.reader(text.splitlines()), start=1)
        if row and any(cell.strip() for cell in row) and not row[0].lstrip().startswith("#")
    ]
    if not rows:
        raise InputError(f"{path}: empty table; expected a header row and at least two rows")
    header = [cell.strip() for cell in rows[0][1]]
    missing = [c for c in (time_column, value_column) if c not in header]
    if missing:
        raise InputError(
            f"{path}: line {rows[0][0]}: no column {', '.join(map(repr, missing))} in the header; "
            f"the columns are {', '.join(header)}"
        )
    columns = (header.index(time_column), header.index(value_column))
    data = np.empty((len(rows) - 1, 2))
    for i, (line_no, row) in enumerate(rows[1:]):
        if len(row) != len(header):
            raise InputError(
                f"{path}: line {line_no} (data row {i + 1}): {len(row)} cells; expected "
                f"{len(header)}, one per header column"
            )
        for j, (column, name) in enumerate(zip(columns, (time_column, value_column), strict=True)):
            cell = row[column].strip()
            try:
                data[i, j] = float(cell)
            except ValueError:
                data[i, j] = math.nan
            if not math.isfinite(data[i, j]):
                raise InputError(
                    f"{path}: line {line_no} (data row {i + 1}): {name} = {cell!r}; "
                    "expected a finite number"
                )
    if len(data) < 2:
        raise InputError(f"{path}: {len(data)} data row(s); expected at least two")
    t_s, values = data[:, 0], data[:, 1]
    bad = np.flatnonzero(np.diff(t_s) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise InputError(
            f"{path}: line {rows[i + 1][0]} (data row {i + 1}): {time_column} = {t_s[i]:g} "
            f"after {t_s[i - 1]:g}; expected strictly increasing time"
        )
    logger.debug("read %d rows from %s", len(t_s), path)
    return t_s, values


def spectral_bandwidth_hz(
    t_s: np.ndarray, values: np.ndarray, energy_fraction: float = TABLE_ENERGY_FRACTION
) -> float:
    """Frequency (Hz) below which ``energy_fraction`` of a sampled signal's energy lies.

    The signal (t_s (R,) strictly increasing, values (R,)) is interpolated linearly onto a
    uniform grid at its smallest time step, its mean removed, and a Hann-windowed periodogram
    taken (scipy.signal.periodogram); the answer is the lowest frequency at which the cumulative
    power reaches ``energy_fraction`` of the total. The Hann window keeps the leakage of a
    non-periodic record (a ramp, a partial cycle) near the low frequencies it belongs to, at
    the price of a resolution of about 2 / record length: the estimate errs high by up to that.
    Broadband noise holding more than 1 - ``energy_fraction`` of the energy raises the estimate
    towards the Nyquist frequency, so smooth noisy recordings before using them as references.
    A constant signal gives 0.
    """
    # scipy.signal costs ~0.5 s to import: only the protocols with tables need it
    import scipy.signal

    t_s = np.asarray(t_s, dtype=float)
    values = np.asarray(values, dtype=float)
    if np.ptp(values) == 0:
        return 0.0
    span_s = t_s[-1] - t_s[0]
    dt_s = max(float(np.min(np.diff(t_s))), span_s / (_MAX_SPECTRUM_SAMPLES - 1))
    grid_s = t_s[0] + dt_s * np.arange(int(math.floor(span_s / dt_s + 1e-9)) + 1)
    f_hz, power = scipy.signal.periodogram(
        np.interp(grid_s, t_s, values), fs=1 / dt_s, window="hann", detrend="constant"
    )
    cumulative = np.cumsum(power)
    return float(f_hz[np.searchsorted(cumulative, energy_fraction * cumulative[-1])])
