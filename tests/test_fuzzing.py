"""Fuzzing (hypothesis): the serial parsers refuse any input cleanly, a mutated protocol is
only ever an InputError, and a corrupted run directory is only ever a documented error that
names the file, with nothing written into the run but processed/ (docs/reliability.md)."""

from __future__ import annotations

import contextlib
import io
import logging
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import benchmark, small_protocol
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import elps
from elps.acquisition.hardware import link, uno32
from elps.acquisition.protocol import load_protocol, sample_protocol_path
from elps.errors import InputError

EXAMPLES = 10_000
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck))

# the benchmark's seeds: one valid frame of each message kind, valid lines of each kind
VALID_FRAMES = benchmark("bench_faults").VALID_FRAMES
VALID_LINES = benchmark("bench_faults").VALID_LINES


@st.composite
def mutated(draw, valid: list[bytes]) -> bytes:
    """A valid input with a few bytes flipped, inserted, deleted or overwritten."""
    data = bytearray(draw(st.sampled_from(valid)))
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(data)))
        op = draw(st.sampled_from(["flip", "insert", "delete", "set"]))
        if op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=4))
        elif data:
            i = min(i, len(data) - 1)
            if op == "flip":
                data[i] ^= 1 << draw(st.integers(0, 7))
            elif op == "delete":
                del data[i : i + draw(st.integers(1, 4))]
            else:
                data[i] = draw(st.integers(0, 255))
    return bytes(data)


def host_reads(data: bytes) -> list[link.Message]:
    """What the link host does with received bytes; only FrameError may be raised inside."""
    messages = []
    for frame in link.FrameReader().feed(data):
        try:
            messages.append(link.parse_message(link.decode_frame(frame)))
        except link.FrameError:
            pass
    return messages


def test_valid_frames_decode_to_their_messages():
    assert [type(m).__name__ for m in host_reads(b"".join(VALID_FRAMES))] == [
        "Hello",
        "Sample",
        "Command",
        "HelloAck",
        "Stopped",
        "Boot",
    ]


@pytest.mark.slow
@FUZZ
@given(st.one_of(st.binary(max_size=200), mutated(VALID_FRAMES)))
def test_link_decoder_refuses_any_bytes_with_frame_error_only(data):
    for message in host_reads(data):
        assert type(message).TYPE in link.MESSAGES


@pytest.mark.slow
@FUZZ
@given(
    st.one_of(
        st.text(max_size=120),
        mutated([line.encode() for line in VALID_LINES]).map(lambda b: b.decode("latin-1")),
    )
)
def test_uno32_line_parser_classifies_any_line_without_raising(line):
    for mode in uno32.MODES:
        kind, values = uno32.parse_line(line, mode)
        assert kind in ("data", "done", "interlock", "other")
        if kind == "data":
            assert values.shape == (uno32.FIELDS[mode],) and np.all(np.isfinite(values))
            assert values[-1] in (0.0, 1.0)
        else:
            assert values is None


# --- protocols -----------------------------------------------------------------------------

PROTOCOL_TEXT = sample_protocol_path("quickstart").read_text()
TABLE = sample_protocol_path("quickstart").parent / "invivo_table.csv"


@st.composite
def mutated_protocol(draw) -> str:
    """The quickstart protocol with a random edit: a span cut out or replaced by random text,
    a line duplicated or dropped, or a value swapped for a random YAML scalar."""
    text = PROTOCOL_TEXT
    op = draw(st.sampled_from(["cut", "replace", "line", "value"]))
    i = draw(st.integers(0, len(text)))
    j = min(len(text), i + draw(st.integers(0, 40)))
    if op == "cut":
        return text[:i] + text[j:]
    if op == "replace":
        return text[:i] + draw(st.text(max_size=20)) + text[j:]
    lines = text.splitlines()
    k = draw(st.integers(0, len(lines) - 1))
    if op == "line":
        return "\n".join(lines[:k] + lines[k + 1 :] if draw(st.booleans()) else lines + [lines[k]])
    if ":" not in lines[k]:
        return text
    key = lines[k].split(":", 1)[0]
    scalar = draw(
        st.one_of(
            st.integers(-(10**12), 10**12).map(str),
            st.floats(allow_nan=True, allow_infinity=True).map(repr),
            st.sampled_from(["", "null", "[]", "{}", "yes", "-1", "1e400", "'x'", "[1, 2]"]),
        )
    )
    return "\n".join(lines[:k] + [f"{key}: {scalar}"] + lines[k + 1 :])


