"""Protocols: the YAML files that say what a run does, stage by stage.

A protocol names the run, the backend and the configuration sections of
``elps.acquisition.config`` (rig, vessel, camera, controller, safety, zeroing), and lists
stages, each with a duration and two reference waveforms (``elps.acquisition.waveforms``): the
pressure gradient dP = P1 - P2 and the mean transmural pressure Pavg = (P1 + P2) / 2, in cmH2O,
that the MPC tracks (y = [dP, Pavg] of Eq. 1). The format is described key by key in
docs/protocols.md.

A bad protocol is refused before anything moves: ``load_protocol`` and ``parse_protocol`` raise
``ProtocolError`` (an ``elps.errors.InputError``) listing every problem found, each with the
file, the line in the YAML, the field path (``stages[2].dP.components[0].frequency_hz``) and
what was expected. Besides the schema (unknown keys, types, missing keys, ranges), a protocol
is checked against the rig: sampled at the loop rate, the sensor pressures P1 = Pavg + dP/2 and
P2 = Pavg - dP/2 must stay within the sensors' range and ``safety.pressure_limit_cmH2O``, and no
waveform may hold components faster than ``safety.max_waveform_hz`` or ``loop_rate_hz / 10``.
"""

from __future__ import annotations

import difflib
import importlib.resources
import logging
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    model_validator,
)
from pydantic_core import PydanticCustomError

from elps.acquisition.config import (
    CameraConfig,
    ControllerConfig,
    RigConfig,
    SafetyConfig,
    VesselConfig,
    ZeroingConfig,
)
from elps.acquisition.waveforms import (
    TABLE_ENERGY_FRACTION,
    Harmonics,
    PositiveFinite,
    Ramp,
    Sines,
    Step,
    Table,
    Waveform,
)
from elps.errors import InputError
from elps.files import read_text
from elps.units import CMH2O_PER_PSI

logger = logging.getLogger(__name__)

LOOP_BANDWIDTH_FRACTION = 0.1
"""Waveform components must stay below this fraction of the loop rate (10 samples a cycle)."""

Loc = tuple[str | int, ...]


class Stage(BaseModel):
    """One stage of a protocol: ``duration_s`` of the dP and Pavg waveforms (cmH2O).

    The waveforms are evaluated at the time since the start of the stage. A ramp without
    ``end_s`` ends with the stage.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(min_length=1)
    duration_s: PositiveFinite
    dP: Waveform
    Pavg: Waveform
    note: str | None = None

    @model_validator(mode="before")
    @classmethod
    def _ramps_end_with_the_stage(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        duration_s = data.get("duration_s")
        if not (isinstance(duration_s, (int, float)) and not isinstance(duration_s, bool)):
            return data
        filled = dict(data)
        for key in ("dP", "Pavg"):
            waveform = data.get(key)
            if isinstance(waveform, dict) and waveform.get("type") == "ramp":
                filled[key] = {"end_s": duration_s, **waveform}
        return filled

    @model_validator(mode="after")
    def _times_within_the_stage(self) -> Stage:
        problems = [
            ((key, *loc), message)
            for key in ("dP", "Pavg")
            for loc, message in _timing(getattr(self, key), self.duration_s)
        ]
        if problems:
            raise _problems_error(problems)
        return self

    def evaluate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dP, Pavg) in cmH2O at times ``t_s`` (s from the start of the stage), same shape."""
        return self.dP.evaluate(t_s), self.Pavg.evaluate(t_s)


