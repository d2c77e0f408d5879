"""Where a page's data come from: a running acquisition's live feed, or a finished run.

:class:`LiveSource` waits for the run's ``live.json`` (``elps-acquire --monitor`` starts the
server before the run directory exists), subscribes to the feed (:class:`elps.live.
LiveSubscriber`) and turns its messages into page updates (:class:`elps.monitor.state.
LiveState`) on a thread of its own, so that the web server's event loop only sends text.
:class:`ReviewSource` reads a run directory once (``elps.open_run``, events, the processed
diameter when there is one) and reads the camera frame at a time on request.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pandas as pd

from elps import video
from elps.errors import InputError
from elps.live import LIVE_FILE, LiveSubscriber, read_live_file
from elps.metrics.contractions import find_contractions, summarize
from elps.monitor.state import TRACE_COLUMNS, LiveState, marks_of
from elps.monitor.tracking import track_image
from elps.rundir import read_metadata
from elps.runs import open_run

log = logging.getLogger(__name__)

WAIT_POLL_S = 0.2
"""How often a live source looks for the run's live.json before the run starts, s."""

RECEIVE_TIMEOUT_S = 0.05
"""Longest wait for the feed's next messages, s: also the longest an update is held back."""

REVIEW_POINTS = 4000
"""Most points per trace sent to a page in review mode."""


class Feed(Protocol):
    """What a live source reads: :class:`elps.live.LiveSubscriber`, or a test's fake."""

    def receive(self, timeout_s: float) -> list[dict]: ...
    def send(self, op: str, *, note: str = "", client: str = "") -> str: ...
    def close(self) -> None: ...


