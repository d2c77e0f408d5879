"""Propagation end to end: a simulated vessel whose contractions travel from a pacemaker,
filmed along its whole segment by the simulated camera, processed by ``elps-process``'s
chain (sites tracked in the pipeline, propagation in the report): the velocity, direction
and pacemaker the outputs state against the simulator's configured ones."""

from __future__ import annotations

import pandas as pd
import pytest
import yaml
from conftest import small_protocol

from elps.processing.pipeline import DEFAULT_SITES, open_processed, process_run
from elps.reports.content import (
    CONTRACTIONS_NAME,
    PROPAGATION_NAME,
    PROPAGATION_STAGES_NAME,
    build_run_report,
    process_and_report,
)
from elps.rundir import read_metadata

VELOCITY_MM_S = 8.0
PACEMAKER = 0.3  # of the vessel's length from its x = 0 end
CAMERA = {"enabled": True, "width_px": 1280, "height_px": 240, "um_per_px": 4.0}


@pytest.fixture(scope="module")
def wave_run(tmp_path_factory):
    """14 s of a 5-mm vessel at 12 contractions/min filmed over 5.12 mm (the whole segment)."""
    from elps.acquisition.session import acquire

    tmp = tmp_path_factory.mktemp("wave")
    data = small_protocol({"name": "rest", "duration_s": 14, "dP": 0, "Pavg": 3})
    data["seed"] = 3
    data["camera"] = CAMERA
    data["vessel"] = {
        "conduction_velocity_mm_s": VELOCITY_MM_S,
        "pacemaker_position": PACEMAKER,
        "variability": 0.0,
        "frequency_per_min": 12.0,
    }
    (tmp / "p.yaml").write_text(yaml.safe_dump(data))
    return acquire(tmp / "p.yaml", tmp / "run", progress=False).run_dir


@pytest.mark.slow
def test_the_stated_velocity_direction_and_pacemaker_match_the_simulator(wave_run):
    outcome = process_and_report(wave_run, progress=False)
    truth = read_metadata(wave_run)["vessel_properties"]
    assert truth["conduction_velocity_mm_s"] == VELOCITY_MM_S
    length_mm = truth["length_mm"]
    # the field of view is centred on the vessel's middle: its first column lies at
    # length/2 - width/2 along the vessel
    field_mm = CAMERA["width_px"] * CAMERA["um_per_px"] * 1e-3
    pacemaker_in_frame_mm = PACEMAKER * length_mm - (length_mm - field_mm) / 2
    waves = pd.read_csv(outcome.processed_dir / PROPAGATION_NAME)
    assert len(waves) >= 2
    assert (waves["n_sites"] == DEFAULT_SITES).all()
    assert (waves["direction"] == "both").all()  # a pacemaker between the sites
    error = waves["velocity_mm_s"] - VELOCITY_MM_S
    assert (abs(error) <= 3 * waves["velocity_se_mm_s"]).all()  # within the stated SE
    assert (abs(error) <= 0.1 * VELOCITY_MM_S).all()  # the acceptance
    assert (abs(waves["pacemaker_mm"] - pacemaker_in_frame_mm) <= 0.1 * field_mm).all()
    per_stage = pd.read_csv(outcome.processed_dir / PROPAGATION_STAGES_NAME)
    assert per_stage["stage"].tolist() == ["rest"] and per_stage["share_both"].iloc[0] == 1
    contractions = pd.read_csv(outcome.processed_dir / CONTRACTIONS_NAME)
    assert (contractions["stage"] == "rest").all()
    assert (contractions["direction"] == "both").all()
    assert len(contractions) == len(waves)
    tree = open_processed(wave_run)
    try:
        stored = tree["propagation"].to_dataset()
        assert stored["velocity_mm_s"].values.tolist() == waves["velocity_mm_s"].tolist()
        assert stored["velocity_mm_s"].attrs["units"] == "mm/s"
        assert tree["sites"].to_dataset().sizes["site"] == DEFAULT_SITES
    finally:
        tree.close()
    html = (outcome.html).read_text()
    assert "Space-time map (kymograph)" in html and "Propagation of the contractions" in html


@pytest.mark.slow
def test_without_sites_the_report_has_no_propagation(wave_run):
    processed = process_run(wave_run, sites=0, progress=False, write=False)
    assert processed.sites.empty and processed.attrs["sites"] == {}
    report = build_run_report(processed)
    assert report.propagation.empty
    assert not any("kymograph" in f.caption for f in report.figures)
    assert not any("Propagation" in t.caption for t in report.tables)
