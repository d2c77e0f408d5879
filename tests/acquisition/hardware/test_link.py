"""The link protocol's wire format and the one-tick-delay controller."""

from __future__ import annotations

import numpy as np
import pytest
from cobs import cobs

from elps.acquisition.control.delay import DelayCompensatedMPC
from elps.acquisition.control.model import load_model, reference_model_path
from elps.acquisition.control.mpc import MPCController, design_authors
from elps.acquisition.hardware.link import (
    HELLO_FLAG_LOCKSTEP,
    Command,
    FrameError,
    FrameReader,
    HelloAck,
    Sample,
    counts_to_mm,
    crc16,
    dac_codes,
    decode_frame,
    encode_frame,
    parse_message,
)


def test_crc_is_ccitt_false_by_its_check_value():
    # catalogue check value of CRC-16/CCITT-FALSE (a.k.a. CRC-16/IBM-3740)
    assert crc16(b"123456789") == 0x29B1
    assert crc16(b"") == 0xFFFF


def test_frame_is_cobs_of_payload_and_big_endian_crc_then_a_zero():
    payload = b"\x11\x22\x00\x33"
    frame = encode_frame(payload)
    crc = crc16(payload)
    assert frame == cobs.encode(payload + bytes([crc >> 8, crc & 0xFF])) + b"\x00"
    assert b"\x00" not in frame[:-1]
    # the COBS example of the original paper (Cheshire & Baker): 11 22 00 33 -> 03 11 22 02 33
    assert cobs.encode(payload) == b"\x03\x11\x22\x02\x33"
    assert decode_frame(frame[:-1]) == payload


def test_every_single_bit_error_of_a_sample_frame_is_detected():
    frame = Sample(123456, 4_000_000_000, -30000, 29999, 8191, 9000, 1, 0x02).frame()[:-1]
    for i in range(len(frame)):
        for bit in range(8):
            bad = bytearray(frame)
            bad[i] ^= 1 << bit
            for piece in bytes(bad).split(b"\x00"):
                if piece:
                    with pytest.raises(FrameError):
                        parse_message(decode_frame(piece))


def test_message_layouts_are_little_endian_as_specified():
    sample = Sample(1, 2, -3, 4, 5, 6, 1, 0x0A)
    assert sample.to_payload() == (
        b"\x90"
        + (1).to_bytes(4, "little")
        + (2).to_bytes(4, "little")
        + (-3).to_bytes(4, "little", signed=True)
        + (4).to_bytes(4, "little", signed=True)
        + (5).to_bytes(2, "little")
        + (6).to_bytes(2, "little")
        + b"\x01\x0a"
    )
    assert len(sample.to_payload()) == 23
    command = Command(7, -32768, 32767, 1)
    assert command.to_payload() == b"\x10\x07\x00\x00\x00\x00\x80\xff\x7f\x01"
    assert parse_message(command.to_payload()) == command
    ack = HelloAck(1, 0, 160000, 500, 1000, 16, 10000, 2, b"elps-emu")
    assert parse_message(decode_frame(ack.frame()[:-1])) == ack


def test_hello_ack_1_1_carries_flags_and_1_0_has_none():
    """Version 1.1 appends u8 flags (LOCKSTEP = 0x01); a 1.0 HELLO_ACK (23 bytes) still
    parses, with flags 0 (a device on its timer), and cannot carry flags."""
    fields = (160000, 500, 1000, 16, 10000, 2, b"elps-emu")
    ack_1_1 = HelloAck(1, 1, *fields, HELLO_FLAG_LOCKSTEP)
    payload = ack_1_1.to_payload()
    assert len(payload) == 24 and payload[-1] == 0x01
    assert parse_message(payload) == ack_1_1
    ack_1_0 = HelloAck(1, 0, *fields)
    assert ack_1_0.to_payload() == payload[:-1].replace(b"\x81\x01\x01", b"\x81\x01\x00", 1)
    assert parse_message(ack_1_0.to_payload()).flags == 0
    with pytest.raises(ValueError, match="1.0 has no flags"):
        HelloAck(1, 0, *fields, HELLO_FLAG_LOCKSTEP).to_payload()
    with pytest.raises(FrameError, match="HelloAck: 21 bytes of fields, expected 23 or 22"):
        parse_message(payload[:-2])


def test_unknown_types_and_wrong_sizes_are_frame_errors():
    with pytest.raises(FrameError, match="unknown message type 0x7E"):
        parse_message(b"\x7e\x00")
    with pytest.raises(FrameError, match="Command: 3 bytes of fields, expected 9"):
        parse_message(b"\x10\x00\x00\x00")


def test_frame_reader_reassembles_frames_split_anywhere():
    frames = [Sample(k, k, k, -k, 100, 200, 0, 0).frame() for k in range(5)]
    stream = b"".join(frames)
    reader = FrameReader()
    got = []
    for i in range(len(stream)):
        got += reader.feed(stream[i : i + 1])
    assert [parse_message(decode_frame(f)).seq for f in got] == list(range(5))


def test_dac_codes_round_and_clip_to_the_16_bit_bipolar_range():
    assert dac_codes(np.array([0.1, -0.1])) == (328, -328)  # 0.1 / 10 * 32768 = 327.68
    assert dac_codes(np.array([10.0, -10.0])) == (32767, -32768)
    assert dac_codes(np.array([12.0, -0.00015])) == (32767, 0)


def test_counts_to_mm_is_bit_identical_to_the_simulated_encoder():
    n = np.arange(-70000, 70000, 7)
    res_m = 0.5 * 1e-6
    expected = [float(k) * res_m / 1e-3 for k in n]
    assert [counts_to_mm(int(k), 0.5) for k in n] == expected


def test_delayed_loop_reproduces_the_undelayed_loop_one_tick_later():
    """Noise-free, on the controller's own model: the delay-compensated MPC on a plant that
    applies each command one tick late, given the references one tick late, traces exactly
    the trajectory of the plain MPC on the plain plant, one tick later."""
    model = load_model(reference_model_path()).resample(1 / 160)
    gains, L = design_authors(model)
    n_ticks = 200
    r = np.zeros((n_ticks + 20, 2))
    r[20:] = [1.0, 3.0]
    plain = MPCController(gains, L)
    delayed = DelayCompensatedMPC(MPCController(gains, L))
    plain.initialize(np.zeros(2))
    delayed.initialize(np.zeros(2))
    x_u, x_d = np.zeros(model.n), np.zeros(model.n)
    y_u, y_d, applied = [], [], np.zeros(2)
    r_d = np.vstack([r[:1], r[:-1]])  # the references one tick later
    Hp = gains.Hp
    for k in range(n_ticks):
        y_u.append(model.C @ x_u)
        u = plain.step(model.C @ x_u, r[k + 1 : k + 1 + Hp])
        x_u = model.G @ x_u + model.H @ u
        y_d.append(model.C @ x_d)
        command = delayed.step(model.C @ x_d, r_d[k + 2 : k + 2 + Hp])
        x_d = model.G @ x_d + model.H @ applied
        applied = command
    y_u, y_d = np.array(y_u), np.array(y_d)
    np.testing.assert_allclose(y_d[1:], y_u[:-1], atol=1e-9)
    assert abs(y_u[-1, 0] - 1.0) < 0.1 and abs(y_u[-1, 1] - 3.0) < 0.1  # it does track