class Protocol(BaseModel):
    """A run: where it runs, how the rig is configured, and the stages it goes through.

    ``duration_s`` and ``stage_starts_s`` give the timing; ``source`` and ``source_text`` are
    the file and text the protocol was read from (``source_text`` is a YAML dump of the resolved
    configuration for a protocol built in Python).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(min_length=1)
    description: str = ""
    seed: int = Field(0, ge=0)
    loop_rate_hz: PositiveFinite = 160.0
    backend: Literal["sim", "uno32", "link"] = "sim"
    port: str | None = None
    rig: RigConfig = Field(default_factory=RigConfig)
    vessel: VesselConfig = Field(default_factory=VesselConfig)
    camera: CameraConfig = Field(default_factory=CameraConfig)
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    zeroing: ZeroingConfig = Field(default_factory=ZeroingConfig)
    stages: tuple[Stage, ...] = Field(min_length=1)

    _source: str = PrivateAttr("<python>")
    _source_text: str | None = PrivateAttr(None)

    @model_validator(mode="after")
    def _within_limits(self) -> Protocol:
        problems = _limit_problems(self)
        if problems:
            raise _problems_error(problems)
        return self

    @property
    def duration_s(self) -> float:
        """Total duration in s."""
        return float(np.cumsum([stage.duration_s for stage in self.stages])[-1])

    @property
    def stage_starts_s(self) -> tuple[float, ...]:
        """Start of each stage in s from the start of the run; the first is 0."""
        ends_s = np.cumsum([stage.duration_s for stage in self.stages])
        return (0.0, *(float(t) for t in ends_s[:-1]))

    @property
    def source(self) -> str:
        """The file the protocol was read from, or a label such as ``<string>``."""
        return self._source

    @property
    def source_text(self) -> str:
        """The protocol's text as given, to be stored in the run directory."""
        if self._source_text is None:
            return yaml.safe_dump(resolved_config(self), sort_keys=False)
        return self._source_text


@dataclass(frozen=True, eq=False)
class References:
    """The reference waveforms sampled at the control ticks, tick k at t = k / rate_hz.

    t_s (N,) s from the start of the run; dP, Pavg (N,) cmH2O; stage_index (N,) int, the index
    into stage_names of the stage each tick belongs to; rate_hz the sampling rate. The arrays
    are read-only.
    """

    t_s: np.ndarray
    dP: np.ndarray
    Pavg: np.ndarray
    stage_index: np.ndarray
    stage_names: tuple[str, ...]
    rate_hz: float

    @property
    def P1(self) -> np.ndarray:
        """Upstream pressure P1 = Pavg + dP / 2 in cmH2O, (N,)."""
        return self.Pavg + self.dP / 2

    @property
    def P2(self) -> np.ndarray:
        """Downstream pressure P2 = Pavg - dP / 2 in cmH2O, (N,)."""
        return self.Pavg - self.dP / 2


MAX_DURATION_S = 86400.0
"""The longest protocol, s (24 h: 14 million ticks at 160 Hz)."""


def reference_arrays(protocol: Protocol, rate_hz: float | None = None) -> References:
    """Sample every stage of ``protocol`` at ``rate_hz`` (default: its ``loop_rate_hz``).

    Tick k is at t = k / rate_hz, k = 0..N-1 with N = round(duration_s * rate_hz); it belongs to
    the last stage starting at or before it, and the stage's waveforms are evaluated at
    t - (start of the stage).
    """
    rate_hz = protocol.loop_rate_hz if rate_hz is None else float(rate_hz)
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise InputError(f"rate_hz = {rate_hz}; expected a positive sampling rate in Hz")
    k = np.arange(round(protocol.duration_s * rate_hz))
    t_s = k / rate_hz
    starts_s = np.array(protocol.stage_starts_s)
    stage_index = np.searchsorted(starts_s * rate_hz, k + 1e-6, side="right") - 1
    local_s = np.maximum(t_s - starts_s[stage_index], 0.0)
    dP, Pavg = np.empty_like(t_s), np.empty_like(t_s)
    bounds = np.searchsorted(stage_index, np.arange(len(protocol.stages) + 1))
    for stage, first, stop in zip(protocol.stages, bounds[:-1], bounds[1:], strict=True):
        dP[first:stop], Pavg[first:stop] = stage.evaluate(local_s[first:stop])
    for array in (t_s, dP, Pavg, stage_index):
        array.setflags(write=False)
    return References(
        t_s=t_s,
        dP=dP,
        Pavg=Pavg,
        stage_index=stage_index,
        stage_names=tuple(stage.name for stage in protocol.stages),
        rate_hz=rate_hz,
    )


