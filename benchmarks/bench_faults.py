"""Fault trials: what a run directory keeps when the acquisition is killed, interrupted, runs
out of disk or loses its device, and what the parsers do with random and mutated input.

Every trial runs the real commands in subprocesses (``elps-acquire``, ``elps-emulate``,
``elps-process``) and checks the run directory afterwards:

* ``kill``: SIGKILL at a random moment of a sim run (paced to the wall clock, with a camera
  whose video rolls over to a new segment every second) or of a link run (``elps-emulate
  link`` in lockstep). Moments: ``startup`` (0-2.5 s after launch, before or while the run
  directory appears), ``mid-stage``, ``stage-boundary`` (as the second stage's event
  appears), ``segment`` (sim: as a new video segment appears), ``metadata`` (as metadata.json
  appears, or as the run's last event is written, just before the final metadata write).
  Checks: the run opens with ``elps.open_run`` and ``elps-process`` ends with a documented
  exit code (0, 1 or 2, never 3) and no traceback; its status is not ``completed`` unless
  every tick is there; the control data lost before the kill (kill time - ``start_utc`` - the
  last row's ``t_host_s``) is at most 1 s; every video frame logged up to 1 s before the kill
  decodes.
* ``signal``: SIGTERM or SIGINT mid-run: exit 1, status ``aborted`` with reason
  ``interrupted (SIGINT/SIGTERM)``, ``safe_state`` the last event, every tick the loop made
  on disk, and rows up to the signal (at most 0.1 s lost, which on a loaded machine includes
  the paced simulation's lag behind the wall clock).
* ``diskfull``: ``--out`` on a 20 MiB tmpfs filled up to a random few hundred KiB (needs
  root and ``mount``; skipped with the reason otherwise): exit 1, one line on stderr, no
  traceback; the device (link: the emulator's log) safe within 2 ticks of the tick that could
  not be written; the run directory opens with what reached the disk.
* ``device``: the emulator's ``disconnect`` fault (the cable pulled) at a random tick of a
  link or uno32 run: exit 1, status ``aborted``, reason ``fault: link lost...``, the rows up
  to the fault kept.
* ``camera``: a link run (``elps-emulate link --realtime``) whose camera, a looped clip
  through ``FaultyCamera``, stalls for 2 s, hangs, ends or fails 1-4 s in: the run completes
  with every tick; the ``camera`` event is in events.jsonl during the run, a stall within
  ``CAMERA_REPORT_S`` of the last frame and its end too; ``elps-process`` exits 0, lists a
  camera gap covering the fault and the report warns of it.
* ``fuzz``: random and mutated byte strings through the link frame reader, ``decode_frame``
  and ``parse_message`` (only ``FrameError``), random and mutated lines through the uno32
  ``parse_line`` (never raises).

Usage: python benchmarks/bench_faults.py [--trials 100] [--fuzz 1000000] [--kinds kill,...]
                                         [--seed 0]
Prints one line per trial and a table: trials, failures, the most data lost, trials that
could not be made (``not run``: the harness or a command that would not start; listed, not
counted), and each failure's detail.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import IO
from unittest import mock

import numpy as np
import yaml

import elps
from elps.acquisition import session
from elps.acquisition.hardware import capture, link, uno32
from elps.acquisition.hardware.capture import FaultyCamera
from elps.errors import InputError
from elps.rundir import read_events, read_metadata, read_table
from elps.video import VideoWriter, count_frames, load_frames, segment_path

STAGE_S = 4.0
LINK_STAGE_S = 60.0
"""A lockstep link run goes about 10x faster than real time: its stages are longer, so that
its kill moments fall inside it."""
LOOP_RATE_HZ = 160.0
MAX_LOST_S = 1.0
SIGNAL_LOST_S = 0.1
INTERRUPTED = "interrupted (SIGINT/SIGTERM)"
KILL_MOMENTS = ("startup", "mid-stage", "stage-boundary", "segment", "metadata")
TMPFS_MiB = 20
POLL_S = 0.002


def protocol(directory: Path, *, camera: bool, stage_s: float = STAGE_S) -> Path:
    """Two stages of ``stage_s``; a small camera whose video rolls over every second."""
    data = {
        "name": "faults",
        "seed": 3,
        "loop_rate_hz": LOOP_RATE_HZ,
        "camera": {
            "enabled": camera,
            "width_px": 160,
            "height_px": 120,
            "um_per_px": 8.0,
            "segment_s": 1.0,
        },
        "stages": [
            {"name": "first", "duration_s": stage_s, "dP": 0.5, "Pavg": 3},
            {"name": "second", "duration_s": stage_s, "dP": 1.0, "Pavg": 3},
        ],
    }
    path = directory / f"faults_{'cam' if camera else 'nocam'}_{stage_s:g}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _stage_s(backend: str) -> float:
    return STAGE_S if backend == "sim" else LINK_STAGE_S


@dataclass
class Trial:
    """One trial's outcome: what was done, the data lost (s), and what went wrong."""

    kind: str
    backend: str
    moment: str
    lost_s: float = 0.0
    failures: list[str] = field(default_factory=list)
    note: str = ""
    not_run: str = ""
    """Why the trial could not be made (the harness, or a command that would not start):
    such a trial is listed, not counted."""


