"""The live feed (elps.live): publish/subscribe over loopback datagrams, commands with the
run's secret, and a publisher that never blocks or fails for its subscribers."""

from __future__ import annotations

import json
import socket
import time

import numpy as np
import pytest

from elps.errors import InputError
from elps.live import (
    LIVE_FILE,
    MAX_DATAGRAM_BYTES,
    MAX_NOTE_CHARS,
    MAX_SUBSCRIBERS,
    TICK_BATCH_S,
    Command,
    LivePublisher,
    LiveSubscriber,
    command_refusal,
    downscale_factor,
    read_live_file,
)


@pytest.fixture
def publisher(tmp_path):
    pub = LivePublisher.open(tmp_path)
    yield pub
    pub.close()


def subscribe(run_dir, publisher, n=1):
    """n subscribers, registered with the publisher (their subscribe datagrams polled)."""
    subs = [LiveSubscriber(run_dir) for _ in range(n)]
    deadline = time.monotonic() + 5
    while publisher.subscribers < min(n, MAX_SUBSCRIBERS) and time.monotonic() < deadline:
        assert publisher.poll_commands() == []
        time.sleep(0.005)
    return subs


def receive_until(sub, count, timeout_s=5.0):
    """Messages received until ``count`` arrived or the timeout passed."""
    messages, deadline = [], time.monotonic() + timeout_s
    while len(messages) < count and time.monotonic() < deadline:
        messages += sub.receive(0.2)
    return messages


def poll_until(publisher, count, timeout_s=5.0):
    commands, deadline = [], time.monotonic() + timeout_s
    while len(commands) < count and time.monotonic() < deadline:
        commands += publisher.poll_commands()
        time.sleep(0.005)
    return commands


def test_live_file_names_a_loopback_port_and_a_secret(tmp_path, publisher):
    info = json.loads((tmp_path / LIVE_FILE).read_text())
    assert info["format"] == "elps-live" and info["version"] == 1
    assert info["host"] == "127.0.0.1" and info["command_port"] == publisher.command_port
    assert len(info["secret"]) == 32 and int(info["secret"], 16) >= 0
    assert info["started_utc"] and isinstance(info["pid"], int)
    assert read_live_file(tmp_path) == info
    assert (tmp_path / LIVE_FILE).stat().st_mode & 0o077 == 0  # the owner's only


def test_a_missing_or_invalid_live_file_is_an_input_error_naming_it(tmp_path):
    with pytest.raises(InputError, match="live.json: not found"):
        LiveSubscriber(tmp_path)
    (tmp_path / LIVE_FILE).write_text('{"format": "elps-live", "version": 1}')
    with pytest.raises(InputError, match="live.json: expected an elps-live"):
        LiveSubscriber(tmp_path)


def test_ticks_events_and_status_reach_a_subscriber_in_order(tmp_path, publisher):
    (sub,) = subscribe(tmp_path, publisher)
    for k in range(5):
        publisher.tick({"tick": k, "dP": 0.5 * k, "t_host_s": k / 300})
    publisher.event(0.01, 3, "mark", "drug added", note="drug added", client="http x")
    publisher.status("completed", None)
    messages = receive_until(sub, 7)
    assert [m["type"] for m in messages] == ["tick"] * 5 + ["event", "status"]
    assert [m["tick"] for m in messages[:5]] == list(range(5))
    assert messages[2]["dP"] == 1.0 and messages[2]["t_host_s"] == pytest.approx(2 / 300)
    assert abs(messages[0]["wall_unix_s"] - time.time()) < 60
    assert [m["seq"] for m in messages] == sorted(m["seq"] for m in messages)
    event = messages[5]
    assert (event["kind"], event["message"], event["tick"]) == ("mark", "drug added", 3)
    assert event["note"] == "drug added" and event["client"] == "http x"
    assert messages[6]["status"] == "completed" and messages[6]["reason"] is None
    sub.close()


