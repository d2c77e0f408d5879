"""Issue 5 acceptance on simulated vessels (slow: 12-minute and 4-minute protocols).

- The validation cohort (n = 5 vessels by seed, camera disabled): contraction frequency
  lower under a steady dP of 1 cmH2O than without flow, paired two-tailed p < 0.05 (Fig. 6b).
- The fig7 ramp: pumping is inhibited (no onsets in the last 30 s of the ramp, fewer per
  minute than while equilibrating), the mean diameter rises, Q_mean rises linearly and
  tau_w levels off (its slope falls along the ramp; an exponential beats a line by AICc).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import yaml

from elps.acquisition.protocol import sample_protocol_path
from elps.acquisition.session import acquire
from elps.processing.pipeline import process_run
from elps.reports.cohort import write_runs_cohort
from elps.reports.content import stage_metrics
from elps.reports.figures import window_frequency
from elps.reports.parallel import process_runs

pytestmark = pytest.mark.slow


def _protocol(tmp_path, name):
    data = yaml.safe_load(sample_protocol_path(name).read_text())
    data["camera"] = {"enabled": False}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_validation_cohort_frequency_lower_under_flow(tmp_path):
    protocol = _protocol(tmp_path, "validation")
    runs = [
        acquire(protocol, tmp_path / "runs" / f"seed{s}", seed=s, progress=False).run_dir
        for s in range(5)
    ]
    cohort = write_runs_cohort(process_runs(runs, progress=False))
    assert cohort.out_dir == tmp_path / "runs" / "cohort"
    freq = cohort.tests.loc["frequency"]
    assert freq["n"] == 5
    assert freq["mean_b"] < freq["mean_a"]
    assert freq["p"] < 0.05


def test_fig7_ramp_report_shows_inhibition_and_levelling(tmp_path):
    run = acquire(_protocol(tmp_path, "fig7_ramp"), tmp_path / "ramp", progress=False).run_dir
    (outcome,) = process_runs([run], progress=False)
    assert outcome.html.is_file() and outcome.pdf.is_file()
    metrics = outcome.metrics
    assert metrics.loc["ramp", "frequency"] < metrics.loc["equilibrate", "frequency"]
    assert metrics.loc["ramp", "D_mean"] > metrics.loc["equilibrate", "D_mean"]
    windows = pd.read_csv(outcome.processed_dir / "windows.csv")
    ramp = windows[windows["stage_name"] == "ramp"]
    processed = process_run(run, progress=False, write=False)
    _, contractions = stage_metrics(processed, ["equilibrate", "ramp"])
    last = ramp[ramp["t_start_s"] >= ramp["t_end_s"].max() - 30.0]  # dP > 2.5 cmH2O
    assert window_frequency(last, contractions).sum() == 0  # pumping stopped
    fits = pd.read_csv(outcome.processed_dir / "fits.csv").set_index(["y", "model", "selection"])
    assert fits.loc[("Q_mean", "linear", "stage ramp"), "r2"] > 0.99
    exp_aicc = fits.loc[("tau_w", "exponential", "stage ramp"), "aicc"]
    assert exp_aicc < fits.loc[("tau_w", "linear", "stage ramp"), "aicc"]
    thirds = [ramp.iloc[k] for k in np.array_split(np.arange(len(ramp)), 3)]
    slopes = [np.polyfit(p["t_mid_s"], p["tau_w"], 1)[0] for p in thirds]
    assert slopes[2] < 0.75 * slopes[0]  # tau_w levels off while Q_mean keeps rising
    q_slopes = [np.polyfit(p["t_mid_s"], p["Q_mean"], 1)[0] for p in thirds]
    assert q_slopes[2] == pytest.approx(q_slopes[0], rel=0.05)