# --- processes ---------------------------------------------------------------------------


def _command(name: str) -> list[str]:
    return [sys.executable, "-m", "elps.cli", name]


class Emulator:
    """``elps-emulate DEVICE PROTOCOL`` in a subprocess; ``port`` is the pty it printed."""

    def __init__(self, device: str, protocol_path: Path, *extra: str, log_path: Path) -> None:
        args = [*_command("emulate"), device, str(protocol_path), "--log", str(log_path), *extra]
        if device == "uno32":
            args += ["--start-delay-s", "0"]
        self.log_path = log_path
        self.proc = subprocess.Popen(
            args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        self.port = self.proc.stdout.readline().strip()
        if not self.port:
            raise RuntimeError(f"elps-emulate printed no port: {self.proc.stderr.read()}")

    def device_log(self) -> list[dict]:
        if not self.log_path.exists():
            return []
        return [json.loads(line) for line in self.log_path.read_text().splitlines() if line]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc.stdout.close()
        self.proc.stderr.close()


def start_acquire(
    protocol_path: Path,
    run_dir: Path,
    backend: str,
    port: str | None,
    *extra: str,
    output: IO[str] | None = None,
) -> subprocess.Popen:
    """``elps-acquire`` on ``protocol_path`` (sim: paced; else on ``port``) with ``extra``
    arguments; its stdout and stderr piped, or written to ``output`` (a long run, whose
    warnings would fill a pipe nobody reads meanwhile)."""
    args = [*_command("acquire"), str(protocol_path), "--out", str(run_dir), "--quiet", *extra]
    if backend == "sim":
        args.append("--realtime")
    else:
        args += ["--backend", backend, "--port", port, "--reset-wait-s", "0.3"]
    pipe = subprocess.PIPE if output is None else output
    stderr = subprocess.PIPE if output is None else subprocess.STDOUT
    return subprocess.Popen(args, stdout=pipe, stderr=stderr, text=True)


def wait_for(proc: subprocess.Popen, ready: Callable[[], bool], timeout_s: float = 60) -> bool:
    """Poll ``ready`` every POLL_S until it holds (True) or the process ends (False)."""
    deadline = time.monotonic() + timeout_s
    while not ready():
        if proc.poll() is not None or time.monotonic() > deadline:
            return False
        time.sleep(POLL_S)
    return True


def _rows(run_dir: Path) -> bool:
    path = run_dir / "control.bin"
    return path.exists() and path.stat().st_size > 0


def _event_seen(run_dir: Path, text: str) -> Callable[[], bool]:
    path = run_dir / "events.jsonl"
    return lambda: path.exists() and text in path.read_text()


def _last_line(text: str) -> str:
    lines = text.strip().splitlines()
    return lines[-1] if lines else ""


def process(run_dir: Path) -> tuple[int, str]:
    """``elps-process RUN_DIR``: exit code and stderr."""
    proc = subprocess.run(
        [*_command("process"), str(run_dir), "--quiet", "--scheduler", "serial"],
        capture_output=True,
        text=True,
    )
    return proc.returncode, proc.stderr


# --- checks ------------------------------------------------------------------------------


def check_opens_and_processes(run_dir: Path, failures: list[str]) -> None:
    """``elps.open_run`` opens it; ``elps-process`` exits 0, 1 or 2 without a traceback."""
    try:
        elps.open_run(run_dir)
    except InputError as exc:
        failures.append(f"open_run: InputError: {exc}")
    except Exception as exc:
        failures.append(f"open_run: {type(exc).__name__}: {exc}")
    code, stderr = process(run_dir)
    if code not in (0, 1, 2) or "Traceback" in stderr:
        failures.append(f"elps-process exit {code}: {stderr.strip().splitlines()[-1:]}")


def lost_before_s(run_dir: Path, at_utc: float) -> float:
    """Control data (s) missing before ``at_utc`` (Unix s): the time from the run's start to
    then, less the last row's host time. An upper bound: the start-up between the metadata
    write and the first tick, and any lag of the simulation behind the wall clock, count."""
    meta = read_metadata(run_dir)
    start = datetime.fromisoformat(meta["start_utc"]).timestamp()
    control, _ = read_table(run_dir / "control")
    last_s = float(control.t_host_s.iloc[-1]) if len(control) else 0.0
    return max(0.0, at_utc - start - last_s)


def check_video(run_dir: Path, at_utc: float, failures: list[str]) -> None:
    """Every frame logged up to MAX_LOST_S before ``at_utc`` is in the video and decodes."""
    camera = run_dir / "camera"
    if not (camera / "frames.json").exists():
        return
    meta = read_metadata(run_dir)
    start = datetime.fromisoformat(meta["start_utc"]).timestamp()
    frames, _ = read_table(camera / "frames")
    wanted = frames[frames.t_host_s <= at_utc - start - MAX_LOST_S]
    if not len(wanted):
        return
    need = int(wanted.video_index.max()) + 1
    have = count_frames(camera)
    if have < need:
        failures.append(f"video: {have} frames decodable, {need} logged before kill - 1 s")
        return
    images = load_frames(camera, 0, need)
    if len(images) != need:
        failures.append(f"video: {len(images)} of {need} frames decoded")


# --- trials ------------------------------------------------------------------------------


def kill_trial(backend: str, moment: str, rng: np.random.Generator, work: Path) -> Trial:
    """SIGKILL a sim or link run at ``moment``; see the module docstring."""
    trial = Trial("kill", backend, moment)
    run_dir = work / "run"
    path = protocol(work, camera=backend == "sim", stage_s=_stage_s(backend))
    emulator = Emulator("link", path, log_path=work / "device.jsonl") if backend == "link" else None
    proc = start_acquire(path, run_dir, backend, emulator.port if emulator else None)
    try:
        if moment == "startup":
            time.sleep(rng.uniform(0.0, 2.5))
            reached = True
        elif moment == "mid-stage":
            reached = wait_for(proc, lambda: _rows(run_dir))
            time.sleep(rng.uniform(0.2, STAGE_S * 0.9))
        elif moment == "stage-boundary":
            reached = wait_for(proc, _event_seen(run_dir, '"stage": 1'))
        elif moment == "segment":
            segment = run_dir / "camera" / f"video_{int(rng.integers(1, 6)):04d}.avi"
            reached = wait_for(proc, segment.exists)
        else:  # a metadata write: the first one, or the last event before the final one
            if rng.random() < 0.5:
                reached = wait_for(proc, (run_dir / "metadata.json").exists)
            else:
                reached = wait_for(proc, _event_seen(run_dir, '"safe_state"'))
        finished_first = proc.poll() is not None
        proc.kill()
        killed_utc = time.time()
        _, stderr = proc.communicate()
    finally:
        if emulator is not None:
            emulator.stop()
    if not reached or finished_first:
        trial.note = "the run ended before the kill"
    if not (run_dir / "metadata.json").exists():
        if finished_first:  # it never started (a broken install, a bad protocol)
            trial.not_run = f"elps-acquire exit {proc.returncode}: {_last_line(stderr)}"
        trial.note = "killed before the run directory was written"
        return trial
    check_opens_and_processes(run_dir, trial.failures)
    if trial.failures:  # it does not open: the rest cannot be checked
        return trial
    meta = read_metadata(run_dir)
    control, _ = read_table(run_dir / "control")
    if meta["status"] == "completed" and len(control) < meta["n_ticks"]:
        trial.failures.append(f"status completed with {len(control)} of {meta['n_ticks']} ticks")
    if meta["status"] == "running" or finished_first:
        trial.lost_s = lost_before_s(run_dir, killed_utc) if not finished_first else 0.0
        if trial.lost_s > MAX_LOST_S:
            trial.failures.append(f"lost {trial.lost_s:.2f} s of control data")
        check_video(run_dir, killed_utc, trial.failures)
    return trial


def signal_trial(backend: str, signum: int, rng: np.random.Generator, work: Path) -> Trial:
    """SIGTERM or SIGINT mid-run: exit 1, interrupted, safe_state last, flushed."""
    trial = Trial("signal", backend, signal.Signals(signum).name)
    run_dir = work / "run"
    path = protocol(work, camera=backend == "sim", stage_s=_stage_s(backend))
    emulator = Emulator("link", path, log_path=work / "device.jsonl") if backend == "link" else None
    proc = start_acquire(path, run_dir, backend, emulator.port if emulator else None)
    try:
        wait_for(proc, lambda: _rows(run_dir))
        time.sleep(rng.uniform(0.2, 2.0))
        if proc.poll() is not None:
            trial.note = "the run ended before the signal"
            return trial
        proc.send_signal(signum)
        sent_utc = time.time()
        _, stderr = proc.communicate(timeout=30)
    finally:
        if emulator is not None:
            emulator.stop()
    if proc.returncode != 1 or "Traceback" in stderr:
        trial.failures.append(f"exit {proc.returncode}: {stderr.strip().splitlines()[-1:]}")
    meta = read_metadata(run_dir)
    if meta["status"] != "aborted" or meta["reason"] != INTERRUPTED:
        trial.failures.append(f"status {meta['status']}, reason {meta['reason']!r}")
    events = read_events(run_dir / "events.jsonl")
    if not events or events[-1]["kind"] != "safe_state":
        trial.failures.append("safe_state is not the last event")
    control, _ = read_table(run_dir / "control")
    if len(control) < meta.get("ticks", 0):  # a tick the loop made is not on disk
        trial.failures.append(f"{len(control)} rows on disk of the {meta['ticks']} ticks made")
    trial.lost_s = lost_before_s(run_dir, sent_utc)
    if trial.lost_s > SIGNAL_LOST_S:
        trial.failures.append(f"lost {trial.lost_s:.2f} s before the signal")
    check_opens_and_processes(run_dir, trial.failures)
    return trial


def tmpfs(directory: Path) -> str | None:
    """Mount a TMPFS_MiB tmpfs on ``directory``; None, or why it could not be mounted."""
    directory.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return "not root, or no mount command"
    result = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={TMPFS_MiB}m", "tmpfs", str(directory)],
        capture_output=True,
        text=True,
    )
    return None if result.returncode == 0 else f"mount refused: {result.stderr.strip()}"