def run_is_live(run_dir: str | Path) -> bool:
    """Whether ``run_dir`` is being recorded now: its live.json names a process that is alive
    and its metadata has no final status yet."""
    run_dir = Path(run_dir)
    if not (run_dir / LIVE_FILE).exists():
        return False
    try:
        pid = int(read_live_file(run_dir)["pid"])
        status = read_metadata(run_dir).get("status")
    except (InputError, KeyError, TypeError, ValueError):
        return False
    if status not in (None, "running"):
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def clean_json(value: Any) -> Any:
    """``value`` with every non-finite float as None and numpy scalars as Python numbers (the
    page's JSON.parse knows no NaN)."""
    if isinstance(value, dict):
        return {str(k): clean_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [clean_json(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, np.ndarray):
        return clean_json(value.tolist())
    return value


class LiveSource:
    """The live feed of the run being recorded in ``run_dir`` (module docstring).

    ``on_update(message)`` is called on the source's thread with each update (a JSON-ready
    dict, :meth:`LiveState.ingest`) and with a new snapshot once the run has started.
    ``subscribe``: makes the feed from the run dir (:class:`elps.live.LiveSubscriber`; a
    test passes a fake).
    """

    mode = "live"

    def __init__(
        self,
        run_dir: str | Path,
        subscribe: Callable[[Path], Feed] = LiveSubscriber,
    ) -> None:
        self.run_dir = Path(run_dir)
        self._subscribe = subscribe
        self._feed: Feed | None = None
        self._state: LiveState | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.ended = False

    def start(self, on_update: Callable[[dict], None]) -> None:
        """Start the source's thread."""
        self._thread = threading.Thread(
            target=self._run, args=(on_update,), name="elps-monitor-feed", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread and close the feed."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _attach(self) -> bool:
        """Subscribe once live.json and metadata.json are there; False until then."""
        if not (self.run_dir / LIVE_FILE).exists():
            return False
        try:
            metadata = read_metadata(self.run_dir)
            self._feed = self._subscribe(self.run_dir)
        except InputError as exc:  # written a moment after live.json, or still being replaced
            log.debug("live source not attached yet: %s", exc)
            return False
        self._state = LiveState(metadata)
        log.info("attached to the live feed of %s", self.run_dir)
        return True

    def _run(self, on_update: Callable[[dict], None]) -> None:
        try:
            while not self._stop.is_set() and not self._attach():
                self._stop.wait(WAIT_POLL_S)
            if self._stop.is_set():
                return
            on_update(self.snapshot())
            while not self._stop.is_set():
                messages = self._feed.receive(RECEIVE_TIMEOUT_S)
                update = self._state.ingest(messages)
                if update is not None:
                    on_update(update)
                    if update.get("status"):
                        self.ended = True
        except Exception:  # the page says the feed stopped; the run is not affected
            log.exception("live feed of %s stopped", self.run_dir)
            on_update({"type": "update", "status": {"status": "monitor error", "reason": None}})
        finally:
            if self._feed is not None:
                self._feed.close()

    def snapshot(self) -> dict[str, Any]:
        """What a page gets when it connects (a waiting one before the run has started)."""
        if self._state is None:
            return {"type": "snapshot", "mode": "live", "name": self.run_dir.name, "waiting": True}
        return self._state.snapshot()

    def send(self, op: str, note: str, client: str) -> str:
        """Forward an operator action to the loop; its id. InputError if the run has not
        started or has ended."""
        if self._feed is None:
            raise InputError("the run has not started yet")
        if self.ended:
            raise InputError("the run has ended")
        return self._feed.send(op, note=note, client=client)


def _decimated(table: pd.DataFrame, points: int = REVIEW_POINTS) -> pd.DataFrame:
    step = max(1, math.ceil(len(table) / points))
    return table.iloc[::step]


def _column(values: Any) -> list:
    return clean_json(np.asarray(values, dtype=float).round(4).tolist())


class ReviewSource:
    """A run directory read for review (module docstring); InputError naming the run dir if
    it cannot be read."""

    mode = "review"

    def __init__(self, run_dir: str | Path) -> None:
        self.run_dir = Path(run_dir)
        ds = open_run(self.run_dir)
        self.metadata = json.loads(ds.attrs["metadata"])
        self.events = json.loads(ds.attrs["events"])
        camera = self.metadata.get("camera") or {}
        self.um_per_px = camera.get("um_per_px")
        self.axis = str(camera.get("vessel_axis") or "auto")
        table = pd.DataFrame({"t": ds["time"].to_numpy()})
        for c in TRACE_COLUMNS:
            table[c] = ds[c].to_numpy() if c in ds else np.nan
        self._traces = _decimated(table)
        self.frame_times_s = ds["frame_time"].to_numpy() if "frame_time" in ds.coords else None
        self.frame_video_index = (
            ds["frame_video_index"].to_numpy() if "frame_video_index" in ds else None
        )
        self.diameter, self.contractions = self._processed_diameter()
        self._snapshot = self._build_snapshot(ds)

    def _processed_diameter(self) -> tuple[dict[str, list] | None, dict[str, list]]:
        """The processed per-frame diameters (``elps-process``'s frames.csv), decimated,
        and the contractions on them; None and none without a processed run."""
        path = self.run_dir / "processed" / "frames.csv"
        empty: dict[str, list] = {"t_min": [], "d_min": []}
        if not path.exists():
            return None, empty
        try:
            frames = pd.read_csv(path)
            t, inner = frames["t_s"].to_numpy(float), frames["inner_diameter"].to_numpy(float)
            found = find_contractions(inner, t)
            figures = summarize(found, float(t[-1] - t[0])) if t.size > 1 else {}
            contractions = {
                "t_min": _column(found["t_min"]),
                "d_min": _column(found["ESD"]),
                "summary": {
                    "window_s": float(t[-1] - t[0]) if t.size > 1 else 0.0,
                    "n": int(len(found)),
                    "frequency_per_min": figures.get("frequency"),
                    "EDD_um": figures.get("EDD"),
                    "ESD_um": figures.get("ESD"),
                    "EF": figures.get("EF"),
                },
            }
        except (KeyError, ValueError, InputError) as exc:
            log.warning("%s: diameter not shown (%s)", path, exc)
            return None, empty
        shown = _decimated(frames)
        return {
            "t": _column(shown["t_s"]),
            "outer_um": _column(shown["outer_diameter"]),
            "inner_um": _column(shown["inner_diameter"]),
            "confidence": _column(shown.get("confidence", pd.Series(np.nan, shown.index))),
        }, contractions

    def _build_snapshot(self, ds: Any) -> dict[str, Any]:
        protocol = self.metadata.get("protocol") or {}
        t = ds["time"].to_numpy()
        return clean_json(
            {
                "type": "snapshot",
                "mode": "review",
                "name": str(protocol.get("name") or self.run_dir.name),
                "stages": [
                    {
                        "name": s.get("name"),
                        "start_s": s.get("start_s"),
                        "duration_s": s.get("duration_s"),
                    }
                    for s in self.metadata.get("stages") or []
                ],
                "stroke_limit_mm": (protocol.get("safety") or {}).get("stroke_limit_mm"),
                "history": {c: _column(self._traces[c]) for c in self._traces.columns},
                "diameter": self.diameter,
                "contractions": self.contractions,
                "events": self.events,
                "marks": marks_of(self.events),
                "status": {"status": self.metadata.get("status"), "reason": ds.attrs["reason"]},
                "duration_s": float(t[-1]) if t.size else 0.0,
                "frames": 0 if self.frame_times_s is None else int(self.frame_times_s.size),
            }
        )

    def snapshot(self) -> dict[str, Any]:
        """The whole run for the page (decimated traces, events, processed diameter)."""
        return self._snapshot

    def frame_at(self, t_s: float) -> dict[str, Any]:
        """The stored camera frame nearest to host time ``t_s`` with its tracked walls.
        InputError if the run has no video or the frame cannot be read."""
        if self.frame_times_s is None or self.frame_times_s.size == 0:
            raise InputError(f"{self.run_dir}: the run has no camera frames")
        k = int(np.clip(np.searchsorted(self.frame_times_s, t_s), 0, self.frame_times_s.size - 1))
        if k > 0 and abs(self.frame_times_s[k - 1] - t_s) < abs(self.frame_times_s[k] - t_s):
            k -= 1
        index = int(self.frame_video_index[k]) if self.frame_video_index is not None else k
        started = time.perf_counter()
        frames = video.load_frames(self.run_dir / "camera", index, index + 1)
        if frames.shape[0] == 0:
            raise InputError(f"{self.run_dir}: video frame {index} is not on disk")
        tracked = track_image(frames[0], 1.0, self.um_per_px, self.axis)
        log.debug("review frame %d in %.0f ms", index, 1e3 * (time.perf_counter() - started))
        return {"t": float(self.frame_times_s[k]), "index": index, **tracked.as_message()}

    def send(self, op: str, note: str, client: str) -> str:
        """Review mode has no run to steer."""
        raise InputError("a finished run cannot be steered (review mode)")
