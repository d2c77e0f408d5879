"""What the page shows of a running acquisition, built from the messages of its live feed.

:class:`LiveState` takes the feed's messages (``elps.live.LiveSubscriber.receive``: ticks,
frames, events, status) and keeps, in bounded memory whatever the run's length:

- the last :data:`RECENT_S` of the control stream at a display rate of at most
  :data:`DISPLAY_RATE_HZ` (the loop runs at 160-300 Hz; a screen shows no more), and the
  whole run decimated to at most about :data:`HISTORY_POINTS` points;
- the latest camera frame with its walls (:mod:`elps.monitor.tracking`), and the diameter
  trace of the last :data:`DIAMETER_KEPT_S`, on which contractions are detected
  (:func:`elps.metrics.contractions.find_contractions`) every :data:`CONTRACTIONS_EVERY_S`;
- the events, the warnings, the stage and the run's status;
- the operator's marks (events of kind "mark"), numbered in time order as the report
  numbers them, for the page to draw on its traces (:func:`marks_of`).

Each call of :meth:`LiveState.ingest` returns the *update* (a JSON-ready dict) that brings a
page up to date with those messages; :meth:`LiveState.snapshot` is what a page gets when it
connects. The page keeps its own 60 s window; the server never keeps a copy per client.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np

from elps.errors import InputError
from elps.metrics.contractions import find_contractions, summarize
from elps.monitor.tracking import LOW_CONFIDENCE, track_image

log = logging.getLogger(__name__)

DISPLAY_RATE_HZ = 25.0
"""Most control rows per second sent to a page."""

RECENT_S = 60.0
"""The window of the live traces, s."""

HISTORY_POINTS = 3000
"""About the most points of the whole-run traces: the step between them doubles when there
would be more."""

DIAMETER_KEPT_S = 300.0
"""Diameter trace kept for contraction detection, s."""

CONTRACTIONS_EVERY_S = 1.0
"""How often contractions are detected on the live diameter trace, s of run time."""

CONTRACTION_WINDOW_S = 120.0
"""Frequency, EDD, ESD and EF are over the contractions of the last this many s."""

LOW_CONFIDENCE_S = 1.0
"""Tracking confidence below :data:`LOW_CONFIDENCE` for this long raises a warning, s."""

MAX_EVENTS = 2000
"""Events kept for a page that connects late (the run dir's events.jsonl keeps them all)."""

TRACE_COLUMNS = ("dP", "dP_ref", "Pavg", "Pavg_ref", "p1", "p2", "x1", "x2", "valve", "stage")
"""Control columns the page plots (``t_host_s`` is the time axis, ``t``)."""

MAX_MARKS = 1000
"""Marks kept for a page that connects late; kept apart from the events, which a flood of
missed deadlines could push them out of."""

MARK_LABEL_CHARS = 40
"""A mark's note as the traces label it, at most (the events table shows it whole)."""

WARNING_KINDS = ("interlock", "fault", "camera", "warning")
"""Event kinds the page lists as warnings as they arise."""

STROKE_WARNING_MM = 5.0
"""A syringe this close to the stroke limit (the interlock) raises a warning, mm: leaks or a
valve rule that does not bring the stage back make it travel there."""

DEADLINE_WARNING_EVERY_S = 5.0
"""Missed deadlines (events of kind "deadline", one per late sample on the link backend) are
counted into one warning at most this often, s of run time, not one line each."""


def _number(value: Any) -> float | None:
    """A finite float, or None (JSON has no NaN)."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _rows(rows: Iterable[Mapping[str, Any]]) -> dict[str, list[float | None]]:
    """Control rows as columns: ``t`` and :data:`TRACE_COLUMNS`."""
    rows = list(rows)
    out = {"t": [_number(r.get("t_host_s")) for r in rows]}
    for c in TRACE_COLUMNS:
        out[c] = [_number(r.get(c)) for r in rows]
    return out


def marks_of(events: Iterable[Mapping[str, Any]], first: int = 1) -> list[dict[str, Any]]:
    """The operator's marks among ``events`` (kind "mark" with a finite ``t_host_s``), in
    time order, numbered from ``first`` as the report's marks table numbers them: ``n``,
    ``t`` (host time, s) and ``label`` (the note, or an imported mark's message, cut to
    :data:`MARK_LABEL_CHARS`)."""
    found = [
        (t, str(e.get("note", e.get("message", ""))))
        for e in events
        if e.get("kind") == "mark" and (t := _number(e.get("t_host_s"))) is not None
    ]
    found.sort(key=lambda m: m[0])
    return [
        {"n": n, "t": t, "label": note if len(note) <= MARK_LABEL_CHARS
         else note[: MARK_LABEL_CHARS - 1] + "…"}
        for n, (t, note) in enumerate(found, first)
    ]  # fmt: skip


class LiveState:
    """The page's view of one running acquisition (module docstring).

    ``metadata``: the run's metadata.json (stages, protocol safety limits, camera
    calibration, loop rate, duration). ``clock``: wall-clock seconds (``time.time``), for
    the warnings' times. Thread-safe: the feed thread ingests while the server takes
    snapshots.
    """

    def __init__(self, metadata: Mapping[str, Any], clock: Callable[[], float] = time.time):
        self._lock = threading.Lock()
        self._clock = clock
        self.stages = [
            {"name": str(s["name"]), "duration_s": float(s["duration_s"])}
            for s in metadata.get("stages") or []
        ]
        protocol = metadata.get("protocol") or {}
        self.stroke_limit_mm = _number((protocol.get("safety") or {}).get("stroke_limit_mm"))
        camera = metadata.get("camera") or {}
        self.um_per_px = _number(camera.get("um_per_px"))
        self.axis = str(camera.get("vessel_axis") or "auto")
        rate = _number(metadata.get("loop_rate_hz")) or DISPLAY_RATE_HZ
        self._every = max(1, math.ceil(rate / DISPLAY_RATE_HZ))
        duration = _number(metadata.get("duration_s")) or 600.0
        self._history_step_s = max(1.0 / DISPLAY_RATE_HZ, duration / HISTORY_POINTS)
        self._recent: deque[dict[str, Any]] = deque()
        self._history: list[dict[str, Any]] = []
        self._next_history_t = -math.inf
        self._seen_ticks = 0
        self._diameter: deque[tuple[float, float, float, float]] = deque()
        self._frame: dict[str, Any] | None = None
        self._events: deque[dict[str, Any]] = deque(maxlen=MAX_EVENTS)
        self._warnings: deque[dict[str, Any]] = deque(maxlen=MAX_EVENTS)
        self._marks: deque[dict[str, Any]] = deque(maxlen=MAX_MARKS)
        self._marks_seen = 0
        self._contractions: dict[str, Any] = {"t_min": [], "d_min": [], "summary": {}}
        self._next_contractions_t = -math.inf
        self._low_since: float | None = None
        self._low_warned = False
        self._deadlines_missed = 0
        self._stroke_warned = [False, False]
        self._deadlines_warned_t = -math.inf
        self._stage: dict[str, Any] = {}
        self._stage_index: int | None = None
        self._stage_entered_t = 0.0
        self._status: dict[str, Any] = {"status": "running", "reason": None}
        self._last_row: dict[str, Any] = {}
        self.name = str(protocol.get("name") or metadata.get("protocol_file") or "run")

    # --- ingesting ----------------------------------------------------------------------

    def ingest(self, messages: Iterable[Mapping[str, Any]]) -> dict[str, Any] | None:
        """Take the feed's messages; return the update for the pages (None if nothing
        changed)."""
        ticks: list[dict[str, Any]] = []
        history: list[dict[str, Any]] = []
        diameter: list[tuple[float, float, float, float]] = []
        events: list[dict[str, Any]] = []
        warnings: list[dict[str, Any]] = []
        marks: list[dict[str, Any]] = []
        frame = None
        status = None
        latest_wall_s = None
        with self._lock:
            for message in messages:
                kind = message.get("type")
                if kind == "tick":
                    latest_wall_s = _number(message.get("wall_unix_s")) or latest_wall_s
                    self._tick(message, ticks, history, warnings)
                elif kind == "frame":
                    frame = self._frame_message(message, diameter, warnings) or frame
                elif kind == "event":
                    self._event(message, events, warnings, marks)
                elif kind == "status":
                    self._status = {
                        "status": str(message.get("status")),
                        "reason": message.get("reason"),
                    }
                    status = self._status
            contractions = self._detect_contractions()
            if not (ticks or history or frame or events or warnings or status or contractions):
                return None
            return {
                "type": "update",
                "ticks": _rows(ticks),
                "history": _rows(history),
                "diameter": _diameter_columns(diameter),
                "frame": frame,
                "events": events,
                "warnings": warnings,
                "marks": marks,
                "contractions": contractions,
                "stage": self._stage,
                "status": status,
                "latest_wall_unix_s": latest_wall_s,
            }

    def _tick(self, row: Mapping[str, Any], ticks: list, history: list, warnings: list) -> None:
        t = _number(row.get("t_host_s"))
        if t is None:
            return
        row = dict(row)
        self._last_row = row
        self._update_stage(row, t, warnings)
        if self._seen_ticks % self._every == 0:
            ticks.append(row)
            self._recent.append(row)
            while self._recent and self._recent[0]["t_host_s"] < t - RECENT_S:
                self._recent.popleft()
        self._seen_ticks += 1
        if t >= self._next_history_t:
            history.append(row)
            self._history.append(row)
            self._next_history_t = t + self._history_step_s
            if len(self._history) > 2 * HISTORY_POINTS:  # a run longer than its protocol said
                self._history = self._history[::2]
                self._history_step_s *= 2

    def _update_stage(self, row: Mapping[str, Any], t: float, warnings: list) -> None:
        """The stage and the time left: a stage's clock starts when the loop enters it (not
        at its planned start, which "next stage" moves earlier)."""
        index = _number(row.get("stage"))
        if index is None:
            return
        index = int(index)
        if index != self._stage_index:
            self._stage_index, self._stage_entered_t = index, t
        planned = self.stages[index] if 0 <= index < len(self.stages) else None
        stage_left = (
            max(0.0, planned["duration_s"] - (t - self._stage_entered_t)) if planned else None
        )
        later = sum(s["duration_s"] for s in self.stages[index + 1 :])
        x = [_number(row.get(c)) for c in ("x1", "x2")]
        left = [self.stroke_limit_mm - abs(v) if v is not None and self.stroke_limit_mm else None
                for v in x]  # fmt: skip
        for side, mm in enumerate(left):
            if mm is None:
                continue
            if mm < STROKE_WARNING_MM and not self._stroke_warned[side]:
                self._warn(
                    t,
                    "stroke",
                    f"syringe {side + 1} is {mm:.1f} mm from the stroke limit: the run stops at "
                    "the interlock there (leak travel?)",
                    warnings,
                )
            self._stroke_warned[side] = mm < STROKE_WARNING_MM + 1.0 and (
                self._stroke_warned[side] or mm < STROKE_WARNING_MM
            )
        self._stage = {
            "t": t,
            "index": index,
            "count": len(self.stages),
            "name": planned["name"] if planned else f"stage {index}",
            "stage_left_s": stage_left,
            "run_left_s": stage_left + later if stage_left is not None else None,
            "stroke_left_mm": left,
            "stroke_limit_mm": self.stroke_limit_mm,
            "valve": _number(row.get("valve")),
        }

    def _frame_message(
        self, message: Mapping[str, Any], diameter: list, warnings: list
    ) -> dict[str, Any] | None:
        image = message.get("image")
        t = _number(message.get("t_host_s"))
        scale = _number(message.get("scale")) or 1.0
        if not isinstance(image, np.ndarray) or t is None:
            return None
        try:
            tracked = track_image(image, scale, self.um_per_px, self.axis)
        except InputError as exc:
            log.warning("live frame not shown: %s", exc)
            return None
        self._frame = {"t": t, "index": message.get("index"), **tracked.as_message()}
        point = (t, tracked.outer_diameter_um, tracked.inner_diameter_um, tracked.confidence)
        diameter.append(point)
        self._diameter.append(point)
        while self._diameter and self._diameter[0][0] < t - DIAMETER_KEPT_S:
            self._diameter.popleft()
        self._check_confidence(t, tracked.confidence, warnings)
        return self._frame

    def _check_confidence(self, t: float, confidence: float, warnings: list) -> None:
        if confidence >= LOW_CONFIDENCE:
            self._low_since, self._low_warned = None, False
            return
        if self._low_since is None:
            self._low_since = t
        if not self._low_warned and t - self._low_since >= LOW_CONFIDENCE_S:
            self._low_warned = True
            self._warn(
                t,
                "tracking",
                f"low tracking confidence ({confidence:.2f} < {LOW_CONFIDENCE}) for "
                f"{t - self._low_since:.1f} s: check focus, the field of view, bubbles",
                warnings,
            )

    def _warn(self, t: float | None, kind: str, message: str, warnings: list) -> None:
        record = {"t_host_s": t, "kind": kind, "message": message, "wall_unix_s": self._clock()}
        warnings.append(record)
        self._warnings.append(record)

    def _event(self, message: Mapping[str, Any], events: list, warnings: list, marks: list) -> None:
        record = {k: v for k, v in message.items() if k != "type"}
        events.append(record)
        self._events.append(record)
        kind = str(record.get("kind"))
        if kind == "mark":  # the loop writes events in time order: numbered as they come
            for mark in marks_of([record], self._marks_seen + 1):
                self._marks_seen += 1
                marks.append(mark)
                self._marks.append(mark)
        elif kind == "deadline":
            self._deadline(record, warnings)
        elif kind in WARNING_KINDS or (kind == "operator" and record.get("refused")):
            text = str(record.get("message", ""))
            if kind == "operator":
                text = f"action {record.get('action')} refused: {record.get('refused')}"
            self._warn(_number(record.get("t_host_s")), kind, text, warnings)

    def _deadline(self, record: Mapping[str, Any], warnings: list) -> None:
        self._deadlines_missed += 1
        t = _number(record.get("t_host_s"))
        if t is None or t - self._deadlines_warned_t < DEADLINE_WARNING_EVERY_S:
            return
        since = (
            f"since {self._deadlines_warned_t:.1f} s"
            if math.isfinite(self._deadlines_warned_t)
            else "so far"
        )
        self._warn(
            t,
            "deadline",
            f"{self._deadlines_missed} missed deadline(s) {since} (latest: "
            f"{record.get('message', '')})",
            warnings,
        )
        self._deadlines_missed, self._deadlines_warned_t = 0, t

    def _detect_contractions(self) -> dict[str, Any] | None:
        """Contractions on the live inner-diameter trace, at most every
        :data:`CONTRACTIONS_EVERY_S` of run time (None when not due or too short)."""
        if len(self._diameter) < 10:
            return None
        t_now = self._diameter[-1][0]
        if t_now < self._next_contractions_t:
            return None
        self._next_contractions_t = t_now + CONTRACTIONS_EVERY_S
        trace = np.array(self._diameter, dtype=float)
        t, inner = trace[:, 0], trace[:, 2]
        order = np.flatnonzero(np.diff(t) > 0) + 1  # strictly increasing times
        keep = np.concatenate([[0], order])
        t, inner = t[keep], inner[keep]
        if np.count_nonzero(np.isfinite(inner)) < 10 or t[-1] - t[0] < 2.0:
            return None
        try:
            found = find_contractions(inner, t)
        except InputError as exc:  # a trace the detector cannot read yet (too few samples)
            log.debug("live contractions: %s", exc)
            return None
        window_s = min(CONTRACTION_WINDOW_S, t[-1] - t[0])
        recent = found[found["t_min"] >= t[-1] - window_s]
        figures = summarize(recent, window_s)
        self._contractions = {
            "t_min": [_number(v) for v in found["t_min"]],
            "d_min": [_number(v) for v in found["ESD"]],
            "summary": {
                "window_s": round(window_s, 1),
                "n": int(len(recent)),
                "frequency_per_min": _number(figures["frequency"]),
                "EDD_um": _number(figures["EDD"]),
                "ESD_um": _number(figures["ESD"]),
                "EF": _number(figures["EF"]),
            },
        }
        return self._contractions

    # --- what a page gets when it connects ----------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """Everything a page needs to start: the recent window, the whole-run history, the
        last frame, the diameter trace, events, warnings, contractions, stage, status."""
        with self._lock:
            return {
                "type": "snapshot",
                "mode": "live",
                "name": self.name,
                "stages": self.stages,
                "stroke_limit_mm": self.stroke_limit_mm,
                "ticks": _rows(self._recent),
                "history": _rows(self._history),
                "diameter": _diameter_columns(self._diameter),
                "frame": self._frame,
                "events": list(self._events),
                "warnings": list(self._warnings),
                "marks": list(self._marks),
                "contractions": self._contractions,
                "stage": self._stage,
                "status": self._status,
                "latest_wall_unix_s": _number(self._last_row.get("wall_unix_s")),
            }


def _diameter_columns(points: Iterable[tuple[float, float, float, float]]) -> dict[str, list]:
    points = list(points)
    return {
        "t": [p[0] for p in points],
        "outer_um": [_number(p[1]) for p in points],
        "inner_um": [_number(p[2]) for p in points],
        "confidence": [_number(p[3]) for p in points],
    }
