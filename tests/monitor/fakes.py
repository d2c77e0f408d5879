"""Fakes for the monitor's tests: a run directory as a live run has it before its first tick,
and a fake feed that the tests fill with the messages a live feed delivers."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np

from elps.acquisition.config import CameraConfig
from elps.acquisition.sim.camera import render_frame

STAGES = [
    {"index": 0, "name": "baseline", "start_s": 0.0, "duration_s": 10.0},
    {"index": 1, "name": "ramp", "start_s": 10.0, "duration_s": 20.0},
]
CAMERA = {"um_per_px": 4.0, "vessel_axis": "horizontal", "width_px": 320, "height_px": 240}


def live_metadata(loop_rate_hz: float = 160.0) -> dict:
    """metadata.json of a running run (the fields the monitor reads)."""
    return {
        "status": "running",
        "loop_rate_hz": loop_rate_hz,
        "duration_s": 30.0,
        "stages": STAGES,
        "protocol": {"name": "fake", "safety": {"stroke_limit_mm": 30.0}},
        "camera": CAMERA,
    }


class FakeFeed:
    """Stands in for ``elps.live.LiveSubscriber``: ``receive`` hands out what the test
    ``put``; ``send`` records the commands."""

    def __init__(self) -> None:
        self._pending: list[dict] = []
        self._lock = threading.Lock()
        self.sent: list[dict] = []
        self.closed = False

    def put(self, *messages: dict) -> None:
        with self._lock:
            self._pending.extend(messages)

    def receive(self, timeout_s: float) -> list[dict]:
        with self._lock:
            out, self._pending = self._pending, []
        if not out:
            time.sleep(min(timeout_s, 0.01))
        return out

    def send(self, op: str, *, note: str = "", client: str = "") -> str:
        self.sent.append({"op": op, "note": note, "client": client})
        return f"id{len(self.sent)}"

    def close(self) -> None:
        self.closed = True


def tick(t_s: float, stage: int = 0, **values: float) -> dict:
    """A tick message as the feed delivers it."""
    row = {"type": "tick", "t_host_s": t_s, "tick": round(t_s * 160), "stage": stage}
    row.update(dP=1.0, dP_ref=1.0, Pavg=3.0, Pavg_ref=3.0, p1=3.5, p2=2.5, x1=2.0, x2=-4.0)
    row.update(valve=0.0, wall_unix_s=1.0e9 + t_s)
    row.update(values)
    return row


def frame(t_s: float, inner_um: float = 500.0, outer_um: float = 680.0, seed: int = 0) -> dict:
    """A frame message: a simulated 320 x 240 image downscaled by 0.5 as the feed sends it."""
    config = CameraConfig(width_px=320, height_px=240, um_per_px=4.0)
    image = render_frame(outer_um, inner_um, config=config, rng=np.random.default_rng(seed))
    small = image.reshape(120, 2, 160, 2).mean(axis=(1, 3)).astype(np.uint8)
    return {"type": "frame", "t_host_s": t_s, "index": int(t_s * 30), "scale": 0.5, "image": small}


def make_live_run_dir(tmp_path: Path) -> Path:
    """A run dir with metadata.json and live.json, as a live run has them at its start."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "metadata.json").write_text(json.dumps(live_metadata()))
    (run_dir / "live.json").write_text(json.dumps({"format": "elps-live", "version": 1}))
    return run_dir
