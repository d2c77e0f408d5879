"""The control loop with a live feed: published ticks, events and frames, and the operator's
commands (mark, hold / resume, next, abort) applied by the loop, or refused with the reason.

Each run has an operator: a thread that subscribes to the feed (``elps.live``) once the run
directory exists (``acquire(..., on_run_dir=...)``) and acts on what it receives. The sim
runs as fast as it can, so the scripts sequence themselves by the feed: a hold keeps the run
from ending while the operator does what it must."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from conftest import small_protocol

import elps
from elps.acquisition.backend import CameraFrame
from elps.acquisition.hardware.capture import FRAME_COLUMNS, FrameRecorder
from elps.acquisition.hardware.emulator import LinkEmulator
from elps.acquisition.loop import OPERATOR_ABORT, ProtocolClock
from elps.acquisition.protocol import load_protocol
from elps.acquisition.session import SerialOptions, acquire
from elps.errors import InputError
from elps.live import LIVE_FILE, LivePublisher, LiveSubscriber
from elps.rundir import TableWriter, read_events, read_metadata, read_table
from elps.video import VideoWriter

RATE_HZ = 160.0  # the protocols' default loop rate
CLIENT = "http 127.0.0.1:5000"


class Operator(threading.Thread):
    """Runs ``script(self)`` against the feed of a run, keeping every message received.

    ``first``: commands sent at once, from ``on_run_dir``, so that the loop applies them at
    its first tick."""

    def __init__(
        self, run_dir: Path, script: Callable[[Operator], None], first: tuple[str, ...] = ()
    ) -> None:
        super().__init__(daemon=True)
        self.feed = LiveSubscriber(run_dir)
        self.script = script
        self.messages: list[dict] = []
        self.error: BaseException | None = None
        self.ids: dict[str, str] = {}
        for op in first:
            self.send(op)

    def run(self) -> None:
        try:
            self.script(self)
        except BaseException as exc:  # raised again in the test by finish()
            self.error = exc
        finally:
            self.feed.close()

    def wait_for(self, predicate: Callable[[dict], bool], timeout_s: float = 60.0) -> dict:
        """The first message (received earlier or now) for which ``predicate`` holds."""
        seen = 0
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for message in self.messages[seen:]:
                if predicate(message):
                    return message
            seen = len(self.messages)
            self.messages += self.feed.receive(0.2)
        raise TimeoutError("the feed never showed what the operator waits for")

    def send(self, op: str, note: str = "") -> str:
        command_id = self.feed.send(op, note=note, client=CLIENT)
        self.ids.setdefault(op, command_id)
        return command_id

    def finish(self) -> None:
        self.join(10)
        if self.error is not None:
            raise self.error


def tick_at_least(k: int) -> Callable[[dict], bool]:
    return lambda m: m["type"] == "tick" and m["tick"] >= k


def acknowledged(action: str, refused: bool = False) -> Callable[[dict], bool]:
    return lambda m: (
        m["type"] == "event"
        and m["kind"] == "operator"
        and m["action"] == action
        and ("refused" in m) == refused
    )


def is_status(m: dict) -> bool:
    return m["type"] == "status"


def run_live(write_protocol, tmp_path, protocol: dict, script, first=(), **options):
    """Acquire ``protocol`` live with an operator running ``script``; (run, operator)."""
    operators: list[Operator] = []

    def start(run_dir: Path) -> None:
        operators.append(Operator(run_dir, script, first))
        operators[0].start()

    run = acquire(
        write_protocol(protocol),
        tmp_path / "run",
        progress=False,
        live=True,
        on_run_dir=start,
        **options,
    )
    operators[0].finish()
    return run, operators[0]


def run_live_on_link(write_protocol, tmp_path, protocol: dict, script, first=()):
    """``run_live`` on the link backend, through an emulator of the link firmware."""
    emulator = LinkEmulator(load_protocol(write_protocol(protocol)))
    thread = emulator.start()
    try:
        return run_live(
            write_protocol,
            tmp_path,
            protocol,
            script,
            first=first,
            backend="link",
            serial_options=SerialOptions(port=emulator.port),
        )
    finally:
        emulator.stop()
        thread.join(2)


def by_kind(run_dir: Path, kind: str) -> list[dict]:
    return [e for e in read_events(run_dir / "events.jsonl") if e["kind"] == kind]


THREE_STAGES = small_protocol(
    {"name": "ramp", "duration_s": 20, "dP": {"type": "ramp", "start": 0, "end": 2}, "Pavg": 3},
    {"name": "flow", "duration_s": 6, "dP": 1, "Pavg": 3},
    {"name": "tail", "duration_s": 2, "dP": 0.5, "Pavg": 3},
)
N_RAMP, N_FLOW, N_TAIL = 3200, 960, 320
HELD_TICKS = 600  # 3.75 s: with it the ramp stage is long enough for a 5 s window


def steer(op: Operator) -> None:
    """Mark and hold in the ramp; refused commands while held; resume; next."""
    op.wait_for(tick_at_least(100))
    op.send("mark", "drug added (10 µM ACh)")
    op.send("hold")
    held = op.wait_for(acknowledged("hold"))
    # while held the run cannot end: the refused commands now
    op.send("mark", "x" * 10_000)
    op.send("mark", "two\nlines \x1b[31mred")
    op.send("explode")
    op.send("hold")  # already on hold
    op.wait_for(lambda m: sum(acknowledged(a, True)(m) for a in ("mark", "explode", "hold")))
    op.wait_for(tick_at_least(held["tick"] + HELD_TICKS))
    op.send("resume")
    resumed = op.wait_for(acknowledged("resume"))
    op.wait_for(tick_at_least(resumed["tick"] + 20))
    op.send("next")  # the ramp has thousands of ticks to go: it skips them
    op.wait_for(is_status)


@pytest.fixture(scope="module")
def steered(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("steered")

    def write(data):
        path = tmp_path / "protocol.yaml"
        path.write_text(json.dumps(data))
        return path

    return run_live(write, tmp_path, THREE_STAGES, steer)


def test_a_mark_is_an_event_with_its_note_client_and_id(steered):
    run, op = steered
    (mark,) = by_kind(run.run_dir, "mark")
    assert mark["note"] == mark["message"] == "drug added (10 µM ACh)"
    assert mark["client"] == CLIENT and mark["id"] == op.ids["mark"]
    ack = [e for e in by_kind(run.run_dir, "operator") if e["id"] == op.ids["mark"]]
    assert len(ack) == 1 and ack[0]["action"] == "mark" and ack[0]["note"] == mark["note"]
    assert ack[0]["t_host_s"] == mark["t_host_s"] and ack[0]["tick"] == mark["tick"]
    # published on the feed as written
    assert any(
        m["type"] == "event" and m["kind"] == "mark" and m["id"] == mark["id"] for m in op.messages
    )


def test_a_hold_keeps_the_references_and_lengthens_the_run(steered):
    run, _ = steered
    ops = {e["action"]: e for e in by_kind(run.run_dir, "operator") if "refused" not in e}
    h, r = ops["hold"]["tick"], ops["resume"]["tick"]
    assert r - h >= HELD_TICKS
    control, _ = read_table(run.run_dir / "control")
    ref = control["dP_ref"].to_numpy()
    assert np.all(ref[h : r + 1] == ref[h])  # held, from the hold's tick through the resume's
    assert np.all(control["stage"].to_numpy()[h : r + 1] == 0)
    step = ref[h] - ref[h - 1]  # the ramp's step per tick, before and after the hold
    assert step > 0 and ref[r + 1] - ref[r] == pytest.approx(step)
    metadata = read_metadata(run.run_dir)
    assert metadata["status"] == "completed" and metadata["live"] is True
    assert metadata["ticks"] == len(control) == run.outcome.ticks
    assert metadata["n_ticks"] == N_RAMP + N_FLOW + N_TAIL


def test_next_skips_the_rest_of_the_stage(steered):
    run, _ = steered
    ops = {e["action"]: e for e in by_kind(run.run_dir, "operator") if "refused" not in e}
    held = ops["resume"]["tick"] - ops["hold"]["tick"]
    x = ops["next"]["tick"]
    control, _ = read_table(run.run_dir / "control")
    stage = control["stage"].to_numpy()
    assert stage[x - 1] == 0 and stage[x] == 1
    ramp_refs_run = np.count_nonzero(stage == 0) - held
    assert 100 < ramp_refs_run < N_RAMP - 500
    # the later stages run whole, from their start
    assert np.count_nonzero(stage == 1) == N_FLOW and np.count_nonzero(stage == 2) == N_TAIL
    assert control["dP_ref"][x] == 1.0
    (flow,) = [e for e in by_kind(run.run_dir, "stage") if e["stage"] == 1]
    assert flow["tick"] == x
    assert len(control) == ramp_refs_run + held + N_FLOW + N_TAIL


def test_refused_commands_are_operator_events_naming_the_reason(steered):
    run, op = steered
    refused = [e for e in by_kind(run.run_dir, "operator") if "refused" in e]
    reasons = {(e["action"], e["refused"]) for e in refused}
    assert reasons == {
        ("mark", "note of 10000 characters; at most 500"),
        (
            "mark",
            "note holds control characters (line breaks, tabs, escapes); expected one line of text",
        ),
        ("explode", "unknown action 'explode'; expected one of mark, hold, resume, next, abort"),
        ("hold", "already on hold"),
    }
    assert all(len(e["note"]) <= 80 and e["client"] == CLIENT for e in refused)
    # neither a mark nor a change: one mark, one hold, and the run completed
    assert len(by_kind(run.run_dir, "mark")) == 1
    assert run.outcome.status == "completed"
    assert op.wait_for(is_status)["status"] == "completed"


def test_the_feed_carries_every_tick_and_the_final_status(steered):
    run, op = steered
    control, _ = read_table(run.run_dir / "control")
    ticks = {m["tick"]: m for m in op.messages if m["type"] == "tick"}
    assert len(ticks) > 0.5 * len(control)  # a datagram may be dropped when the reader lags
    k = max(ticks)
    for name in ("t_host_s", "stage", "dP_ref", "dP", "Pavg", "u1", "x1", "valve"):
        assert ticks[k][name] == pytest.approx(control[name][k], rel=1e-12, abs=1e-12)
    status = op.wait_for(is_status)
    assert (status["status"], status["reason"]) == ("completed", None)


def test_a_run_with_a_hold_and_a_next_is_processed_by_its_stages(steered):
    """Windows of 5 s within each stage as the control table's ``stage`` column has it: the
    held ticks lengthen the ramp stage in time, its skipped part is not there."""
    run, _ = steered
    control, _ = read_table(run.run_dir / "control")
    t_s, stage = control["t_host_s"].to_numpy(), control["stage"].to_numpy()
    windows = elps.process_run(run.run_dir, progress=False).windows
    assert sorted(set(windows["stage"])) == [0, 1]  # the 2 s tail is under half a window
    for s in (0, 1):
        ticks_t = t_s[stage == s]
        # how long the stage ran (held ticks included): 5 s windows, a last one >= 2.5 s
        duration_s = len(ticks_t) / RATE_HZ
        expected = int(duration_s // 5) + (duration_s % 5 >= 2.5)
        mine = windows[windows["stage"] == s]
        assert len(mine) == expected >= 1
        assert mine["t_start_s"].iloc[0] == pytest.approx(ticks_t[0], abs=0.01)
        assert mine["t_end_s"].iloc[-1] <= ticks_t[-1] + 1 / RATE_HZ + 1e-9
    flow = windows[windows["stage"] == 1].iloc[0]
    assert flow["t_end_s"] - flow["t_start_s"] == pytest.approx(5.0, abs=0.02)


def test_abort_puts_the_rig_in_its_safe_state_and_ends_the_run(write_protocol, tmp_path):
    def abort(op: Operator) -> None:
        op.wait_for(tick_at_least(50))
        op.send("abort")
        op.wait_for(is_status)

    run, op = run_live(write_protocol, tmp_path, THREE_STAGES, abort)
    assert (run.outcome.status, run.outcome.reason) == ("aborted", OPERATOR_ABORT)
    metadata = read_metadata(run.run_dir)
    assert (metadata["status"], metadata["reason"]) == ("aborted", "operator abort")
    events = read_events(run.run_dir / "events.jsonl")
    kinds = [e["kind"] for e in events]
    assert kinds[-2:] == ["operator", "safe_state"]
    assert events[-2]["action"] == "abort" and events[-2]["id"] == op.ids["abort"]
    assert events[-2]["client"] == CLIENT
    assert run.outcome.ticks < N_RAMP
    status = op.wait_for(is_status)
    assert (status["status"], status["reason"]) == ("aborted", "operator abort")


def test_a_subscriber_that_crashes_mid_run_leaves_the_run_untouched(write_protocol, tmp_path):
    """A monitor process that dies while subscribed: the run goes on and completes."""
    crashed: list[int] = []

    def crash_then_resume(op: Operator) -> None:
        child = subprocess.run(
            [
                sys.executable,
                "-c",
                "import os, sys\n"
                "from elps.live import LiveSubscriber\n"
                "feed, n = LiveSubscriber(sys.argv[1]), 0\n"
                "while n < 300:\n"
                "    n += len(feed.receive(1.0))\n"
                "os._exit(3)\n",
                str(op.feed.run_dir),
            ],
            timeout=60,
        )
        crashed.append(child.returncode)
        op.send("resume")
        op.wait_for(is_status)

    protocol = small_protocol({"name": "flow", "duration_s": 2, "dP": 0.5, "Pavg": 3})
    # held from the first tick: the run waits for the crash
    run, op = run_live(write_protocol, tmp_path, protocol, crash_then_resume, first=("hold",))
    assert crashed == [3]
    assert run.outcome.status == "completed"
    ops = {e["action"]: e["tick"] for e in by_kind(run.run_dir, "operator")}
    assert ops["hold"] == 0
    assert run.outcome.ticks == 320 + ops["resume"]


def test_frames_of_the_simulated_camera_are_published(write_protocol, tmp_path):
    def watch(op: Operator) -> None:
        for _ in range(3):
            seen = sum(m["type"] == "frame" for m in op.messages)
            op.wait_for(
                lambda m, seen=seen: (
                    m["type"] == "frame" and sum(x["type"] == "frame" for x in op.messages) > seen
                )
            )
        op.send("resume")
        op.wait_for(is_status)

    protocol = small_protocol({"name": "flow", "duration_s": 1, "dP": 0.5, "Pavg": 3}, camera=True)
    run, op = run_live(write_protocol, tmp_path, protocol, watch, first=("hold",))
    frames = [m for m in op.messages if m["type"] == "frame"]
    assert len(frames) >= 3
    assert all(f["image"].shape == (120, 160) and f["scale"] == 1.0 for f in frames)
    indices = [f["index"] for f in frames]
    assert indices == sorted(indices) and len(set(indices)) == len(indices)
    assert run.outcome.status == "completed" and run.outcome.frames > 0


def test_the_recorder_hands_live_camera_frames_to_the_feed(tmp_path):
    """The hardware path: ``FrameRecorder.on_frame`` (the capture thread's recorder)."""
    publisher = LivePublisher.open(tmp_path)
    feed = LiveSubscriber(tmp_path)
    deadline = time.monotonic() + 5
    while not publisher.subscribers and time.monotonic() < deadline:
        publisher.poll_commands()
    video = VideoWriter(tmp_path / "camera", 30.0, 64, 48, "FFV1")
    table = TableWriter(tmp_path / "camera" / "frames", FRAME_COLUMNS, "camera frame times")
    recorder = FrameRecorder(video, table)
    recorder.on_frame = publisher.frame
    image = np.full((48, 64), 77, np.uint8)
    assert recorder.record(CameraFrame(5, float("nan"), 0.2, image, False), 1.5) == 0
    recorder.close()
    table.close()
    messages = []
    while not messages and time.monotonic() < deadline:
        messages = feed.receive(0.2)
    (frame,) = messages
    assert (frame["index"], frame["t_host_s"]) == (5, 1.5)
    np.testing.assert_array_equal(frame["image"], image)
    publisher.close()
    feed.close()


def test_a_live_camera_on_the_link_backend_is_on_the_feed_downscaled(write_protocol, tmp_path):
    """The capture thread's frames (a 640x480 replayed file) reach the feed, downscaled."""
    clip = VideoWriter(tmp_path / "clip", 30.0, 640, 480, "FFV1")
    for image in np.random.default_rng(0).integers(0, 256, (30, 480, 640), dtype=np.uint8):
        clip.write(image, wait=True)
    clip.close()
    protocol = small_protocol({"name": "flow", "duration_s": 1, "dP": 0.5, "Pavg": 3})
    protocol["camera"] = {"enabled": True, "codec": "FFV1", "source": "clip/video_0000.avi"}

    def watch(op: Operator) -> None:
        op.wait_for(lambda m: m["type"] == "frame")
        op.send("resume")
        op.wait_for(is_status)

    run, op = run_live_on_link(write_protocol, tmp_path, protocol, watch, first=("hold",))
    assert run.outcome.status == "completed" and run.outcome.frames > 0
    frame = next(m for m in op.messages if m["type"] == "frame")
    height, width = frame["image"].shape
    assert 0.3 < frame["scale"] < 1 and width == round(640 * frame["scale"])
    assert abs(height - 480 * frame["scale"]) <= 1


def test_on_run_dir_is_called_before_the_first_tick_with_live_json_there(write_protocol, tmp_path):
    seen = {}

    def check(run_dir: Path) -> None:
        seen["live"] = json.loads((run_dir / LIVE_FILE).read_text())
        seen["control_bytes"] = (run_dir / "control.bin").stat().st_size
        seen["metadata"] = read_metadata(run_dir)

    path = write_protocol(small_protocol({"name": "flow", "duration_s": 0.5, "dP": 0.5, "Pavg": 3}))
    run = acquire(path, tmp_path / "live", progress=False, live=True, on_run_dir=check)
    assert seen["live"]["format"] == "elps-live" and seen["control_bytes"] == 0
    assert seen["metadata"]["status"] == "running" and seen["metadata"]["live"] is True
    assert run.outcome.status == "completed" and run.outcome.ticks == 80
    # without live: no live.json, and the callback still comes
    dirs: list[Path] = []
    run = acquire(path, tmp_path / "quiet", progress=False, on_run_dir=dirs.append)
    assert dirs == [run.run_dir] and not (run.run_dir / LIVE_FILE).exists()
    assert read_metadata(run.run_dir)["live"] is False


def test_a_failing_on_run_dir_leaves_an_aborted_run_saying_why(write_protocol, tmp_path):
    def fail(run_dir: Path) -> None:
        raise OSError("port 8000 in use")

    path = write_protocol(small_protocol())
    with pytest.raises(OSError, match="port 8000 in use"):
        acquire(path, tmp_path / "run", progress=False, live=True, on_run_dir=fail)
    metadata = read_metadata(tmp_path / "run")
    assert metadata["status"] == "aborted"
    assert metadata["reason"] == "error before the first tick: OSError: port 8000 in use"


def test_live_is_refused_on_the_uno32_backend_before_anything_exists(write_protocol, tmp_path):
    path = write_protocol(small_protocol())
    with pytest.raises(InputError, match="--monitor: the uno32 backend cannot be steered live"):
        acquire(
            path,
            tmp_path / "run",
            backend="uno32",
            serial_options=SerialOptions(port="/dev/elps-no-such-port"),
            live=True,
        )
    assert not (tmp_path / "run").exists()


def test_hold_and_mark_on_the_link_backend(write_protocol, tmp_path):
    """The link's host-side loop takes the same commands: the device ticks on while held."""

    def hold_then_resume(op: Operator) -> None:
        held = op.wait_for(acknowledged("hold"))
        op.send("mark", "on the link")
        op.wait_for(tick_at_least(held["tick"] + 100))
        op.send("resume")
        op.wait_for(is_status)

    protocol = small_protocol({"name": "flow", "duration_s": 1, "dP": 0.5, "Pavg": 3})
    run, op = run_live_on_link(
        write_protocol, tmp_path, protocol, hold_then_resume, first=("hold",)
    )
    assert run.outcome.status == "completed"
    ops = {e["action"]: e["tick"] for e in by_kind(run.run_dir, "operator")}
    assert ops["hold"] == 0 and ops["resume"] >= 100
    assert run.outcome.ticks == 160 + ops["resume"]
    (mark,) = by_kind(run.run_dir, "mark")
    assert mark["note"] == "on the link" and mark["client"] == CLIENT


def test_the_protocol_clock_holds_resumes_and_skips_to_the_next_stage():
    clock = ProtocolClock(np.array([0, 0, 0, 1, 1, 2]))
    clock.advance()
    assert clock.index == 1
    assert clock.refusal("resume") == "not on hold"
    clock.apply("hold")
    assert clock.refusal("hold") == "already on hold"
    for _ in range(5):
        clock.advance()
    assert clock.index == 1  # held
    clock.apply("resume")
    clock.advance()
    assert clock.index == 2
    clock.apply("hold")
    clock.apply("next")  # ends the hold, at the first tick of stage 1
    assert (clock.index, clock.held) == (3, False)
    clock.apply("next")
    assert clock.index == 5
    clock.apply("next")  # from the last stage: past the end, the run completes
    assert clock.index == 6 == clock.n_ticks
