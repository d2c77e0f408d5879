"""Camera capture: replay and OpenCV sources, frame counters and drops, the recorder, the
capture thread beside the control loop, and video in serial runs end to end."""

from __future__ import annotations

import json
import logging
import threading
import time

import numpy as np
import pytest

import elps
from elps.acquisition.backend import CameraFrame
from elps.acquisition.config import CameraConfig
from elps.acquisition.hardware import capture as capture_module
from elps.acquisition.hardware.capture import (
    FRAME_COLUMNS,
    FaultyCamera,
    FrameCounter,
    FrameRecorder,
    OpenCVSource,
    VideoFileSource,
    frame_step,
    open_frame_source,
)
from elps.acquisition.hardware.emulator import LinkEmulator, Uno32Emulator
from elps.acquisition.protocol import load_protocol
from elps.acquisition.session import SerialOptions, acquire
from elps.errors import InputError
from elps.rundir import TableWriter, read_table
from elps.video import VideoWriter, count_frames, load_frames, segment_path

W, H = 64, 48


def clip_frames(n: int) -> np.ndarray:
    """n distinct (H, W) uint8 frames (a ramp that shifts by 7 grey levels a frame)."""
    ramp = np.arange(W)[None, :] + 3 * np.arange(H)[:, None]
    return np.stack([(ramp + 7 * i) % 256 for i in range(n)]).astype(np.uint8)


@pytest.fixture
def clip(tmp_path):
    """A 60-frame lossless (FFV1) clip at 100 fps; returns (path, frames)."""
    frames = clip_frames(60)
    with VideoWriter(tmp_path / "clip", 100.0, W, H, "FFV1", queue_frames=64) as writer:
        for frame in frames:
            writer.write(frame, wait=True)
    return segment_path(tmp_path / "clip", 0), frames


def test_frame_step_counts_whole_periods():
    T = 1 / 30
    assert [frame_step(k * T, T) for k in (0.2, 1.0, 1.49, 1.51, 3.0)] == [1, 1, 1, 2, 3]


def test_frame_counter_turns_timestamp_gaps_into_counter_gaps():
    """Frames 3, 6, 7 and 8 never came; timestamps jitter by up to 0.3 period."""
    T = 1 / 30
    exposures = [0, 1, 2, 4, 5, 9, 10]
    jitter = [0.0, 0.3, -0.3, 0.25, -0.2, 0.3, -0.3]
    counter = FrameCounter(T)
    assert [counter.index((k + j) * T) for k, j in zip(exposures, jitter, strict=True)] == (
        exposures
    )


class ManualTime:
    """Stands in for the ``time`` module of elps.acquisition.hardware.capture: ``monotonic``
    reads a clock that only ``sleep`` moves, so that a replay's pacing is exact whatever the
    machine's speed (a reader late by a period or more skips frames, as a camera's would)."""

    def __init__(self) -> None:
        self.now_s = 1000.0

    def monotonic(self) -> float:
        return self.now_s

    def sleep(self, duration_s: float) -> None:
        self.now_s += max(0.0, duration_s)


@pytest.fixture
def manual_time(monkeypatch) -> ManualTime:
    clock = ManualTime()
    monkeypatch.setattr(capture_module, "time", clock)
    return clock


def test_replay_gives_the_files_frames_on_its_timeline(clip, manual_time):
    """A reader that is never late gets every frame, each at its time from the first read
    (the replay waits for it: none comes early), with its camera time."""
    path, frames = clip
    source = VideoFileSource(path)
    assert (source.fps, source.width_px, source.height_px) == (100.0, W, H)
    t_start = manual_time.now_s
    got = []
    while (item := source.read()) is not None:
        got.append(item)
    source.close()
    assert [f.frame_index for f, _ in got] == list(range(len(frames)))
    for frame, _ in got:
        np.testing.assert_array_equal(frame.image, frames[frame.frame_index])
        assert frame.camera_time_s == frame.frame_index / 100.0
    host = np.array([t for _, t in got]) - t_start
    np.testing.assert_allclose(host, np.arange(len(frames)) / 100.0, atol=1e-9)