def unmount(directory: Path) -> None:
    subprocess.run(["umount", str(directory)], capture_output=True)


def disk_full_trial(backend: str, rng: np.random.Generator, work: Path) -> Trial:
    """``--out`` on a nearly full tmpfs; see the module docstring."""
    trial = Trial("diskfull", backend, "")
    mount = work / "disk"
    why = tmpfs(mount)
    if why is not None:
        trial.note = f"skipped: {why}"
        return trial
    try:
        free_kib = int(rng.integers(64, 640))
        statvfs = os.statvfs(mount)
        filler_bytes = statvfs.f_bavail * statvfs.f_frsize - free_kib * 1024
        with open(mount / "filler", "wb") as f:
            f.truncate(0)
            f.write(b"\0" * filler_bytes)
        trial.moment = f"{free_kib} KiB free"
        run_dir = mount / "run"
        path = protocol(work, camera=backend == "sim", stage_s=30.0)
        emulator = (
            Emulator("link", path, log_path=work / "device.jsonl") if backend == "link" else None
        )
        proc = start_acquire(path, run_dir, backend, emulator.port if emulator else None)
        try:
            _, stderr = proc.communicate(timeout=120)
            time.sleep(0.3)  # the emulator's log of the STOP
            device = emulator.device_log() if emulator else []
        finally:
            if emulator is not None:
                emulator.stop()
        lines = [line for line in stderr.strip().splitlines() if line]
        if proc.returncode != 1 or "Traceback" in stderr:
            trial.failures.append(f"exit {proc.returncode}: {lines[-1:]}")
        if not any("No space left" in line for line in lines):
            trial.failures.append(f"no disk-full message: {lines[-3:]}")
        trial.note = lines[-1][:100] if lines else ""
        if not (run_dir / "metadata.json").exists():
            trial.note = "refused before the run directory was written: " + trial.note
            return trial
        control, _ = read_table(run_dir / "control")
        events = read_events(run_dir / "events.jsonl")
        faults = [e["tick"] for e in events if e["kind"] == "fault"]
        fault_s = [e["t_host_s"] for e in events if e["kind"] == "fault"]
        if emulator is not None:
            safe = [e["tick"] for e in device if e["kind"] == "safe"]
        else:
            safe = [e["tick"] for e in events if e["kind"] == "safe_state"]
        if not faults or not safe:
            # the event log's last page was full too: the rows on disk bound the fault tick
            trial.note += " (no fault event)"
            faults = faults or [len(control)]
        if not safe:
            trial.failures.append("no safe state recorded")
        elif safe[-1] - faults[0] > 2:
            trial.failures.append(f"safe at tick {safe[-1]}, the write failed at {faults[0]}")
        # what was buffered when the write failed is lost: up to a flush interval (host time)
        if fault_s and len(control):
            trial.lost_s = max(0.0, fault_s[0] - float(control.t_host_s.iloc[-1]))
        if not any(run_dir.name in line for line in lines[-1:]):
            trial.failures.append(f"the message names no file of the run: {lines[-1:]}")
        try:
            elps.open_run(run_dir)
        except Exception as exc:
            trial.failures.append(f"open_run: {type(exc).__name__}: {exc}")
    finally:
        unmount(mount)
    return trial


