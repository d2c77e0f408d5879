"""Helpers shared by the benchmark scripts."""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from elps.acquisition.protocol import sample_protocol_path


def protocol_variant(name: str, directory: Path | None = None, **changes) -> Path:
    """A copy of a shipped protocol with top-level sections updated (e.g. camera, controller).

    ``changes`` maps section names to dicts merged into that section, or to plain values.
    CSV tables next to the shipped protocol are copied along.
    """
    src = sample_protocol_path(name)
    data = yaml.safe_load(src.read_text())
    for key, value in changes.items():
        if isinstance(value, dict):
            data.setdefault(key, {}).update(value)
        else:
            data[key] = value
    directory = (
        Path(tempfile.mkdtemp(prefix=f"elps-bench-{name}-")) if directory is None else directory
    )
    for csv in src.parent.glob("*.csv"):
        (directory / csv.name).write_bytes(csv.read_bytes())
    path = directory / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def child(code: str) -> tuple[float, float, str]:
    """Run ``code`` in a fresh interpreter; (wall s, peak RSS MiB, its last stdout line)."""
    code += (
        "\nimport resource\nprint(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "
        "resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
    )
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"child failed:\n{proc.stderr[-3000:]}")
    lines = proc.stdout.strip().splitlines()
    rss = max(int(v) for v in lines[-1].split()) / 1024
    return wall, rss, lines[-2] if len(lines) > 1 else ""