def test_replay_skips_the_frames_a_slow_reader_missed(clip, manual_time):
    path, frames = clip
    source = VideoFileSource(path, loop=True)
    first, _ = source.read()
    manual_time.sleep(0.055)  # the reader comes back 5.5 periods later
    later, _ = source.read()
    source.close()
    assert (first.frame_index, later.frame_index) == (0, 5)
    np.testing.assert_array_equal(later.image, frames[5])
    assert later.camera_time_s == 5 / 100.0


def test_looped_replay_runs_on_like_a_camera(clip, manual_time):
    path, frames = clip
    source = VideoFileSource(path, fps=1000.0, loop=True)
    got = [source.read()[0] for _ in range(150)]
    source.close()
    assert [f.frame_index for f in got] == list(range(150))  # on through 2.5 passes
    for frame in got:
        np.testing.assert_array_equal(frame.image, frames[frame.frame_index % len(frames)])


def test_opencv_source_reads_a_stream_url_in_gray_with_its_timestamps(clip):
    """A file:// URL goes through OpenCV like a network stream; opening reads two frames."""
    path, frames = clip
    source = open_frame_source(CameraConfig(source=f"file://{path}"))
    assert isinstance(source, OpenCVSource) and source.stamped_by_camera
    assert (source.fps, source.width_px, source.height_px) == (100.0, W, H)
    got = [source.read()[0] for _ in range(5)]
    source.close()
    for k, frame in enumerate(got):
        np.testing.assert_array_equal(frame.image, frames[k + 2])
        assert frame.frame_index == k
        assert frame.camera_time_s == pytest.approx((k + 2) / 100.0)


def test_camera_source_specs(clip, tmp_path):
    path, _ = clip
    source = open_frame_source(CameraConfig(source="clip/video_0000.avi"), base_dir=tmp_path)
    assert isinstance(source, VideoFileSource) and source.path == path
    source.close()
    with pytest.raises(InputError, match="camera.source 'missing.avi': no such video file"):
        open_frame_source(CameraConfig(source="missing.avi"), base_dir=tmp_path)
    with pytest.raises(InputError, match="camera.source 'sim'"):
        open_frame_source(CameraConfig())
    with pytest.raises(InputError, match="camera.source 57: OpenCV cannot open"):
        open_frame_source(CameraConfig(source=57))


def _recorder(tmp_path, width=W, height=H, queue_frames=64):
    video = VideoWriter(tmp_path / "camera", 30.0, width, height, "FFV1", queue_frames=queue_frames)
    table = TableWriter(tmp_path / "camera" / "frames", FRAME_COLUMNS, "camera frame times")
    return FrameRecorder(video, table), table


def test_recorder_logs_the_stored_frames_and_counts_the_missing_ones(tmp_path):
    recorder, table = _recorder(tmp_path)
    frames = clip_frames(10)
    delivered = [0, 1, 2, 5, 6, 9]  # the camera lost 3, 4, 7 and 8
    for k in delivered:
        frame = CameraFrame(k, float("nan"), k / 30, frames[k], False)
        assert recorder.record(frame, 0.5 + k / 30) == delivered.index(k)
    recorder.close()
    table.close()
    assert (recorder.stored, recorder.dropped_frames) == (6, 4)
    rows, _ = read_table(tmp_path / "camera" / "frames")
    np.testing.assert_array_equal(rows["frame_index"], delivered)
    np.testing.assert_array_equal(rows["video_index"], np.arange(6))
    np.testing.assert_allclose(rows["t_host_s"], 0.5 + np.array(delivered) / 30)
    np.testing.assert_array_equal(load_frames(tmp_path / "camera"), frames[delivered])


def test_a_slow_encoder_costs_frames_not_waiting(tmp_path, encoder_gate):
    """The encoder held up on the first frame (by the test's gate) behind a one-frame queue:
    of a burst of 99 more, one waits in the queue and 98 are refused at once, counted as
    dropped, leaving no row; every row's frame is in the video."""
    recorder, table = _recorder(tmp_path, queue_frames=1)
    frames = clip_frames(100)

    def record(k: int) -> int | None:
        return recorder.record(CameraFrame(k, float("nan"), k / 30, frames[k], False), k / 30)

    stored = [record(0)]
    stored += encoder_gate.run_while_shut(lambda: [record(k) for k in range(1, 100)])
    recorder.close()
    table.close()
    assert stored == [0, 1] + [None] * 98
    assert (recorder.stored, recorder.dropped_frames) == (2, 98)
    rows, _ = read_table(tmp_path / "camera" / "frames")
    np.testing.assert_array_equal(rows["frame_index"], [0, 1])
    np.testing.assert_array_equal(rows["video_index"], [0, 1])
    np.testing.assert_array_equal(load_frames(tmp_path / "camera"), frames[:2])