def device_trial(backend: str, rng: np.random.Generator, work: Path) -> Trial:
    """The emulator's ``disconnect`` fault at a random tick."""
    tick = int(rng.integers(20, 2 * STAGE_S * LOOP_RATE_HZ - 20))
    trial = Trial("device", backend, f"disconnect@{tick}")
    run_dir = work / "run"
    path = protocol(work, camera=False)
    emulator = Emulator(
        backend, path, "--fault", f"disconnect@{tick}", log_path=work / "device.jsonl"
    )
    proc = start_acquire(path, run_dir, backend, emulator.port)
    try:
        _, stderr = proc.communicate(timeout=120)
    finally:
        emulator.stop()
    if proc.returncode != 1 or "Traceback" in stderr:
        trial.failures.append(f"exit {proc.returncode}: {stderr.strip().splitlines()[-1:]}")
    meta = read_metadata(run_dir)
    if meta["status"] != "aborted" or not str(meta["reason"]).startswith("fault: link lost"):
        trial.failures.append(f"status {meta['status']}, reason {meta['reason']!r}")
    events = read_events(run_dir / "events.jsonl")
    if not events or events[-1]["kind"] != "safe_state":
        trial.failures.append("safe_state is not the last event")
    control, _ = read_table(run_dir / "control")
    trial.lost_s = max(0, tick - 1 - len(control)) / LOOP_RATE_HZ
    if len(control) < tick - 1:
        trial.failures.append(f"{len(control)} rows kept of the {tick} before the fault")
    check_opens_and_processes(run_dir, trial.failures)
    return trial