@pytest.mark.slow
@settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
@given(mutated_protocol())
def test_a_mutated_protocol_loads_or_is_an_input_error(text):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "protocol.yaml"
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
        shutil.copyfile(TABLE, Path(tmp) / TABLE.name)
        try:
            load_protocol(path)
        except InputError as exc:
            assert str(path) in str(exc) or "protocol" in str(exc), exc


def test_a_protocol_too_long_for_memory_is_an_input_error(tmp_path):
    # found by the test above: duration_s 1e306 ended in an OverflowError (exit 3)
    path = tmp_path / "protocol.yaml"
    path.write_text(PROTOCOL_TEXT.replace("duration_s: 8", "duration_s: 1.1e+306", 1))
    shutil.copyfile(TABLE, tmp_path / TABLE.name)
    with pytest.raises(InputError, match="at most 86400 s"):
        load_protocol(path)


# --- run directories -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def good_run(tmp_path_factory) -> Path:
    from elps.acquisition.session import acquire

    root = tmp_path_factory.mktemp("fuzz-run")
    path = root / "protocol.yaml"
    stages = [{"name": "flow", "duration_s": 3, "dP": 0.5, "Pavg": 3}]
    data = small_protocol(*stages, camera=True)
    data["camera"]["segment_s"] = 1.0
    path.write_text(yaml.safe_dump(data))
    return acquire(path, root / "run", progress=False).run_dir


def _truncate(path: Path, keep: float) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


CORRUPTIONS = {
    "control.bin partial record": lambda r: _truncate(r / "control.bin", 0.5017),
    "control.bin empty": lambda r: (r / "control.bin").write_bytes(b""),
    "control.bin missing": lambda r: (r / "control.bin").unlink(),
    "control.json invalid JSON": lambda r: _truncate(r / "control.json", 0.5),
    "control.json missing": lambda r: (r / "control.json").unlink(),
    "control.json fewer columns": lambda r: (r / "control.json").write_text(
        (r / "control.json").read_text().replace('"name": "dP"', '"name": "dP_renamed"')
    ),
    "control.json not a schema": lambda r: (r / "control.json").write_text('{"columns": 3}'),
    "truth.bin short": lambda r: _truncate(r / "truth.bin", 0.3),
    "metadata.json invalid JSON": lambda r: _truncate(r / "metadata.json", 0.7),
    "metadata.json missing": lambda r: (r / "metadata.json").unlink(),
    "metadata.json not an object": lambda r: (r / "metadata.json").write_text("[1, 2]"),
    "metadata.json without loop_rate_hz": lambda r: (r / "metadata.json").write_text(
        (r / "metadata.json").read_text().replace('"loop_rate_hz"', '"loop_rate"')
    ),
    "events.jsonl corrupt line": lambda r: (r / "events.jsonl").write_text(
        "{not json\n" + (r / "events.jsonl").read_text()
    ),
    "frames.bin missing": lambda r: (r / "camera" / "frames.bin").unlink(),
    "frames.json missing": lambda r: (r / "camera" / "frames.json").unlink(),
    "video segment cut short": lambda r: _truncate(r / "camera" / "video_0001.avi", 0.4),
    "video segment garbage": lambda r: (r / "camera" / "video_0000.avi").write_bytes(
        bytes(range(256)) * 64
    ),
    "video segment missing": lambda r: (r / "camera" / "video_0001.avi").unlink(),
}


def _snapshot(run_dir: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(run_dir)): p.read_bytes()
        for p in sorted(run_dir.rglob("*"))
        if p.is_file() and "processed" not in p.relative_to(run_dir).parts
    }


@pytest.mark.slow
@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
def test_a_corrupted_run_is_a_documented_error_naming_the_file(
    good_run, tmp_path, corruption, caplog
):
    from elps.cli import process_main

    run_dir = tmp_path / "run"
    shutil.copytree(good_run, run_dir, ignore=shutil.ignore_patterns("processed"))
    CORRUPTIONS[corruption](run_dir)
    before = _snapshot(run_dir)
    try:
        elps.open_run(run_dir)
    except InputError as exc:
        assert str(run_dir) in str(exc), exc
    stderr = io.StringIO()
    with caplog.at_level(logging.WARNING), contextlib.redirect_stderr(stderr):
        code = process_main([str(run_dir), "--quiet", "--scheduler", "serial"])
    said = stderr.getvalue()
    assert code in (0, 1, 2), said
    assert "Traceback" not in said + caplog.text
    if code:
        assert str(run_dir) in said, said
    assert _snapshot(run_dir) == before  # nothing written into the run but processed/
