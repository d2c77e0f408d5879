"""Shared test helpers: small protocols written to temporary files, and real-time
acquisitions started in a subprocess."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import time
from pathlib import Path
from types import ModuleType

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
