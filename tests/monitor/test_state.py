"""What the page is sent of a running acquisition (elps.monitor.state.LiveState): bounded
whatever the run's length, the stage's time left as the loop lived it, warnings as they
arise, contractions detected on the diameter the monitor tracks itself, the operator's marks."""

from __future__ import annotations

import numpy as np
import pytest
from fakes import frame, live_metadata, tick

from elps.monitor.state import (
    DISPLAY_RATE_HZ,
    HISTORY_POINTS,
    MARK_LABEL_CHARS,
    RECENT_S,
    LiveState,
    marks_of,
)


def _ticks(t0: float, t1: float, rate_hz: float = 160.0, **values) -> list[dict]:
    return [tick(t, **values) for t in np.arange(t0, t1, 1.0 / rate_hz)]


def test_a_page_gets_the_control_stream_at_the_display_rate():
    state = LiveState(live_metadata(loop_rate_hz=160.0))
    update = state.ingest(_ticks(0.0, 2.0))
    assert len(update["ticks"]["t"]) <= 2 * DISPLAY_RATE_HZ + 1
    assert len(update["ticks"]["t"]) >= 2 * DISPLAY_RATE_HZ * 0.8
    assert update["latest_wall_unix_s"] == pytest.approx(1.0e9 + 2.0, abs=0.01)
    assert update["ticks"]["dP"][0] == 1.0


def test_memory_stays_bounded_over_a_run_longer_than_the_window():
    state = LiveState(live_metadata(loop_rate_hz=160.0))
    for t0 in range(0, 1200, 10):  # 20 min of ticks; the protocol said 30 s
        state.ingest(_ticks(float(t0), t0 + 10.0))
    snapshot = state.snapshot()
    t = snapshot["ticks"]["t"]
    assert t[-1] - t[0] <= RECENT_S
    assert len(t) <= RECENT_S * DISPLAY_RATE_HZ + 1
    assert len(snapshot["history"]["t"]) <= 2 * HISTORY_POINTS
    assert snapshot["history"]["t"][0] == 0.0  # the whole run, decimated


def test_stage_time_left_follows_the_loop_after_next_stage():
    """ "next stage" ends a stage early: the next one's clock starts when the loop enters it."""
    state = LiveState(live_metadata())
    state.ingest(_ticks(0.0, 3.0))
    assert state.snapshot()["stage"]["stage_left_s"] == pytest.approx(7.0, abs=0.05)
    state.ingest(_ticks(3.0, 5.0, stage=1))
    stage = state.snapshot()["stage"]
    assert stage["name"] == "ramp" and stage["index"] == 1 and stage["count"] == 2
    assert stage["stage_left_s"] == pytest.approx(18.0, abs=0.05)
    assert stage["run_left_s"] == pytest.approx(18.0, abs=0.05)


def test_stroke_left_is_the_safety_limit_minus_the_travel():
    state = LiveState(live_metadata())
    state.ingest([tick(1.0, x1=2.0, x2=-4.5)])
    assert state.snapshot()["stage"]["stroke_left_mm"] == [28.0, 25.5]


def test_interlocks_faults_camera_problems_and_refused_actions_are_warnings():
    state = LiveState(live_metadata())
    events = [
        {"type": "event", "t_host_s": 1.0, "tick": 160, "kind": "mark", "message": "drug"},
        {"type": "event", "t_host_s": 2.0, "tick": 320, "kind": "interlock", "message": "P1 high"},
        {"type": "event", "t_host_s": 2.5, "tick": 400, "kind": "camera", "message": "3 dropped"},
        {
            "type": "event",
            "t_host_s": 3.0,
            "tick": 480,
            "kind": "operator",
            "message": "next",
            "action": "next",
            "refused": "no next stage",
        },
    ]
    update = state.ingest(events)
    assert [e["kind"] for e in update["events"]] == ["mark", "interlock", "camera", "operator"]
    assert [w["kind"] for w in update["warnings"]] == ["interlock", "camera", "operator"]
    assert "no next stage" in update["warnings"][-1]["message"]


def test_a_camera_that_loses_the_vessel_raises_one_low_confidence_warning():
    state = LiveState(live_metadata())
    blank = frame(0.0)
    warnings = []
    for t in np.arange(0.0, 3.0, 0.1):
        message = {**blank, "t_host_s": float(t), "image": np.full_like(blank["image"], 128)}
        warnings += state.ingest([message])["warnings"]
    assert len(warnings) == 1
    assert "low tracking confidence" in warnings[0]["message"]