def resolved_config(protocol: Protocol) -> dict[str, Any]:
    """The protocol as a JSON-ready dict with every default filled in.

    Ramps carry their ``end_s`` and tables their resolved absolute ``file``, so that the dict,
    written as YAML, parses back to the same protocol from any directory.
    """
    return protocol.model_dump(mode="json")


@dataclass(frozen=True)
class ProtocolProblem:
    """One problem of a protocol: the line in its YAML (1-based), the field path and message."""

    line: int
    path: str
    message: str


class ProtocolError(InputError):
    """A protocol that cannot run; ``problems`` lists what is wrong, in the file's order."""

    def __init__(self, source: str, problems: list[ProtocolProblem]) -> None:
        self.source = source
        self.problems = tuple(problems)
        lines = [f"{source}: line {p.line}: {p.path}: {p.message}" for p in self.problems]
        if len(lines) > 1:
            lines.insert(0, f"{source}: {len(lines)} problems in the protocol:")
        super().__init__("\n".join(lines))


def load_protocol(path: str | Path) -> Protocol:
    """Read and check a protocol file; table files are found relative to it."""
    path = Path(path)
    text = read_text(path, "protocol file", "a YAML file")
    return parse_protocol(text, source=str(path), base_dir=path.parent)


def parse_protocol(
    text: str, source: str = "<string>", base_dir: str | Path | None = None
) -> Protocol:
    """Parse and check a protocol given as YAML text.

    ``source`` names the text in error messages; ``base_dir`` is where table files are found
    (default: the current directory). Raises ProtocolError listing every problem found.
    """
    try:
        loader = yaml.SafeLoader(text)
        root = loader.get_single_node()
        data = None if root is None else loader.construct_document(root)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark is not None else 1
        problem = " ".join(filter(None, (exc.context, exc.problem)))
        raise ProtocolError(
            source, [ProtocolProblem(line, "(YAML)", f"{problem}; expected valid YAML")]
        ) from None
    except yaml.reader.ReaderError as exc:
        line = text.count("\n", 0, exc.position) + 1
        raise ProtocolError(
            source, [ProtocolProblem(line, "(YAML)", f"{exc.reason}; expected printable text")]
        ) from None
    if not isinstance(data, dict):
        line = 1 if root is None else root.start_mark.line + 1
        raise ProtocolError(
            source,
            [
                ProtocolProblem(
                    line,
                    "(top level)",
                    f"got {'nothing' if data is None else type(data).__name__}; expected a "
                    "mapping with keys name, stages, ...",
                )
            ],
        )
    problems = _duplicate_keys(root, ())
    try:
        protocol = Protocol.model_validate(data, context={"base_dir": base_dir})
    except ValidationError as exc:
        problems += _problems_from(exc, root)
        raise ProtocolError(source, sorted(problems, key=lambda p: p.line)) from None
    if problems:
        raise ProtocolError(source, problems)
    protocol._source = source
    protocol._source_text = text
    logger.info(
        "protocol %s: %d stages, %.1f s", protocol.name, len(protocol.stages), protocol.duration_s
    )
    return protocol


def sample_protocol_path(name: str) -> Path:
    """Path of a protocol shipped in ``elps.sample_data``, by name (``"validation"``...)."""
    folder = Path(str(importlib.resources.files("elps.sample_data") / "protocols"))
    path = folder / f"{name.removesuffix('.yaml')}.yaml"
    if not path.is_file():
        names = ", ".join(sorted(p.stem for p in folder.glob("*.yaml")))
        raise InputError(f"no sample protocol {name!r}; expected one of: {names}")
    return path


def protocol_path(protocol: str | Path) -> Path:
    """A protocol argument as a path: the YAML file given, or, for a bare name that is not a
    file here (``"validation"``), the shipped protocol of that name."""
    path = Path(protocol)
    if not path.exists() and path.suffix == "" and path.parent == Path():
        return sample_protocol_path(path.name)
    return path


# --- checks against the rig -------------------------------------------------------------


