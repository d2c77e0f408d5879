"""Helpers shared by the benchmark scripts."""

from __future__ import annotations

import tempfile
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