CAMERA_FAULTS = FaultyCamera.FAULTS
CAMERA_STALL_S = 2.0
CAMERA_REPORT_S = capture.STALL_S + 1.0
"""Latest a stall may be reported after the last frame (s): the stall time, the watchdog's
quarter-period and room for a loaded machine."""


def camera_clip(directory: Path, fps: float = 30.0, n: int = 30) -> Path:
    """A short lossless clip of a bright band (a vessel) that the link run's camera loops."""
    rows = np.arange(48)[:, None]
    with VideoWriter(directory, fps, 64, 48, "FFV1", queue_frames=n) as writer:
        for i in range(n):
            band = (np.abs(rows - 24) < 8 + 2 * np.sin(2 * np.pi * i / n)) * 160 + 40
            writer.write(np.broadcast_to(band, (48, 64)).astype(np.uint8), wait=True)
    return segment_path(directory, 0)


def camera_trial(fault: str, rng: np.random.Generator, work: Path) -> Trial:
    """A link run (``elps-emulate link --realtime``: the video of a lockstep run cannot be
    placed on the device clock, so processing would ignore it) whose camera (a looped clip through
    ``FaultyCamera``) stalls, hangs, ends or fails 1-4 s in. Checks: the run completes with
    every tick; the capture's ``camera`` events reach events.jsonl while the run goes on (at
    a tick before its last) and a stall is reported within CAMERA_REPORT_S of the last frame
    (a ``stall`` also resumes); every logged frame decodes; ``elps-process`` exits 0, its
    results list a camera gap covering the fault and the report warns of it."""
    at_s = float(rng.uniform(1.0, 4.0))
    trial = Trial("camera", "link", f"{fault}@{at_s:.1f}s")
    path = protocol(work, camera=True)
    data = yaml.safe_load(path.read_text())
    data["camera"]["source"] = str(camera_clip(work / "clip"))
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    cameras: list[FaultyCamera] = []

    def faulty(camera, base_dir):
        source = capture.VideoFileSource(camera.source, loop=True)
        cameras.append(FaultyCamera(source, fault, at_s, CAMERA_STALL_S))
        return cameras[-1]

    # the camera is on trial, not the host's timing: a watchdog (1 s) and a sample timeout
    # (2 s) that a loaded machine does not trip (device loss has its own trials)
    emulator = Emulator(
        "link", path, "--realtime", "--watchdog-ticks", "160", log_path=work / "device.jsonl"
    )
    run_dir = work / "run"
    try:
        with mock.patch.object(session, "open_frame_source", faulty):
            run = session.acquire(
                path,
                run_dir,
                backend="link",
                serial_options=session.SerialOptions(
                    port=emulator.port, reset_wait_s=0.3, timeout_s=2.0
                ),
                progress=False,
            )
    finally:
        emulator.stop()
    meta = read_metadata(run_dir)
    control, _ = read_table(run_dir / "control")
    trial.lost_s = (meta["n_ticks"] - len(control)) / LOOP_RATE_HZ
    if run.outcome.status != "completed" or len(control) != meta["n_ticks"]:
        trial.failures.append(f"{run.outcome.status}, {len(control)} of {meta['n_ticks']} ticks")
    if cameras[0].fired_s is None:
        trial.note = "the run ended before the fault"
        return trial
    events = [e for e in read_events(run_dir / "events.jsonl") if e["kind"] == "camera"]
    first = {"stall": "camera stalled", "hang": "camera stalled", "end": "camera stream ended"}
    wanted = first.get(fault, "camera capture failed")
    hit = [e for e in events if e["message"].startswith(wanted)]
    if not hit:
        trial.failures.append(f"no '{wanted}' event: {[e['message'] for e in events]}")
    elif hit[0]["tick"] >= len(control) - 1:
        trial.failures.append(f"'{wanted}' written at the end (tick {hit[0]['tick']}), not live")
    elif wanted == "camera stalled":
        late_s = hit[0]["t_host_s"] - hit[0]["last_frame_s"]
        trial.note = f"stall reported {late_s:.2f} s after the last frame"
        if late_s > CAMERA_REPORT_S:
            trial.failures.append(f"stall reported {late_s:.2f} s after the last frame")
    if fault == "stall" and not any(
        e["message"].startswith("camera frames resumed") for e in events
    ):
        trial.failures.append("no 'camera frames resumed' event")
    frames, _ = read_table(run_dir / "camera" / "frames")
    if count_frames(run_dir / "camera") < len(frames):
        trial.failures.append(f"{count_frames(run_dir / 'camera')} of {len(frames)} frames decode")
    code, stderr = process(run_dir)
    if code != 0 or "Traceback" in stderr:
        trial.failures.append(f"elps-process exit {code}: {_last_line(stderr)}")
        return trial
    sync = json.loads((run_dir / "processed" / "sync.json").read_text())
    gaps = sync["attrs"]["camera_gaps"]
    if fault == "stall":
        covering = [g for g in gaps if g["end_s"] - g["start_s"] >= 0.8 * CAMERA_STALL_S]
    else:
        covering = [g for g in gaps if g["lost"]]
    if not covering:
        trial.failures.append(f"no camera gap for the {fault}: {gaps}")
    report = (run_dir / "processed" / "report.html").read_text()
    if "camera gap" not in report:
        trial.failures.append("the report does not mark the camera gap")
    return trial