def _limit_problems(protocol: Protocol) -> list[tuple[Loc, str]]:
    """Problems of a schema-valid protocol: timing, waveform speed and pressure limits."""
    problems: list[tuple[Loc, str]] = []
    first_of: dict[str, int] = {}
    tick_s = 1 / protocol.loop_rate_hz
    for i, stage in enumerate(protocol.stages):
        j = first_of.setdefault(stage.name, i)
        if j != i:
            problems.append(
                (
                    ("stages", i, "name"),
                    f"{stage.name!r} is also the name of stages[{j}]; expected unique stage "
                    "names (they label the control stream)",
                )
            )
        if stage.duration_s < tick_s:
            problems.append(
                (
                    ("stages", i, "duration_s"),
                    f"{stage.duration_s:g} s is shorter than one control tick; expected at least "
                    f"1 / loop_rate_hz = {tick_s:g} s",
                )
            )
        for key in ("dP", "Pavg"):
            problems += [
                (("stages", i, key, *loc), msg)
                for loc, msg in _speed(getattr(stage, key), protocol)
            ]
    if protocol.duration_s > MAX_DURATION_S:  # its references would not fit in memory
        problems.append(
            (
                ("stages",),
                f"the stages last {protocol.duration_s:g} s in all; expected at most "
                f"{MAX_DURATION_S:g} s (24 h) for one run",
            )
        )
        return problems
    return problems + _pressure_problems(protocol)


def _problems_error(problems: list[tuple[Loc, str]]) -> PydanticCustomError:
    """One validation error carrying several (location, message) problems, the locations
    relative to the model that raises it; ``parse_protocol`` reports each at its line."""
    return PydanticCustomError(
        "elps",
        "{message}",
        {
            "message": "; ".join(f"{_path(loc)}: {msg}" for loc, msg in problems),
            "field": None,
            "problems": tuple(problems),
        },
    )


def _timing(waveform: Waveform, duration_s: float) -> list[tuple[Loc, str]]:
    """A step or ramp time that lies outside a stage of ``duration_s``."""
    if isinstance(waveform, Step) and waveform.at_s >= duration_s:
        return [
            (
                ("at_s",),
                f"step at {waveform.at_s:g} s, not within the stage; expected at_s < the "
                f"stage's duration_s = {duration_s:g} s",
            )
        ]
    if isinstance(waveform, Ramp) and waveform.end_s > duration_s:
        return [
            (
                ("end_s",),
                f"ramp ends at {waveform.end_s:g} s, after the stage; expected end_s <= the "
                f"stage's duration_s = {duration_s:g} s",
            )
        ]
    return []


def _speed(waveform: Waveform, protocol: Protocol) -> list[tuple[Loc, str]]:
    """Components faster than the safety limit or a tenth of the loop rate."""
    loop_hz = LOOP_BANDWIDTH_FRACTION * protocol.loop_rate_hz
    limit_hz = min(protocol.safety.max_waveform_hz, loop_hz)
    if isinstance(waveform, Sines):
        found = [
            (("components", j, "frequency_hz"), f"component at {c.frequency_hz:g} Hz")
            for j, c in enumerate(waveform.components)
            if c.amplitude != 0 and c.frequency_hz > limit_hz
        ]
    elif isinstance(waveform, Harmonics) and waveform.max_frequency_hz() > limit_hz:
        f_hz = waveform.max_frequency_hz()
        k = round(f_hz / waveform.fundamental_hz)
        found = [(("fundamental_hz",), f"harmonic {k} at {f_hz:g} Hz ({k} x fundamental_hz)")]
    elif isinstance(waveform, Table) and waveform.max_frequency_hz() > limit_hz:
        found = [
            (
                ("file",),
                f"{waveform.path.name} has {100 * (1 - TABLE_ENERGY_FRACTION):g} % of its "
                f"spectral energy above {waveform.max_frequency_hz():.3g} Hz",
            )
        ]
    else:
        found = []
    expected = (
        f"expected components <= {limit_hz:g} Hz (safety.max_waveform_hz = "
        f"{protocol.safety.max_waveform_hz:g} Hz, loop_rate_hz / 10 = {loop_hz:g} Hz)"
    )
    return [(loc, f"{what}, faster than the loop can follow; {expected}") for loc, what in found]


