"""Camera gaps from the frames table: between frames, before the first, after the last (the
camera lost), the threshold, the missing frames, and the notes and warning they give."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest
import yaml

from elps.processing.gaps import (
    LISTED_GAPS,
    CameraGap,
    camera_gaps,
    gap_notes,
    gap_warning,
    run_camera_gaps,
)
from elps.processing.reader import RunData

FPS = 30.0


def frames_at(*spans: tuple[float, float]) -> np.ndarray:
    """Frame arrival times at FPS over each (start, end) span, s."""
    return np.concatenate([np.arange(a, b, 1 / FPS) for a, b in spans])


def test_a_stall_between_frames_is_one_gap_from_the_last_frame_to_the_next():
    t = frames_at((0.0, 3.0), (5.5, 10.0))
    (gap,) = camera_gaps(t, 0.0, 10.0, FPS)
    assert gap.start_s == pytest.approx(t[t < 3.0][-1]) and gap.end_s == pytest.approx(5.5)
    assert not gap.lost
    # frames due strictly inside: (5.5 - 2.9667) * 30 = 76 periods, 75 frames
    assert gap.missing_frames == round(gap.duration_s * FPS) - 1 == 75


def test_gaps_late_in_a_run_count_the_frames_between_two_frames_too():
    t = frames_at((0.0, 1.0), (2.5, 8.0), (9.5, 10.0))
    early, late = camera_gaps(t, 0.0, 10.0, FPS)
    assert (early.end_s, late.end_s) == (pytest.approx(2.5), pytest.approx(9.5))
    assert not late.lost and late.missing_frames == round(late.duration_s * FPS) - 1


def test_a_camera_lost_before_the_end_is_a_gap_to_the_last_tick():
    t = frames_at((0.0, 4.0))
    (gap,) = camera_gaps(t, 0.0, 10.0, FPS)
    assert gap.lost and gap.end_s == 10.0 and gap.start_s == pytest.approx(t[-1])
    assert gap.missing_frames == round((10.0 - t[-1]) * FPS)


def test_a_late_first_frame_opens_the_run_with_a_gap_and_no_frames_is_one_lost_gap():
    (gap,) = camera_gaps(frames_at((2.0, 10.0)), 0.0, 10.0, FPS)
    assert (gap.start_s, gap.end_s, gap.lost) == (0.0, 2.0, False)
    assert gap.missing_frames == 60
    assert camera_gaps([], 1.0, 9.0, FPS) == (CameraGap(1.0, 9.0, 240, True),)


def test_the_edges_a_gap_of_exactly_the_threshold_one_frame_after_it_a_slow_camera():
    assert len(camera_gaps([0.0, 1.0, 1.5], 0.0, 1.5, FPS)) == 1  # 1 s: a gap (>= min_gap_s)
    # a gap before the very last frame is still between two frames
    t = np.concatenate([frames_at((0.0, 5.0)), [7.0]])
    (gap,) = camera_gaps(t, 0.0, 7.0, FPS)
    assert gap.end_s == 7.0 and not gap.lost
    assert gap.missing_frames == round(gap.duration_s * FPS) - 1
    # at 0.5 frame/s a 1.2 s gap between two frames holds no due frame
    assert camera_gaps([0.0, 1.2], 0.0, 1.2, 0.5) == (CameraGap(0.0, 1.2, 0, False),)


def test_dropped_frames_below_the_threshold_are_not_gaps():
    t = frames_at((0.0, 10.0))
    t = np.delete(t, np.arange(100, 125))  # 25 frames, 0.87 s: dropped, not a stall
    assert camera_gaps(t, 0.0, t[-1], FPS) == ()
    assert len(camera_gaps(t, 0.0, t[-1], FPS, min_gap_s=0.5)) == 1


def test_unsorted_nonfinite_and_out_of_run_frames_are_ignored():
    t = frames_at((0.0, 2.0), (4.0, 6.0))
    noisy = np.concatenate([t[::-1], [np.nan, -5.0, 50.0]])
    assert camera_gaps(noisy, 0.0, 6.0, FPS) == camera_gaps(t, 0.0, 6.0, FPS)
    for fps in (0.0, -FPS, np.inf, np.nan):
        with pytest.raises(ValueError, match="fps"):
            camera_gaps(t, 0.0, 6.0, fps)


def _run(frames: pd.DataFrame | None, fps: float | None, t_ticks: np.ndarray) -> RunData:
    return RunData(
        run_dir=None,
        metadata={"camera": {"fps": fps}} if fps else {},
        status="completed",
        control=pd.DataFrame({"t_host_s": t_ticks}),
        truth=None,
        frames=frames,
        frame_truth=None,
        events=[],
        units={},
        camera_dir=None,
        n_video_frames=0,
    )


def test_run_gaps_span_the_control_stream_and_use_the_metadata_rate():
    t_ticks = np.arange(0.0, 10.0, 1 / 160)
    frames = pd.DataFrame({"t_host_s": frames_at((0.0, 3.0), (5.0, 8.0))})
    with_rate = run_camera_gaps(_run(frames, FPS, t_ticks))
    assert [(round(g.start_s, 2), round(g.end_s, 2), g.lost) for g in with_rate] == [
        (2.97, 5.0, False),
        (7.97, round(t_ticks[-1], 2), True),
    ]
    assert with_rate[-1].end_s == t_ticks[-1]  # to the last tick exactly
    # without a rate in the metadata: the frames' own median period, the same gaps
    assert run_camera_gaps(_run(frames, None, t_ticks)) == with_rate
    assert run_camera_gaps(_run(None, FPS, t_ticks)) == ()
    late = run_camera_gaps(_run(pd.DataFrame({"t_host_s": frames_at((2.0, 10.0))}), FPS, t_ticks))
    assert late[0].start_s == t_ticks[0] == 0.0 and late[0].end_s == pytest.approx(2.0)
    # two frames 0.5 s apart and no rate: 2 frames/s
    two = run_camera_gaps(_run(pd.DataFrame({"t_host_s": [4.0, 4.5]}), None, t_ticks))
    assert two[-1].missing_frames == round((t_ticks[-1] - 4.5) * 2)
    # no rate and no period to take it from (one frame, or frames all stamped alike): 1/s
    for stamps in ([4.0], [4.0, 4.0, 4.0]):
        (gap, lost) = run_camera_gaps(_run(pd.DataFrame({"t_host_s": stamps}), None, t_ticks))
        assert (gap.end_s, gap.missing_frames) == (4.0, 4)
        assert lost.lost and lost.missing_frames == round(t_ticks[-1] - 4.0)


def test_notes_list_each_gap_and_the_warning_sums_them():
    gaps = camera_gaps(frames_at((0.0, 3.0), (5.0, 8.0)), 0.0, 10.0, FPS)
    notes = gap_notes(gaps)
    assert notes == [
        "camera gap: no frame from 2.97 s to 5.00 s, 2.03 s, ~60 frames",
        "camera gap: no frame from 7.97 s to the end of the run (camera lost), 2.03 s, ~61 frames",
    ]
    warning = gap_warning(gaps)
    assert warning.startswith("2 camera gap(s) without frames (4.07 s in all; the camera was lost")
    assert "no diameter or shear stress there" in warning
    assert gap_warning(()) is None
    assert "was lost" in gap_warning(gaps[1:])  # one gap, the camera lost
    assert "was lost" not in gap_warning((gaps[0], gaps[0], *gaps[:1]))
    many = [CameraGap(float(i), i + 0.5, 14, False) for i in range(LISTED_GAPS + 3)]
    assert len(gap_notes(many)) == LISTED_GAPS + 1 and gap_notes(many)[-1] == "camera gaps: 3 more"
    assert len(gap_notes(many[:LISTED_GAPS])) == LISTED_GAPS  # all listed: no 'more' note
    assert CameraGap(**gaps[0].as_dict()) == gaps[0]
    with pytest.raises(dataclasses.FrozenInstanceError):
        gaps[0].end_s = 0.0


def test_processing_lists_a_gap_cut_from_a_real_run_and_the_report_warns_of_it(tmp_path):
    """A sim run with a camera, its frames from 3 s to 5 s removed from camera/frames (as a
    stalled camera leaves it): processing notes the gap, keeps it in its results, and the
    report's quality warnings name it."""
    from elps.acquisition.hardware.capture import FRAME_COLUMNS
    from elps.acquisition.session import acquire
    from elps.processing.pipeline import process_run
    from elps.reports.content import quality_warnings
    from elps.rundir import TableWriter, read_events, read_metadata, read_table

    data = {
        "name": "gap",
        "seed": 2,
        "camera": {"enabled": True, "width_px": 160, "height_px": 120, "um_per_px": 8.0},
        "stages": [{"name": "flow", "duration_s": 8, "dP": 1, "Pavg": 3}],
    }
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(data))
    run_dir = acquire(tmp_path / "p.yaml", tmp_path / "run", progress=False).run_dir
    frames, _ = read_table(run_dir / "camera" / "frames")
    kept = frames[(frames.t_host_s < 3.0) | (frames.t_host_s > 5.0)]
    (run_dir / "camera" / "frames.bin").unlink()
    table = TableWriter(run_dir / "camera" / "frames", FRAME_COLUMNS, "camera frame times")
    for row in kept.itertuples(index=False):
        table.append(tuple(row))
    table.close()

    result = process_run(run_dir, window_s=2.0, diameter="truth", progress=False)
    (gap,) = [CameraGap(**g) for g in result.attrs["camera_gaps"]]
    before, after = kept.t_host_s[kept.t_host_s < 3.0].max(), kept.t_host_s[kept.t_host_s > 5].min()
    assert (gap.start_s, gap.end_s, gap.lost) == (
        pytest.approx(before),
        pytest.approx(after),
        False,
    )
    assert gap.missing_frames == len(frames) - len(kept) == pytest.approx(60, abs=2)
    assert [n for n in result.attrs["notes"] if n.startswith("camera gap")] == gap_notes((gap,))
    warnings = quality_warnings(
        result, read_metadata(run_dir), read_events(run_dir / "events.jsonl"), pd.DataFrame()
    )
    assert gap_warning((gap,)) in warnings