def test_ticks_go_in_batches_and_come_out_one_message_each_exactly(tmp_path, publisher):
    (sub,) = subscribe(tmp_path, publisher)
    values = np.random.default_rng(1).normal(size=100)
    for k, value in enumerate(values):
        publisher.tick({"tick": k, "stage": np.int64(k // 50), "dP": value})
    publisher.flush()
    ticks = receive_until(sub, 100)
    assert [m["tick"] for m in ticks] == list(range(100))
    assert all(type(m["tick"]) is int and type(m["stage"]) is int for m in ticks)
    assert [m["stage"] for m in ticks] == [0] * 50 + [1] * 50
    assert [m["dP"] for m in ticks] == values.tolist()  # float64, bit for bit
    assert len({m["seq"] for m in ticks}) < 10  # a handful of datagrams, not 100
    sub.close()


def test_a_batch_of_wide_ticks_still_fits_one_datagram(tmp_path, publisher):
    (sub,) = subscribe(tmp_path, publisher)
    row = {f"column_with_a_long_name_{i}": float(i) for i in range(100)}
    for _ in range(300):
        publisher.tick(row)
    publisher.flush()
    ticks = receive_until(sub, 300)
    assert len(ticks) == 300 and ticks[-1]["column_with_a_long_name_99"] == 99.0
    sub.close()


def test_a_tick_waits_for_its_batch_at_most_the_batch_time(tmp_path, publisher):
    (sub,) = subscribe(tmp_path, publisher)
    publisher.tick({"tick": 0})
    assert sub.receive(0.05) == []  # waiting for its batch
    time.sleep(TICK_BATCH_S)
    publisher.tick({"tick": 1})  # the next tick after the batch time sends both
    assert [m["tick"] for m in receive_until(sub, 2)] == [0, 1]
    sub.close()


def test_a_small_frame_arrives_as_it_was_sent(tmp_path, publisher):
    (sub,) = subscribe(tmp_path, publisher)
    image = np.arange(120 * 160, dtype=np.uint32).reshape(120, 160).astype(np.uint8)
    publisher.frame(1.25, 37, image)
    (message,) = receive_until(sub, 1)
    assert message["type"] == "frame" and message["index"] == 37 and message["t_host_s"] == 1.25
    assert message["scale"] == 1.0
    np.testing.assert_array_equal(message["image"], image)
    sub.close()


def test_a_large_frame_is_downscaled_to_fit_one_datagram_and_says_by_how_much(tmp_path, publisher):
    (sub,) = subscribe(tmp_path, publisher)
    image = np.full((480, 640), 200, dtype=np.uint8)
    image[:, 320:] = 50  # left half bright, right half dark: INTER_AREA keeps the halves
    publisher.frame(0.5, 1, image)
    (message,) = receive_until(sub, 1)
    small = message["image"]
    assert small.dtype == np.uint8 and small.size + 200 < MAX_DATAGRAM_BYTES
    assert small.shape[1] == round(640 * message["scale"])
    assert small.shape[0] == pytest.approx(480 * message["scale"], abs=1)
    assert 0.3 < message["scale"] < 1
    assert (message["original_width"], message["original_height"]) == (640, 480)
    assert small[:, : small.shape[1] // 2 - 1].min() == 200
    assert small[:, small.shape[1] // 2 + 1 :].max() == 50
    sub.close()


def test_downscale_factor_fits_the_pixels_in_a_datagram():
    assert downscale_factor(160, 120) == 1.0
    for width, height in ((640, 480), (2048, 2048), (4000, 10)):
        s = downscale_factor(width, height)
        assert int(width * s) * int(height * s) <= MAX_DATAGRAM_BYTES - 512


def test_frames_are_rate_limited_to_15_per_second_of_wall_time(tmp_path, publisher):
    (sub,) = subscribe(tmp_path, publisher)
    image = np.zeros((10, 10), np.uint8)
    for i in range(100):  # as fast as possible: all but the first within 1/15 s of it
        publisher.frame(i / 30, i, image)
    messages = receive_until(sub, 2, timeout_s=0.5)
    assert len(messages) >= 1 and messages[0]["index"] == 0
    assert len(messages) <= 2  # a slow machine may let one more through
    sub.close()


def test_a_colour_frame_is_sent_gray(tmp_path, publisher):
    (sub,) = subscribe(tmp_path, publisher)
    publisher.frame(0.0, 0, np.full((8, 6, 3), 90, np.uint8))
    (message,) = receive_until(sub, 1)
    assert message["image"].shape == (8, 6) and message["image"].max() == 90
    sub.close()


def test_commands_with_the_secret_are_received_with_client_and_id(tmp_path, publisher):
    (sub,) = subscribe(tmp_path, publisher)
    ids = [
        sub.send("mark", note="superfusate changed", client="http 127.0.0.1:5000"),
        sub.send("hold"),
    ]
    commands = poll_until(publisher, 2)
    assert commands[0] == Command("mark", "superfusate changed", "http 127.0.0.1:5000", ids[0])
    assert commands[1].op == "hold" and commands[1].note == "" and commands[1].id == ids[1]
    # without a client, the sender's address says who sent it
    assert commands[1].client.startswith("udp 127.0.0.1:")
    sub.close()


def send_raw(publisher, data: bytes) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.sendto(data, ("127.0.0.1", publisher.command_port))


def test_commands_with_a_wrong_or_missing_secret_or_malformed_are_ignored(
    tmp_path, publisher, caplog
):
    secret = read_live_file(tmp_path)["secret"]
    for data in (
        json.dumps({"op": "abort", "id": "1"}).encode(),
        json.dumps({"op": "abort", "id": "2", "secret": "0" * 32}).encode(),
        json.dumps({"op": "abort", "id": "3", "secret": 5}).encode(),
        json.dumps({"op": "mark", "note": 7, "secret": secret}).encode(),
        json.dumps({"note": "no op", "secret": secret}).encode(),
        json.dumps(["abort", secret]).encode(),
        b"\xff\xfe not utf-8",
        b"{not json",
        b"",
    ):
        send_raw(publisher, data)
    send_raw(publisher, json.dumps({"op": "next", "id": "ok", "secret": secret}).encode())
    commands = poll_until(publisher, 1)
    time.sleep(0.05)
    commands += publisher.poll_commands()
    assert [(c.op, c.id) for c in commands] == [("next", "ok")]
    assert sum("wrong secret" in r.message for r in caplog.records) == 3
    # a datagram that claims to subscribe without the secret gets no feed
    send_raw(publisher, json.dumps({"op": "subscribe"}).encode())
    time.sleep(0.05)
    publisher.poll_commands()
    assert publisher.subscribers == 0


def test_commands_are_passed_on_as_sent_for_the_loop_to_refuse(tmp_path, publisher):
    (sub,) = subscribe(tmp_path, publisher)
    sub.send("mark", note="x" * 10_000)
    sub.send("explode")
    commands = poll_until(publisher, 2)
    assert [c.op for c in commands] == ["mark", "explode"]
    assert len(commands[0].note) == 10_000
    sub.close()


def test_command_refusal_names_the_reason():
    assert command_refusal("mark", "drug added (10 µM ACh)") is None
    assert command_refusal("abort", "") is None
    assert "unknown action 'explode'" in command_refusal("explode", "")
    assert "10000 characters; at most 500" in command_refusal("mark", "x" * 10_000)
    assert command_refusal("mark", "x" * MAX_NOTE_CHARS) is None
    for bad in ("two\nlines", "tab\there", "esc\x1b[31m", "nul\x00", "c1\x85"):
        assert "control characters" in command_refusal("mark", bad)


def test_poll_commands_reads_a_bounded_number_of_datagrams_per_call(tmp_path, publisher):
    (sub,) = subscribe(tmp_path, publisher)
    for _ in range(100):
        sub.send("mark", note="n")
    time.sleep(0.05)
    first = publisher.poll_commands()
    assert 0 < len(first) <= 16
    assert len(first) + len(poll_until(publisher, 100 - len(first))) == 100
    sub.close()


def test_a_vanished_subscriber_does_not_raise_in_the_publisher(tmp_path, publisher):
    gone, stays = subscribe(tmp_path, publisher, 2)
    gone.close()  # its port now answers with ICMP port unreachable
    for k in range(200):
        publisher.tick({"tick": k})
        publisher.frame(k, k, np.zeros((4, 4), np.uint8))
        publisher.event(k, k, "stage", "s")
        assert publisher.poll_commands() == []
    publisher.status("completed", None)
    messages = receive_until(stays, 401)
    assert messages[-1]["type"] == "status"
    assert sum(m["type"] == "tick" for m in messages) == 200
    stays.close()


def test_at_most_8_subscribers_get_the_feed(tmp_path, publisher):
    subs = subscribe(tmp_path, publisher, MAX_SUBSCRIBERS + 2)
    time.sleep(0.05)
    publisher.poll_commands()
    assert publisher.subscribers == MAX_SUBSCRIBERS
    publisher.tick({"tick": 1})
    publisher.flush()
    received = [len(s.receive(0.3)) for s in subs]
    assert received[:MAX_SUBSCRIBERS] == [1] * MAX_SUBSCRIBERS
    assert received[MAX_SUBSCRIBERS:] == [0, 0]
    for sub in subs:
        sub.close()


def test_a_subscriber_silent_for_5_s_is_dropped(tmp_path, publisher, monkeypatch):
    subscribe(tmp_path, publisher)
    assert publisher.subscribers == 1
    now = time.monotonic()
    monkeypatch.setattr("elps.live.time.monotonic", lambda: now + 5.5)
    publisher.poll_commands()
    assert publisher.subscribers == 0


def test_the_publisher_never_blocks_on_a_subscriber_that_never_reads(tmp_path, publisher):
    (sub,) = subscribe(tmp_path, publisher)
    image = np.zeros((480, 640), np.uint8)
    for k in range(20_000):  # far more than the subscriber's buffer holds
        publisher.tick({"tick": k, "dP": 1.0, "Pavg": 3.0, "t_host_s": k / 300})
        if k % 100 == 0:
            publisher._last_frame_s = -np.inf  # every 100th tick a frame, beyond the rate limit
            publisher.frame(k, k, image)
        publisher.poll_commands()
    publisher.status("completed", None)  # it got here: nothing blocked
    assert publisher.subscribers == 1
    sub.close()


def test_malformed_feed_datagrams_are_ignored_by_the_subscriber(tmp_path, publisher):
    (sub,) = subscribe(tmp_path, publisher)
    sock = sub._sock.getsockname()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        for data in (
            b"garbage",
            b'{"type": "unknown"}',
            b'{"type": "frame", "width": 4, "height": 4}\n' + b"\x00" * 3,
            b'{"type": "frame", "width": 4, "height": 4}',
            b'{"type": "ticks", "columns": ["tick"], "int_columns": [], "rows": 2}\n' + b"\0" * 8,
            b'{"type": "ticks", "columns": ["t"], "int_columns": ["t"], "rows": 1}\n'
            + np.array([np.nan]).tobytes(),
            b'{"type": "ticks", "columns": [1], "int_columns": [], "rows": 1}\n' + b"\0" * 8,
            b"[1, 2]",
        ):
            raw.sendto(data, sock)
    publisher.tick({"tick": 9})
    publisher.flush()
    messages = receive_until(sub, 1)
    time.sleep(0.05)
    messages += sub.receive(0.05)
    assert [(m["type"], m["tick"]) for m in messages] == [("tick", 9)]
    sub.close()


def test_close_sends_a_status_if_none_was_sent(tmp_path):
    publisher = LivePublisher.open(tmp_path)
    (sub,) = subscribe(tmp_path, publisher)
    publisher.close()
    publisher.close()  # twice is harmless
    publisher.tick({"tick": 1})  # after close: ignored
    (message,) = receive_until(sub, 1)
    assert message["type"] == "status" and message["status"] == "closed"
    assert (tmp_path / LIVE_FILE).exists()
    assert sub.receive(0.05) == []  # the publisher is gone: no error, nothing received
    sub.close()