def _pressure_problems(protocol: Protocol) -> list[tuple[Loc, str]]:
    """Stages whose P1 or P2, sampled at the loop rate, leave the sensors' range or the limit."""
    refs = reference_arrays(protocol)
    sensor_cmH2O = protocol.rig.sensor_range_psi * CMH2O_PER_PSI
    limit_cmH2O = protocol.safety.pressure_limit_cmH2O
    problems: list[tuple[Loc, str]] = []
    for i, start_s in enumerate(protocol.stage_starts_s):
        ticks = refs.stage_index == i
        if not ticks.any():
            continue  # shorter than a tick, reported as such
        for label, pressure in (("P1 = Pavg + dP/2", refs.P1), ("P2 = Pavg - dP/2", refs.P2)):
            worst = int(np.argmax(np.abs(pressure[ticks])))
            value = float(pressure[ticks][worst])
            exceeded = [
                f"|{label[:2]}| <= {bound:.4g} cmH2O ({why})"
                for bound, why in (
                    (limit_cmH2O, "safety.pressure_limit_cmH2O"),
                    (
                        sensor_cmH2O,
                        f"sensor range, rig.sensor_range_psi = "
                        f"{protocol.rig.sensor_range_psi:g} psi",
                    ),
                )
                if abs(value) > bound
            ]
            if exceeded:
                at_s = float(refs.t_s[ticks][worst]) - start_s
                problems.append(
                    (
                        ("stages", i),
                        f"{label} reaches {value:.4g} cmH2O at {at_s:.3f} s into the stage; "
                        f"expected {' and '.join(exceeded)}",
                    )
                )
    return problems


# --- error reporting ----------------------------------------------------------------------


def _path(loc: Loc) -> str:
    """``('stages', 2, 'dP', 'frequency_hz')`` -> ``'stages[2].dP.frequency_hz'``."""
    text = "".join(f"[{key}]" if isinstance(key, int) else f".{key}" for key in loc)
    return text.removeprefix(".") or "(top level)"


def _problems_from(exc: ValidationError, root: yaml.Node) -> list[ProtocolProblem]:
    """One located problem per pydantic error, dropping union labels from the locations."""
    errors = exc.errors()
    located: list[tuple[Loc, str]] = []
    for err in errors:
        ctx = err.get("ctx") or {}
        if "problems" in ctx:
            located += [((*err["loc"], *loc), message) for loc, message in ctx["problems"]]
        elif not (err["type"] == "too_short" and _has_failed_items(err["loc"], errors)):
            extra = (ctx["field"],) if ctx.get("field") else ()
            located.append(((*err["loc"], *extra), _describe(err)))
    # errors of one field that differ only in union labels are alternatives: join them with "or"
    by_field: dict[tuple[int, str], dict[Loc, list[str]]] = {}
    for loc, message in located:
        line, clean = _locate(root, loc)
        by_field.setdefault((line, _path(clean)), {}).setdefault(loc, []).append(message)
    problems = []
    for (line, path), by_loc in by_field.items():
        if len(by_loc) > 1:
            alternatives = dict.fromkeys(m for messages in by_loc.values() for m in messages)
            problems.append(ProtocolProblem(line, path, " or ".join(alternatives)))
        else:
            problems += [ProtocolProblem(line, path, m) for m in next(iter(by_loc.values()))]
    return problems


def _has_failed_items(loc: tuple, errors: list[dict]) -> bool:
    """Whether a list at ``loc`` has items with errors of their own (so it is not too short)."""
    return any(len(e["loc"]) > len(loc) and e["loc"][: len(loc)] == loc for e in errors)


