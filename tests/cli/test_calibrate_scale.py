"""``elps-calibrate-scale``: one line with the result, the calibration file written all or
nothing and never over an old one without --force; bad input is one line and exit code 2."""

from __future__ import annotations

import subprocess

import cv2
import numpy as np
import pytest
from command_runs import run_main
from conftest import small_protocol
from micrometer_images import ruling_image

from elps.acquisition.session import acquire
from elps.cli import calibrate_scale_main
from elps.rundir import read_metadata
from elps.scale import load_scale


@pytest.fixture
def micrometer(tmp_path):
    """A micrometer image, 10 µm lines 12.5 px apart (0.8 µm/px)."""
    path = tmp_path / "micrometer.png"
    cv2.imwrite(str(path), ruling_image(12.5, 28.0, seed=6).astype(np.uint8))
    return path


def test_the_result_is_one_line_and_the_file_holds_it(micrometer, tmp_path, capsys):
    out = tmp_path / "scale.json"
    ran = run_main(
        calibrate_scale_main, [str(micrometer), "--spacing-um", "10", "--out", str(out)], capsys
    )
    assert ran.code == 0
    printed = ran.out
    assert printed.count("\n") == 1 and "um/px" in printed and str(out) in printed
    scale = load_scale(out)
    assert scale.um_per_px == pytest.approx(0.8, rel=1e-3)
    assert scale.ci95_um_per_px[0] < scale.um_per_px < scale.ci95_um_per_px[1]
    assert f"{scale.um_per_px:.6g} um/px" in printed
    assert scale.spacing_um == 10 and scale.image == str(micrometer.resolve())


def test_an_existing_file_is_kept_without_force(micrometer, tmp_path, capsys):
    out = tmp_path / "scale.json"
    out.write_text("old")
    argv = [str(micrometer), "--spacing-um", "10", "--out", str(out)]
    ran = run_main(calibrate_scale_main, argv, capsys)
    assert ran.code == 2 and "already exists; give --force" in ran.err
    assert out.read_text() == "old"
    assert run_main(calibrate_scale_main, [*argv, "--force"], capsys).code == 0
    assert load_scale(out).spacing_um == 10


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["missing.png", "--spacing-um", "10"], "argument IMAGE: expected an image"),
        (["{image}", "--spacing-um", "0"], "argument --spacing-um: expected the ruling"),
        (["{image}", "--spacing-um", "-3"], "argument --spacing-um: expected the ruling"),
        (["{image}"], "the following arguments are required: --spacing-um"),
        (["{text}", "--spacing-um", "10"], "notes.png: not an image"),
        (["{blank}", "--spacing-um", "10"], "blank.png: no ruling found"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(micrometer, tmp_path, capsys, args, expected):
    text = tmp_path / "notes.png"
    text.write_text("not an image")
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((240, 320), 90, np.uint8))
    names = {"image": micrometer, "text": text, "blank": blank}
    argv = [a.format(**names) for a in args] + ["--out", str(tmp_path / "s.json")]
    ran = run_main(calibrate_scale_main, argv, capsys)
    assert ran.code == 2
    assert ran.err.count("\n") == 1 and expected in ran.err, ran.err
    assert not (tmp_path / "s.json").exists()


def test_the_console_script_is_installed(micrometer):
    result = subprocess.run(
        ["elps-calibrate-scale", str(micrometer), "--spacing-um", "10"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 0 and "um/px" in result.stdout


def test_a_run_uses_the_stored_scale_and_says_where_it_came_from(
    micrometer, tmp_path, write_protocol
):
    calibrate_scale_main([str(micrometer), "--spacing-um", "10", "--out", str(tmp_path / "s.json")])
    data = small_protocol(camera=True)
    data["camera"]["um_per_px"] = "s.json"
    run = acquire(write_protocol(data), tmp_path / "run", progress=False)
    camera = read_metadata(run.run_dir)["camera"]
    assert camera["um_per_px"] == load_scale(tmp_path / "s.json").um_per_px
    assert camera["um_per_px_file"] == str((tmp_path / "s.json").resolve())
