"""``elps-import``: a recording from another rig through one command into a run directory,
and with ``elps-process`` into a report; bad input is one line naming what is wrong, exit 2,
and nothing written."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tifffile

from elps.cli import import_main, main, process_main

UM_PER_PX_ARTERY = 1 / 0.93
"""The shared artery's calibration: 0.93 px per µm (../shared/data/README.md)."""


def shared_data() -> Path:
    env = os.environ.get("ELPS_SHARED_DATA")
    return Path(env) if env else Path(__file__).parents[2] / ".." / "shared" / "data"


def _stack(path: Path, n: int = 6) -> Path:
    rng = np.random.default_rng(0)
    tifffile.imwrite(path, rng.integers(0, 255, (n, 40, 50), dtype=np.uint8))
    return path


def test_the_shared_artery_folder_goes_through_import_and_process_into_a_report(tmp_path, capsys):
    folder = shared_data() / "vasotracker_artery"
    if not folder.is_dir():
        pytest.skip(f"{folder}: shared data absent")
    run_dir = tmp_path / "artery"
    args = [str(folder), "--um-per-px", f"{UM_PER_PX_ARTERY}", "--fps", "2", "--out", str(run_dir)]
    assert import_main([*args, "--quiet"]) == 0
    assert capsys.readouterr().out.strip() == str(run_dir)
    assert process_main([str(run_dir), "--quiet", "--scheduler", "serial"]) == 0
    assert (run_dir / "processed" / "report.html").is_file()
    assert (run_dir / "processed" / "report.pdf").is_file()

    frames = pd.read_csv(run_dir / "processed" / "frames.csv")
    peer = pd.read_csv(folder / "vasotracker2_output_every5th.csv")
    assert len(frames) == len(peer) == 120
    outer_px = frames["outer_diameter"].to_numpy() / UM_PER_PX_ARTERY
    inner_px = frames["inner_diameter"].to_numpy() / UM_PER_PX_ARTERY
    assert np.isfinite(outer_px).all() and np.isfinite(inner_px).all()
    assert np.corrcoef(outer_px, peer["avg_outer_diam_px"])[0, 1] > 0.99
    assert np.median(inner_px / peer["avg_inner_diam_px"]) == pytest.approx(1, abs=0.03)
    assert outer_px.min() / outer_px[0] == pytest.approx(0.64, abs=0.02)
    report = (run_dir / "processed" / "report.html").read_text()
    assert "Contraction metrics" in report and "no flow or shear stress" in report


def test_python_m_elps_cli_import_is_the_same_command(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(
        [
            "import",
            str(_stack(tmp_path / "s.tif")),
            "--um-per-px",
            "2",
            "--fps",
            "5",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0 and (out / "metadata.json").is_file()


def _not_a_video(tmp_path: Path) -> Path:
    (tmp_path / "notes.mp4").write_text("hello")
    return tmp_path / "notes.mp4"


def _empty_stack(tmp_path: Path) -> Path:
    (tmp_path / "empty.tif").write_bytes(b"II*\x00\x00\x00\x00\x00")  # a header, no page
    return tmp_path / "empty.tif"


def _size_changes(tmp_path: Path) -> Path:
    folder = tmp_path / "pages"
    folder.mkdir()
    tifffile.imwrite(folder / "f1.tif", np.zeros((40, 50), np.uint8))
    tifffile.imwrite(folder / "f2.tif", np.zeros((40, 52), np.uint8))
    return folder


FPS = ("--fps", "5")
CASES = {
    # name: (make the source, more arguments, what the one line names); SOURCE stands for
    # the source, TMP for the test's (existing) folder
    "not a video": (_not_a_video, ("--um-per-px", "1", *FPS), ("SOURCE", "cannot be opened")),
    "empty stack": (_empty_stack, ("--um-per-px", "1", *FPS), ("SOURCE", "no page")),
    "frame size changes": (_size_changes, ("--um-per-px", "1", *FPS), ("f2.tif", "same size")),
    "no --um-per-px": (_stack, FPS, ("--um-per-px", "SOURCE")),
    "--um-per-px 0": (_stack, ("--um-per-px", "0", *FPS), ("--um-per-px", "> 0")),
    "--um-per-px -1": (_stack, ("--um-per-px", "-1", *FPS), ("--um-per-px", "> 0")),
    "--um-per-px nan": (_stack, ("--um-per-px", "nan", *FPS), ("--um-per-px", "> 0")),
    "no --fps, no times": (_stack, ("--um-per-px", "1"), ("--fps", "SOURCE")),
    "an existing --out": (_stack, ("--um-per-px", "1", *FPS, "--out", "TMP"), ("already exists",)),
}
LOGS = {
    "unknown columns": (
        {"t_s": [0, 1], "left_pressure": [1, 2]},
        "unknown column(s) left_pressure",
    ),
    "no overlap in time": ({"t_s": [50, 51], "Pavg": [1, 2]}, "do not overlap"),
}


def _refused(argv: list[str], tmp_path: Path, capsys, named: tuple[str, ...]) -> None:
    """elps-import on ``argv``: exit 2, one line naming each of ``named``, nothing new in
    ``tmp_path`` (no run directory, no staging folder)."""
    before = sorted(tmp_path.iterdir())
    try:
        code = import_main([*argv, "--quiet"])
    except SystemExit as exit_:  # argparse's refusals
        code = exit_.code
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and err.startswith("elps-import: ")
    for name in named:
        assert name in err
    assert sorted(tmp_path.iterdir()) == before


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line_naming_it_and_nothing_is_written(tmp_path, capsys, case):
    make, more, named = CASES[case]
    source = str(make(tmp_path / "s.tif") if make is _stack else make(tmp_path))
    more = tuple(str(tmp_path) if a == "TMP" else a for a in more)
    argv = [source, *more] if "--out" in more else [source, *more, "--out", str(tmp_path / "r")]
    _refused(argv, tmp_path, capsys, tuple(source if n == "SOURCE" else n for n in named))


@pytest.mark.parametrize("case", list(LOGS))
def test_a_bad_pressure_log_is_named_and_nothing_is_written(tmp_path, capsys, case):
    table, message = LOGS[case]
    source, log = _stack(tmp_path / "s.tif"), tmp_path / "p.csv"
    pd.DataFrame(table).to_csv(log, index=False)
    argv = [str(source), "--um-per-px", "1", *FPS, "--pressure", str(log)]
    _refused([*argv, "--out", str(tmp_path / "r")], tmp_path, capsys, (str(log), message))