def test_contractions_are_detected_on_the_tracked_diameter_as_they_come():
    """A vessel that contracts every 6 s (10 per minute) from 500 to 380 µm, filmed at 10
    frames/s: the live figures come out of the monitor's own tracking."""
    state = LiveState(live_metadata())
    period_s, depth_um = 6.0, 120.0
    latest = None
    for k, t in enumerate(np.arange(0.0, 40.0, 0.1)):
        phase = (t % period_s) / period_s
        squeeze = np.sin(np.pi * phase / 0.3) if phase < 0.3 else 0.0
        update = state.ingest([frame(float(t), inner_um=500.0 - depth_um * squeeze, seed=k)])
        latest = update["contractions"] or latest
    summary = latest["summary"]
    assert len(latest["t_min"]) >= 5
    assert summary["frequency_per_min"] == pytest.approx(10.0, rel=0.25)
    assert summary["EDD_um"] == pytest.approx(500.0, rel=0.05)
    assert summary["ESD_um"] == pytest.approx(380.0, rel=0.05)
    assert summary["EF"] == pytest.approx(1 - (380 / 500) ** 2, abs=0.08)


def test_missed_deadlines_are_counted_into_one_warning_every_few_seconds():
    state = LiveState(live_metadata())
    late = [
        {"type": "event", "t_host_s": t, "tick": 0, "kind": "deadline", "message": "CMD_MISSED"}
        for t in np.arange(0.0, 12.0, 0.1)  # 10 late samples a second for 12 s
    ]
    warnings = state.ingest(late)["warnings"]
    assert [w["t_host_s"] for w in warnings] == pytest.approx([0.0, 5.0, 10.0], abs=0.11)
    assert warnings[1]["message"].startswith("50 missed deadline(s) since 0.0 s")


def test_a_syringe_nearing_the_stroke_limit_raises_one_warning():
    state = LiveState(live_metadata())
    travel = [tick(t, x1=20.0 + t) for t in np.arange(0.0, 8.0, 0.5)]  # 30 mm limit
    warnings = state.ingest(travel)["warnings"]
    assert len(warnings) == 1
    assert warnings[0]["message"].startswith("syringe 1 is 4.5 mm from the stroke limit")


def test_marks_are_sent_numbered_in_time_order_and_kept_for_a_late_page():
    """The page draws the operator's marks on its traces: each comes with its number (the
    report's marks table numbers them the same way), its time and its note, cut for a label;
    a page that connects later gets them all, even after a flood of other events."""
    state = LiveState(live_metadata())
    note = "papaverine 10 µM added to the bath, superfusate changed to calcium-free"
    mark = {"type": "event", "tick": 0, "kind": "mark", "client": "http 127.0.0.1:5"}
    first = state.ingest([{**mark, "t_host_s": 2.0, "message": "drug", "note": "drug"}])
    assert first["marks"] == [{"n": 1, "t": 2.0, "label": "drug"}]
    second = state.ingest([{**mark, "t_host_s": 5.5, "message": note, "note": note}])
    (label,) = [m["label"] for m in second["marks"]]
    assert second["marks"][0]["n"] == 2 and second["marks"][0]["t"] == 5.5
    assert note.startswith(label[:-1]) and label.endswith("…") and len(label) == MARK_LABEL_CHARS
    deadlines = [
        {"type": "event", "t_host_s": 6.0 + k / 160, "tick": k, "kind": "deadline", "message": ""}
        for k in range(3000)
    ]
    assert state.ingest(deadlines)["marks"] == []
    assert [m["n"] for m in state.snapshot()["marks"]] == [1, 2]


def test_marks_of_a_finished_run_are_in_time_order_with_the_reports_numbers():
    events = [
        {"t_host_s": 9.0, "kind": "mark", "message": "washout", "note": "washout"},
        {"t_host_s": 1.0, "kind": "operator", "message": "hold"},
        {"t_host_s": 3.0, "kind": "mark", "message": "imported mark"},  # no note: the message
        {"t_host_s": None, "kind": "mark", "message": "no time"},
    ]
    assert marks_of(events) == [
        {"n": 1, "t": 3.0, "label": "imported mark"},
        {"n": 2, "t": 9.0, "label": "washout"},
    ]