# --- fuzzing -----------------------------------------------------------------------------


VALID_FRAMES = [
    link.Hello().frame(),
    link.Sample(7, 123456, -40, 90, 8000, 8100, 1, 0).frame(),
    link.Command(7, 1200, -1200, 1).frame(),
    link.HelloAck(1, 1, 160000, 500, 5000, 16, 10000, 2, b"elps-emu", 1).frame(),
    link.Stopped(9).frame(),
    link.Boot(1, 1, 0).frame(),
]
"""One valid frame of each message kind: the seeds of the mutated inputs (here and in
tests/test_fuzzing.py)."""
VALID_LINES = [
    "0.500 3.000  0.498 3.010  1.234 -1.234  0.100 -0.100  3.500 2.500  0",
    "1.234 -1.234  0.100 -0.100  3.500 2.500  0",
    "1.234 -1.234  0.100 -0.100  3.500 2.500  1",
    uno32.DONE,
    *uno32.INTERLOCK_LINES[:2],
]
"""Valid uno32 lines of each kind (data in two modes, the valve on, done, interlocks)."""


def mutate(data: bytes, rng: np.random.Generator) -> bytes:
    """Flip, insert, delete or overwrite a few bytes of ``data``."""
    out = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        op = int(rng.integers(4))
        i = int(rng.integers(len(out) + 1))
        if op == 0 and out:
            out[min(i, len(out) - 1)] ^= 1 << int(rng.integers(8))
        elif op == 1:
            out[i:i] = rng.integers(0, 256, int(rng.integers(1, 4)), dtype=np.uint8).tobytes()
        elif op == 2 and out:
            del out[i : i + int(rng.integers(1, 4))]
        elif out:
            out[min(i, len(out) - 1)] = int(rng.integers(256))
    return bytes(out)


