"""Shared test helpers: small protocols written to temporary files, and real-time
acquisitions started in a subprocess."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import TypeVar

import pytest
import yaml


def benchmark(name: str) -> ModuleType:
    """benchmarks/NAME.py as a module (benchmarks are scripts, not a package), loaded once:
    tests that check a benchmark's trials, or share its inputs, use it."""
    if name not in sys.modules:
        path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # its dataclasses look their module up there
        spec.loader.exec_module(module)
    return sys.modules[name]


@pytest.fixture
def write_protocol(tmp_path: Path):
    """Write a protocol dict as YAML under tmp_path and return its path."""

    def write(data: dict, name: str = "protocol.yaml") -> Path:
        path = tmp_path / name
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        return path

    return write


def small_protocol(*stages: dict, camera: bool = False, **top) -> dict:
    """A protocol with the given stages (default: 3 s at dP 0.5, Pavg 3) and no camera."""
    data = {
        "name": "test",
        "seed": 1,
        "camera": {"enabled": camera, "width_px": 160, "height_px": 120, "um_per_px": 8.0},
        "stages": list(stages) or [{"name": "flow", "duration_s": 3, "dP": 0.5, "Pavg": 3}],
    }
    data.update(top)
    return data


@pytest.fixture
def start_realtime_run():
    """A function (protocol path, run dir) -> (process, t_first_s) that starts elps-acquire
    paced to the wall clock in a subprocess (stdout, stderr piped) and returns it once its
    first records are on disk, with the monotonic time (s) at which they were seen. A process
    still running when the test ends is killed."""
    started: list[subprocess.Popen] = []

    def start(path: Path, run_dir: Path) -> tuple[subprocess.Popen, float]:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "elps.cli",
                "acquire",
                str(path),
                "--out",
                str(run_dir),
                "--realtime",
                "--quiet",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        started.append(proc)
        deadline = time.monotonic() + 60
        control = run_dir / "control.bin"
        while not control.exists() or control.stat().st_size < 8:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline
            time.sleep(0.02)
        return proc, time.monotonic()

    yield start
    for proc in started:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()


T = TypeVar("T")


class EncoderGate:
    """The video encoder (``cv2.VideoWriter`` as ``elps.video`` calls it) behind a gate: each
    frame it is handed waits until the test opens the gate, so that an encoder is slow by
    construction, not by the machine's speed. ``blocked`` is set once a frame waits."""

    def __init__(self) -> None:
        self.open = threading.Event()
        self.blocked = threading.Event()

    def run_while_shut(self, work: Callable[[], T], timeout_s: float = 30.0) -> T:
        """Once a frame waits at the gate: ``work()`` in a thread while the gate stays shut,
        then the gate opens. Fails if ``work`` did not return within ``timeout_s``
        (generous): it waited for the encoder."""
        assert self.blocked.wait(timeout_s), "no frame reached the encoder"
        result: list[T] = []
        thread = threading.Thread(target=lambda: result.append(work()))
        thread.start()
        thread.join(timeout_s)
        waited = thread.is_alive()
        self.open.set()
        thread.join()
        assert not waited, "it waited for the encoder"
        return result[0]

    def writer_class(self, real: type) -> type:
        """A stand-in for ``real`` (``cv2.VideoWriter``) whose ``write`` waits at the gate."""
        gate = self

        class GatedVideoWriter:
            def __init__(self, *args: object) -> None:
                self._writer = real(*args)

            def isOpened(self) -> bool:  # noqa: N802 (cv2's name)
                return self._writer.isOpened()

            def write(self, frame: object) -> None:
                gate.blocked.set()
                if not gate.open.wait(60):
                    raise TimeoutError("the test never opened the encoder's gate")
                self._writer.write(frame)

            def release(self) -> None:
                self._writer.release()

        return GatedVideoWriter


@pytest.fixture
def encoder_gate(monkeypatch) -> EncoderGate:
    """An :class:`EncoderGate` in front of every video writer opened during the test."""
    import cv2

    gate = EncoderGate()
    monkeypatch.setattr(cv2, "VideoWriter", gate.writer_class(cv2.VideoWriter))
    return gate
