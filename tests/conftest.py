"""Shared test helpers: small protocols written to temporary files."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml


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