def link_input(data: bytes) -> None:
    """What the host does with received bytes: frames, payloads, messages. Only FrameError
    may come out of decode_frame and parse_message."""
    for frame in link.FrameReader().feed(data + link.DELIMITER):
        try:
            link.parse_message(link.decode_frame(frame))
        except link.FrameError:
            pass


def uno32_input(line: str) -> None:
    """parse_line classifies every line; it never raises."""
    for mode in uno32.MODES:
        kind, values = uno32.parse_line(line, mode)
        assert kind in ("data", "done", "interlock", "other"), kind
        assert (values is None) == (kind != "data")


def fuzz(n: int, rng: np.random.Generator) -> list[Trial]:
    """``n`` inputs each through the link host's decoder and the uno32 line parser, half
    random, half mutated valid ones; a crash is an exception other than FrameError."""
    trials = []
    frames = VALID_FRAMES
    lines = [line.encode() for line in VALID_LINES]
    for name, feed, valid, as_text in (
        ("link", link_input, frames, False),
        ("uno32", uno32_input, lines, True),
    ):
        trial = Trial("fuzz", name, f"{n} inputs")
        crashes: dict[str, int] = {}
        for i in range(n):
            if i % 2:
                data = mutate(valid[i % len(valid)], rng)
            else:
                data = rng.integers(0, 256, int(rng.integers(0, 80)), dtype=np.uint8).tobytes()
            try:
                feed(data.decode("latin-1") if as_text else data)
            except Exception as exc:
                key = f"{type(exc).__name__}: {exc}"[:120]
                crashes[key] = crashes.get(key, 0) + 1
        trial.failures = [f"{count}x {key}" for key, count in crashes.items()]
        trials.append(trial)
    return trials


# --- the tables --------------------------------------------------------------------------