def _protocol(write_protocol, camera: dict) -> object:
    return write_protocol(
        {
            "name": "camera",
            "seed": 4,
            "camera": {"enabled": True, "codec": "FFV1", **camera},
            "controller": {"model": "rig"},
            "stages": [{"name": "flow", "duration_s": 2, "dP": 1.0, "Pavg": 3}],
        }
    )


def _serial_run(backend, path, out, **options):
    if backend == "link":
        emulator = LinkEmulator(load_protocol(path))
    else:
        emulator = Uno32Emulator(load_protocol(path), start_delay_s=0)
    thread = emulator.start()
    # a generous sample timeout: a loaded machine's pause is not a lost device here
    opts = SerialOptions(port=emulator.port, reset_wait_s=0.3, timeout_s=5.0, **options)
    try:
        return acquire(path, out, backend=backend, serial_options=opts, progress=False)
    finally:
        emulator.stop()
        thread.join(2)


@pytest.mark.parametrize("backend", ["link", "uno32"])
def test_serial_run_with_a_replay_camera_stores_video_and_frame_times(
    write_protocol, tmp_path, clip, backend
):
    path, frames = clip
    protocol = _protocol(write_protocol, {"source": "clip/video_0000.avi", "um_per_px": 2.5})
    run = _serial_run(backend, protocol, tmp_path / "run")
    assert run.outcome.status == "completed"
    rows, units = read_table(run.run_dir / "camera" / "frames")
    assert units["t_host_s"] == "s" and len(rows) >= 5
    assert run.outcome.frames == len(rows) == count_frames(run.run_dir / "camera")
    index = rows["frame_index"].to_numpy().astype(int)
    assert np.all(np.diff(index) > 0) and np.all(np.diff(rows["t_host_s"]) > 0)
    assert run.outcome.dropped_frames == index[-1] + 1 - len(rows)
    np.testing.assert_array_equal(rows["video_index"], np.arange(len(rows)))
    np.testing.assert_array_equal(rows["t_camera_s"], index / 100.0)
    np.testing.assert_array_equal(load_frames(run.run_dir / "camera"), frames[index])
    ds = elps.open_run(run.run_dir)
    # frames are on the control stream's clock: they come while the ticks come
    assert ds.time.values[0] - 0.5 < rows["t_host_s"].iloc[0] < ds.time.values[-1]
    meta = json.loads((run.run_dir / "metadata.json").read_text())
    camera = meta["camera"]
    assert (camera["fps"], camera["width_px"], camera["height_px"]) == (100.0, W, H)
    assert camera["um_per_px"] == 2.5 and camera["source"] == "clip/video_0000.avi"
    assert meta["frames"] == len(rows) and meta["dropped_frames"] == run.outcome.dropped_frames


class BlockedCamera:
    """A camera whose read never returns until released (a hung driver)."""

    fps, width_px, height_px = 30.0, W, H

    def __init__(self) -> None:
        self.release = threading.Event()
        self.closed = False

    def read(self):
        self.release.wait()

    def close(self) -> None:
        self.closed = True


def test_a_hung_camera_does_not_hold_up_the_control_loop(
    write_protocol, tmp_path, clip, monkeypatch, caplog
):
    camera = BlockedCamera()
    monkeypatch.setattr(elps.acquisition.session, "open_frame_source", lambda *a: camera)
    monkeypatch.setattr(capture_module, "STOP_TIMEOUT_S", 0.1)
    protocol = _protocol(write_protocol, {"source": "any"})
    with caplog.at_level(logging.WARNING):
        run = _serial_run("link", protocol, tmp_path / "run")
    camera.release.set()
    assert run.outcome.status == "completed" and run.outcome.ticks == 2 * 160
    assert run.outcome.frames == 0 and not camera.closed  # not closed under a pending read
    assert "camera read did not return" in caplog.text
    events = [json.loads(x) for x in (run.run_dir / "events.jsonl").read_text().splitlines()]
    assert events[-1]["kind"] == "safe_state"


