"""The original firmware's host side: gains header, line format, handshake, pacing."""

from __future__ import annotations

import struct
import threading

import numpy as np
import pytest

from elps.acquisition.control.c_header import (
    FirmwareGains,
    format_header,
    parse_header,
    read_header,
    write_header,
)
from elps.acquisition.control.model import load_model, reference_model_path
from elps.acquisition.control.mpc import design_authors
from elps.acquisition.hardware.emulator import PseudoTerminal
from elps.acquisition.hardware.uno32 import Uno32Port, pack_pairs, parse_line
from elps.errors import InputError, RigFault


@pytest.fixture(scope="module")
def firmware_gains() -> FirmwareGains:
    model = load_model(reference_model_path()).resample(1 / 160)
    gains, L = design_authors(model)
    return FirmwareGains.from_design(gains, L)


def test_header_round_trip_gives_the_float32_of_every_gain(firmware_gains, tmp_path):
    path = write_header(tmp_path / "gains.h", firmware_gains, "elps-design\nfig4 at 160 Hz")
    text = path.read_text()
    assert "#define Hp 5" in text and "float Kca[10][6] = {" in text
    assert text.startswith("/* elps-design */\n/* fig4 at 160 Hz */\n")
    back = read_header(path)
    assert back.Hp == 5 and (back.n, back.m, back.p) == (6, 2, 2)
    for name in ("G", "H", "C", "L", "Kca", "K1"):
        original = getattr(firmware_gains, name)
        np.testing.assert_array_equal(
            getattr(back, name).astype(np.float32), original.astype(np.float32)
        )
        np.testing.assert_allclose(getattr(back, name), original, rtol=6e-8, atol=0)


def test_header_parser_reads_the_authors_printing_style():
    text = """
    // printed from MATLAB
    #define n 2
    #define Hp 1
    const float G[2][2] = { 0.5f, 1e-3, -2.5E+1, 4 };   /* flat */
    float H[2][1] = {{1.0}, {-.5}};
    float C[1][2] = { 1, 0 };
    float L[2][1] = { 0.1, 0.2 };
    float Kca[1][2] = { 0.5, 0.001 };
    float K1[1][1] = { 3.25 };
    float other[1][1] = { 9 };
    """
    g = parse_header(text)
    np.testing.assert_array_equal(g.G, [[0.5, 1e-3], [-25.0, 4.0]])
    np.testing.assert_array_equal(g.H, [[1.0], [-0.5]])
    assert g.Hp == 1 and g.K1[0, 0] == 3.25


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda t: t.replace("float K1", "float K2"), "missing K1"),
        (lambda t: t.replace("#define n 6", "#define n 7"), "#define n 7 does not match"),
        (lambda t: t.replace("float H[6][2] = {\n    ", "float H[6][2] = {\n    1, "), "H"),
        (lambda t: t.replace("#define Hp 5", "#define Hp 4"), "Kca: expected shape"),
        (lambda t: t.replace("float C[2][6] = {\n    ", "float C[2][6] = {\n    x, "), "'x'"),
    ],
)
def test_header_errors_name_the_matrix(firmware_gains, edit, message):
    with pytest.raises(InputError, match=message):
        parse_header(edit(format_header(firmware_gains)), "gains.h")


def test_parse_line_classifies_the_boards_lines():
    kind, v = parse_line("1.500 3.000  1.492 2.998  0.032 -0.033  1.257 0.196  3.471 2.473  1", "c")
    assert kind == "data" and v[4] == 0.032 and v[-1] == 1.0
    assert parse_line("0.100 -0.100  0.000 0.000  3.100 2.900  0", "i")[0] == "data"
    assert parse_line("Done!", "c") == ("done", None)
    assert parse_line("Motor(s) out of range!", "i") == ("interlock", None)
    assert parse_line("Pressure(s) out of range!", "c") == ("interlock", None)
    for bad in ("1.0 2.0", "1.500`3.000  1.4 2.9  0.0 0.0  1.2 0.1  3.4 2.4  0", "a b c d e f g"):
        assert parse_line(bad, "i")[0] == "other"
    assert parse_line("1 2 3 4 5 6 2", "i")[0] == "other"  # switched must be 0 or 1


def test_pairs_are_little_endian_float32():
    assert pack_pairs(np.array([[1.0, -2.0]])) == b"\x00\x00\x80\x3f\x00\x00\x00\xc0"


def _fake_board(pty: PseudoTerminal, echo: bytes, received: list[bytes]) -> None:
    """A board that boots on open, reads a mode byte and N, and echoes ``echo``."""
    data = b""
    while pty.opened == 0:
        pty.read(0.01)
    pty.write(b"status line one\r\nstatus line two\r\n")
    while len(data) < 5:
        data += pty.read(0.05)
    received.append(data)
    pty.write(echo)


@pytest.mark.parametrize("echo", [b"12345\r\n", b"12344\r\n"])
def test_length_handshake_sends_mode_and_uint32_and_checks_the_echo(echo):
    pty = PseudoTerminal()
    received: list[bytes] = []
    board = threading.Thread(target=_fake_board, args=(pty, echo, received), daemon=True)
    board.start()
    port = Uno32Port(pty.port, reset_wait_s=0.2, start_timeout_s=2.0)
    try:
        assert port.open() == ["status line one", "status line two"]
        if echo == b"12345\r\n":
            port.select("c", 12345)
        else:
            with pytest.raises(RigFault, match="sent N = 12345, the board echoed '12344'"):
                port.select("c", 12345)
        board.join(2)
        assert received == [b"c" + struct.pack("<I", 12345)]
    finally:
        port.close()
        pty.close()


def test_a_silent_board_is_a_timeout_fault():
    pty = PseudoTerminal()
    port = Uno32Port(pty.port, reset_wait_s=0.0, timeout_s=0.05)
    try:
        assert port.open() == []
        with pytest.raises(RigFault, match="no line from the board for 50 ms"):
            port.read_line()
        pty.write(b"1.000 2.0")
        with pytest.raises(RigFault, match="line cut short"):
            port.read_line()
    finally:
        port.close()
        pty.close()