def schedule(kind: str, i: int) -> tuple[str, str | int]:
    """Backend and moment (or signal) of trial ``i`` of ``kind``."""
    if kind == "kill":
        # each moment a fifth of the trials, alternately sim and link (segment: sim only)
        moment = KILL_MOMENTS[i % len(KILL_MOMENTS)]
        return "sim" if moment == "segment" else ("sim", "link")[i // 5 % 2], moment
    if kind == "signal":
        return ("sim", "link")[i % 2], (signal.SIGTERM, signal.SIGINT)[(i // 2) % 2]
    if kind == "diskfull":
        return ("sim", "link")[i % 2], ""
    if kind == "device":
        return ("link", "uno32")[i % 2], ""
    if kind == "camera":
        return "link", CAMERA_FAULTS[i % len(CAMERA_FAULTS)]
    raise ValueError(kind)


def one_trial(kind: str, i: int, rng: np.random.Generator, work: Path) -> Trial:
    """Trial ``i`` of ``kind``; a harness error makes it not run (listed, not counted)."""
    backend, moment = schedule(kind, i)
    try:
        if kind == "kill":
            return kill_trial(backend, moment, rng, work)
        if kind == "signal":
            return signal_trial(backend, moment, rng, work)
        if kind == "diskfull":
            return disk_full_trial(backend, rng, work)
        if kind == "device":
            return device_trial(backend, rng, work)
        return camera_trial(moment, rng, work)
    except InputError as exc:  # the run directory it left cannot be read: the product's fault
        return Trial(kind, backend, str(moment), failures=[f"InputError: {exc}"])
    except Exception as exc:  # e.g. the emulator would not start
        return Trial(kind, backend, str(moment), not_run=f"{type(exc).__name__}: {exc}"[:200])


def run_trials(kind: str, n: int, rng: np.random.Generator) -> list[Trial]:
    """``n`` trials of ``kind`` spread over its backends and moments."""
    trials = []
    for i in range(n):
        with tempfile.TemporaryDirectory(prefix=f"elps-faults-{kind}-") as tmp:
            trial = one_trial(kind, i, rng, Path(tmp))
        status = "FAIL " + "; ".join(trial.failures) if trial.failures else "ok"
        if trial.not_run:
            status = "NOT RUN " + trial.not_run
        print(
            f"  {trial.kind:8s} {trial.backend:5s} {trial.moment:18s} lost {trial.lost_s:5.2f} s"
            f"  {status}  {trial.note}",
            flush=True,
        )
        trials.append(trial)
    return trials


def table(trials: list[Trial]) -> str:
    """Markdown: kind, backend, moment (kill), trials, failures, most data lost, not run."""
    rows = [
        "| kind | backend | moment | trials | failures | most lost (s) | not run |",
        "|---|---|---|---|---|---|---|",
    ]
    keys = sorted({(t.kind, t.backend, t.moment if t.kind == "kill" else "") for t in trials})
    for kind, backend, moment in keys:
        group = [
            t for t in trials if (t.kind, t.backend) == (kind, backend) and moment in ("", t.moment)
        ]
        made = [t for t in group if not t.not_run]
        failed = sum(bool(t.failures) for t in made)
        lost = max((t.lost_s for t in made), default=0.0)
        rows.append(
            f"| {kind} | {backend} | {moment} | {len(made)} | {failed} | {lost:.2f} "
            f"| {len(group) - len(made)} |"
        )
    return "\n".join(rows)


KINDS = ("kill", "signal", "diskfull", "device", "camera", "fuzz")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=100, help="kill trials (others: a fifth)")
    parser.add_argument("--fuzz", type=int, default=1_000_000, help="inputs per parser")
    parser.add_argument("--kinds", default=",".join(KINDS))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)  # open_run's warnings about killed runs
    rng = np.random.default_rng(args.seed)
    trials: list[Trial] = []
    for kind in args.kinds.split(","):
        print(f"{kind}:", flush=True)
        if kind == "fuzz":
            t0 = time.perf_counter()
            trials += fuzz(args.fuzz, rng)
            print(f"  {2 * args.fuzz} inputs in {time.perf_counter() - t0:.0f} s")
        else:
            n = args.trials if kind == "kill" else max(2, args.trials // 5)
            trials += run_trials(kind, n, rng)
    print()
    print(table(trials))
    failed = [t for t in trials if t.failures and not t.not_run]
    for t in failed:
        print(f"FAIL {t.kind} {t.backend} {t.moment}: {'; '.join(t.failures)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
