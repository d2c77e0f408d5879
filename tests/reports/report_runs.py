"""Short simulated runs for the report tests (no camera: fast)."""

from __future__ import annotations

from pathlib import Path

import yaml
from conftest import small_protocol

STAGES = (
    {"name": "no_flow", "duration_s": 3, "dP": 0, "Pavg": 3},
    {"name": "flow", "duration_s": 4, "dP": 1, "Pavg": 3},
)


def acquire_run(directory: Path, seed: int = 1, stages: tuple[dict, ...] = STAGES) -> Path:
    """Acquire a short camera-less simulated run into ``directory/run``; its path."""
    from elps.acquisition.session import acquire

    directory.mkdir(parents=True, exist_ok=True)
    data = small_protocol(*stages)
    data["seed"] = seed
    (directory / "p.yaml").write_text(yaml.safe_dump(data))
    return acquire(directory / "p.yaml", directory / "run", progress=False).run_dir