def test_sim_camera_on_hardware_means_no_video_and_says_so(write_protocol, tmp_path, caplog):
    protocol = _protocol(write_protocol, {"source": "sim"})
    with caplog.at_level(logging.WARNING):
        run = _serial_run("link", protocol, tmp_path / "run")
    assert run.outcome.status == "completed" and not (run.run_dir / "camera").exists()
    assert "simulated camera exists only on the sim backend" in caplog.text


def test_live_camera_on_the_sim_backend_is_refused(write_protocol, tmp_path, clip):
    protocol = _protocol(write_protocol, {"source": "clip/video_0000.avi"})
    with pytest.raises(InputError, match="the sim backend films with its simulated camera"):
        acquire(protocol, tmp_path / "run", progress=False)


# --- a camera that stalls, hangs, ends or fails mid-run ------------------------------------


def wait_until(condition, timeout_s: float = 30.0) -> bool:
    """Poll ``condition`` until it holds; False after ``timeout_s`` (generous: CI is slow)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


class GatedCamera:
    """Frames only while the test opens the gate: each ``open(n)`` lets ``n`` frames out, at
    once, and the camera then blocks again (stalls) until the next ``open``."""

    fps, width_px, height_px = 30.0, W, H

    def __init__(self) -> None:
        self._allowed = threading.Semaphore(0)
        self._index = 0
        self._image = clip_frames(1)[0]
        self.closed = threading.Event()

    def open(self, n: int) -> None:
        for _ in range(n):
            self._allowed.release()

    def read(self):
        while not self._allowed.acquire(timeout=0.05):
            if self.closed.is_set():
                return None
        self._index += 1
        return CameraFrame(self._index - 1, float("nan"), 0.0, self._image, False), time.monotonic()

    def close(self) -> None:
        self.closed.set()


def _capture(tmp_path, camera, stall_s: float, clock=None):
    """A capture thread on ``camera``; its run clock ``clock``, or the s since now."""
    recorder, table = _recorder(tmp_path)
    t0 = time.monotonic()
    clock = clock or (lambda: time.monotonic() - t0)
    thread = capture_module.CaptureThread(camera, recorder, clock, stall_s=stall_s)
    return thread, table


class RunClock:
    """A run clock that moves only when the test sets ``now_s``: the stall watchdog sees the
    silences the test makes, not the pauses of a loaded machine."""

    def __init__(self) -> None:
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


def _messages(events) -> list[str]:
    return [message.split(":")[0].split(" after")[0] for _, message, _ in events]


def test_a_stalled_camera_is_reported_once_per_stall_and_its_return_too(tmp_path, caplog):
    """No frame for stall_s: one 'stalled' event (and a warning), however long the stall;
    the next frame: 'resumed' with the gap. ``take_events`` hands out each event once."""
    camera = GatedCamera()
    thread, table = _capture(tmp_path, camera, stall_s=0.3)
    with caplog.at_level(logging.WARNING):
        thread.start()  # no frame yet: the camera stalls from the start
        assert wait_until(lambda: len(thread.events) == 1)
        first = thread.take_events()
        assert _messages(first) == ["camera stalled"] and thread.take_events() == []
        t_stall, _, fields = first[0]
        assert t_stall >= 0.3 and fields["frames"] == 0
        time.sleep(0.6)  # twice the stall time more: still one stall, not one per check
        assert thread.events == first
        camera.open(5)
        assert wait_until(lambda: len(thread.events) == 2)
        t_resume, message, fields = thread.events[1]
        assert message.startswith("camera frames resumed") and fields["gap_s"] >= 0.9
        assert t_resume > t_stall and fields["frames"] >= 1
        assert wait_until(lambda: len(thread.events) == 3)  # gate shut again: a second stall
    assert _messages(thread.take_events()) == ["camera frames resumed", "camera stalled"]
    assert thread.events[2][2]["frames"] == 5 and thread.events[2][2]["last_frame_s"] > t_stall
    camera.close()  # switched off while stalled: lost for good, no stall after it
    thread.stop()
    table.close()
    assert _messages(thread.take_events()) == ["camera stream ended"]
    assert caplog.text.count("camera stalled") == 2 and "camera frames resumed" in caplog.text


def test_a_camera_that_keeps_delivering_is_never_reported_stalled(tmp_path, clip):
    path, frames = clip
    camera = FaultyCamera(VideoFileSource(path, loop=True), "stall", at_s=1e9)
    # a stall time far beyond a frame period (10 ms) and beyond a loaded machine's pauses
    thread, table = _capture(tmp_path, camera, stall_s=2.0)
    thread.start()
    assert wait_until(lambda: thread.recorder.stored >= 300)  # 3 s of frames at 100 fps
    thread.stop()
    table.close()
    assert thread.events == []


@pytest.mark.parametrize(
    ("fault", "first"),
    [
        ("end", "camera stream ended"),
        ("fail", "camera capture failed: OSError: camera unplugged (injected fault)"),
        ("hang", "camera stalled"),
    ],
)
def test_a_lost_camera_is_reported_once_and_not_as_a_stall(tmp_path, clip, fault, first):
    """The stream ended or failed: the camera is lost for good, one event, and no stall
    however long the silence after it; a hung camera is a stall that never ends. The run
    clock stands still until the fault, so that only the silence after it can be a stall."""
    path, frames = clip
    camera = FaultyCamera(VideoFileSource(path, loop=True), fault, at_s=0.2)
    clock = RunClock()
    thread, table = _capture(tmp_path, camera, stall_s=0.2, clock=clock)
    thread.start()
    assert wait_until(lambda: camera.fired_s is not None)
    if fault != "hang":  # the capture itself reports the loss
        assert wait_until(lambda: thread.events)
    clock.now_s = 1e3  # long after the last frame
    assert wait_until(lambda: thread.events)
    time.sleep(0.5)  # ten of the watchdog's checks: time for a (wrong) stall event to follow
    thread.stop()
    table.close()
    assert len(thread.events) == 1 and thread.events[0][1].startswith(first)
    assert thread.events[0][2]["frames"] == thread.recorder.stored > 0


def test_faulty_camera_passes_frames_until_its_fault(clip, manual_time):
    """``end`` 0.05 s after the first read: the frames of those 0.05 s at 100 fps, in order,
    then the end (5 to 7: a read that began before the moment gets its frame, and where a
    sum of periods falls against 0.05 s is the floating point's)."""
    path, frames = clip
    camera = FaultyCamera(VideoFileSource(path), "end", at_s=0.05)
    got = []
    while (item := camera.read()) is not None:
        got.append(item[0].frame_index)
    assert camera.fired_s is not None and got == list(range(len(got))) and 5 <= len(got) <= 7
    with pytest.raises(ValueError, match="fault: expected one of stall, hang, end, fail"):
        FaultyCamera(VideoFileSource(path), "melt", at_s=0)


@pytest.mark.parametrize("backend", ["link", "uno32"])
@pytest.mark.parametrize(("fault", "first"), [("hang", "camera stalled"), ("end", "camera stream")])
def test_camera_events_reach_the_event_log_while_the_run_goes_on(
    write_protocol, tmp_path, clip, monkeypatch, fault, first, backend
):
    """A camera that hangs or ends at once: the run completes with every tick, and the
    capture's event is in events.jsonl at a tick before the last (written live, not at the
    run's end)."""
    path, _ = clip
    monkeypatch.setattr(capture_module, "STALL_S", 0.05)
    monkeypatch.setattr(capture_module, "STOP_TIMEOUT_S", 0.1)
    cameras = []

    def faulty(camera, base_dir):
        cameras.append(FaultyCamera(VideoFileSource(path, loop=True), fault, at_s=0.0))
        return cameras[-1]

    monkeypatch.setattr(elps.acquisition.session, "open_frame_source", faulty)
    protocol = write_protocol(
        {
            "name": "camera",
            "seed": 4,
            "camera": {"enabled": True, "codec": "FFV1", "source": "any"},
            "controller": {"model": "rig"},
            "stages": [{"name": "flow", "duration_s": 20, "dP": 1.0, "Pavg": 3}],
        }
    )
    run = _serial_run(backend, protocol, tmp_path / "run")
    cameras[0].close()
    assert run.outcome.status == "completed" and run.outcome.ticks == 20 * 160
    events = [json.loads(x) for x in (run.run_dir / "events.jsonl").read_text().splitlines()]
    camera_events = [e for e in events if e["kind"] == "camera"]
    assert len(camera_events) == 1 and camera_events[0]["message"].startswith(first)
    assert camera_events[0]["tick"] < run.outcome.ticks - 1
    assert events[-1]["kind"] == "safe_state"