def _describe(err: dict) -> str:
    """A pydantic error as 'what was found; what was expected'."""
    if err["type"] == "elps":
        return err["ctx"]["message"]
    if err["type"] == "missing":
        return "required key missing"
    if err["type"] in ("too_short", "too_long"):
        ctx = err["ctx"]
        bound = "at least" if err["type"] == "too_short" else "at most"
        limit = ctx["min_length" if err["type"] == "too_short" else "max_length"]
        return f"{ctx['actual_length']} item(s); expected {bound} {limit}"
    if err["type"] == "extra_forbidden":
        allowed = _allowed_keys(err["loc"][:-1])
        key = str(err["loc"][-1])
        close = difflib.get_close_matches(key, allowed, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        return f"unknown key{hint}; expected one of: {', '.join(allowed)}"
    message = err["msg"].replace("Input should be", "expected", 1)
    if not isinstance(err["input"], (dict, list, tuple)):
        message += f", got {err['input']!r}"
    return message


def _locate(root: yaml.Node, loc: Loc) -> tuple[int, Loc]:
    """The line (1-based) of the YAML node at a pydantic location, and the location cleaned of
    pydantic's union labels (waveform ``type`` tags, ``list[...]``, ``literal[...]``).

    The line is the key's when the key is in the YAML, else the enclosing node's (a missing key).
    """
    node: yaml.Node | None = root
    line = root.start_mark.line + 1
    clean: list[str | int] = []
    for key in loc:
        if isinstance(key, int):
            if isinstance(node, yaml.SequenceNode) and key < len(node.value):
                node = node.value[key]
                line = node.start_mark.line + 1
            else:
                node = None
            clean.append(key)
            continue
        if isinstance(node, yaml.ScalarNode) and key == "constant":
            break  # a bare number, shorthand for a constant waveform
        pair = _mapping_entry(node, key)
        if pair is not None:
            line = pair[0].start_mark.line + 1
            node = pair[1]
            clean.append(key)
        elif _is_union_label(node, key):
            continue
        else:
            node = None
            clean.append(key)
    return line, tuple(clean)


def _mapping_entry(node: yaml.Node | None, key: str) -> tuple[yaml.Node, yaml.Node] | None:
    """The last (key, value) node pair of a mapping node with this key, as YAML keeps the last."""
    if not isinstance(node, yaml.MappingNode):
        return None
    pairs = [(k, v) for k, v in node.value if isinstance(k, yaml.ScalarNode) and k.value == key]
    return pairs[-1] if pairs else None


def _is_union_label(node: yaml.Node | None, key: str) -> bool:
    """Whether a location element names a union member rather than a key."""
    if not key.isidentifier():
        return True
    type_entry = _mapping_entry(node, "type")
    return type_entry is not None and type_entry[1].value == key


def _duplicate_keys(node: yaml.Node, loc: Loc) -> list[ProtocolProblem]:
    """Keys given twice in a mapping (YAML would silently keep the last)."""
    problems: list[ProtocolProblem] = []
    if isinstance(node, yaml.MappingNode):
        first_line: dict[str, int] = {}
        for key, value in node.value:
            name, line = str(key.value), key.start_mark.line + 1
            if isinstance(key, yaml.ScalarNode) and name in first_line:
                problems.append(
                    ProtocolProblem(
                        line,
                        _path((*loc, name)),
                        f"key given again (first at line {first_line[name]}); expected each key "
                        "once",
                    )
                )
            first_line.setdefault(name, line)
            problems += _duplicate_keys(value, (*loc, name))
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            problems += _duplicate_keys(item, (*loc, i))
    return problems


def _allowed_keys(loc: Loc) -> list[str]:
    """The keys of the model at a pydantic location (waveform tags select the union member)."""
    annotation: Any = Protocol
    for key in loc:
        annotation = _member(annotation, key)
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return list(annotation.model_fields)
    return []


def _member(annotation: Any, key: str | int) -> Any:
    """Step into a type along one location element: a model's field, a sequence's item type, or
    the union member whose ``type`` tag is ``key``."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        tagged = [m for m in typing.get_args(annotation) if _type_tag(m) == key]
        return tagged[0] if tagged else annotation
    if origin in (list, tuple) and isinstance(key, int):
        return typing.get_args(annotation)[0]
    if isinstance(annotation, type) and issubclass(annotation, BaseModel) and isinstance(key, str):
        field = annotation.model_fields.get(key)
        return annotation if field is None else field.annotation
    return annotation


def _type_tag(model: Any) -> str | None:
    """The ``type`` literal of a waveform model, else None."""
    field = getattr(model, "model_fields", {}).get("type")
    args = typing.get_args(field.annotation) if field is not None else ()
    return args[0] if args else None
