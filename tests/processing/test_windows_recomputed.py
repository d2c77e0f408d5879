"""Every column of the windows table, recomputed from the run's own tables with the paper's
definitions (DESIGN.md, paper §2.3), not with the functions that made it: the control
stream's pressures, positions and valve state per tick, the diameter the tracker measured
in each video frame, the constants of the run's resolved protocol. A column assembled
wrongly (a peak that is a mean, Re at twice the diameter, Pavg taken from dP, a coverage
of 1 whatever the frames, a mean over n + 1 frames) fails here."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import small_protocol

from elps.processing.flow import WINDOW_UNITS, Hydraulics, window_table
from elps.processing.pipeline import process_run
from elps.processing.reader import read_run

PA_PER_CMH2O = 98.0665
WINDOW_S = 2.0
WO_HZ = 0.1
STAGES = (
    {"name": "settle", "duration_s": 3, "dP": 0, "Pavg": 3},
    {"name": "flow", "duration_s": 4, "dP": 1, "Pavg": 3},
    {"name": "ramp", "duration_s": 6, "dP": {"type": "ramp", "start": 1, "end": 4}, "Pavg": 3},
)


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    """A 13 s simulated run filmed at 3.5 µm/px: still, steady flow, then a dP ramp that
    fills the side compliances (so that Eq. 9 and the vessel's flow differ)."""
    from elps.acquisition.session import acquire

    tmp = tmp_path_factory.mktemp("windows")
    data = small_protocol(*STAGES, camera=True)
    data["camera"].update(width_px=160, height_px=320, um_per_px=3.5)
    (tmp / "p.yaml").write_text(yaml.safe_dump(data))
    run_dir = acquire(tmp / "p.yaml", tmp / "run", progress=False).run_dir
    return process_run(
        run_dir,
        window_s=WINDOW_S,
        womersley_frequency_hz=WO_HZ,
        sites=0,
        progress=False,
        write=False,
    )


@pytest.fixture(scope="module")
def run(processed):
    return read_run(processed.run_dir)


def _largest_magnitude(values: np.ndarray) -> float:
    v = values[np.isfinite(values)]
    return float(v[np.argmax(np.abs(v))]) if v.size else np.nan


def expected_windows(run, ticks: pd.DataFrame, frames: pd.DataFrame, windows: pd.DataFrame):
    """The windows table by hand, window by window, from the control stream (``run``), the
    synchronised tick times and per-tick instantaneous flow (``ticks``), the per-frame
    diameters (``frames``) and the window edges (``tick_start``, ``tick_stop`` of
    ``windows``, themselves checked by :func:`test_windows_tile_each_stage`)."""
    control = run.control
    rig, vessel = run.protocol["rig"], run.protocol["vessel"]
    mu, rho = rig["viscosity_Pa_s"], rig["density_kg_m3"]
    area_mm2, length_m = rig["plunger_area_mm2"], vessel["length_mm"] * 1e-3
    delay = int(run.metadata.get("command_delay_ticks") or 0)
    t = ticks["t_s"].to_numpy()
    valve = control["valve"].to_numpy()
    x1, x2 = control["x1"].to_numpy(), control["x2"].to_numpy()
    names = run.stage_names
    ft = frames["t_s"].to_numpy()
    rows = []
    for _, w in windows.iterrows():
        a, b = int(w["tick_start"]), int(w["tick_stop"])
        stage = int(control["stage"].iloc[a])
        duration = t[b] - t[a]
        # Eq. 9: increment k moves under the valve state logged at tick k - delay
        sign = np.array([-1.0 if valve[max(k - delay, 0)] > 0.5 else 1.0 for k in range(a, b)])
        dx = (x1[a + 1 : b + 1] - x1[a:b]) - (x2[a + 1 : b + 1] - x2[a:b])
        q_eq9 = area_mm2 * np.sum(sign * dx) / (2 * duration) * 60  # mm^3/s = µL/s
        exposed = (ft >= t[a]) & (ft < t[b])
        inner = frames["inner_diameter"].to_numpy()[exposed]
        outer = frames["outer_diameter"].to_numpy()[exposed]
        measured = np.isfinite(inner)
        d_inner = inner[measured].mean() if measured.any() else np.nan
        d_outer = outer[np.isfinite(outer)].mean() if np.isfinite(outer).any() else np.nan
        q = w["Q_mean"] * 1e-9 / 60  # m^3/s
        d = d_inner * 1e-6  # m
        dp = control["dP"].to_numpy()[a:b].mean()
        tau_inst = (
            32 * mu * ticks["Q_inst"].to_numpy()[a:b] * 1e-9 / 60
            / (np.pi * (ticks["inner_diameter"].to_numpy()[a:b] * 1e-6) ** 3) * 10
        )  # fmt: skip
        rows.append(
            {
                "window": len(rows),
                "stage": stage,
                "stage_name": names[stage],
                "t_start_s": t[a],
                "t_end_s": t[b],
                "t_mid_s": (t[a] + t[b]) / 2,
                "duration_s": duration,
                "n_ticks": b - a,
                "tick_start": a,
                "tick_stop": b,
                "n_frames": int(exposed.sum()),
                "valve_switches": int(np.count_nonzero(np.diff(valve[a:b]))),
                "dP": dp,
                "Pavg": control["Pavg"].to_numpy()[a:b].mean(),
                "Q_eq9": q_eq9,
                # Q_storage: against the simulator's truth below (test_flow checks it by hand)
                "Q_storage": q_eq9 - w["Q_mean"],
                "Q_mean": w["Q_mean"],
                "Q_peak": _largest_magnitude(ticks["Q_inst"].to_numpy()[a:b]),
                "inner_diameter": d_inner,
                "outer_diameter": d_outer,
                "diameter_coverage": measured.sum() / exposed.sum() if exposed.any() else 0.0,
                "tau_w": 32 * mu * q / (np.pi * d**3) * 10,  # Pa -> dyn/cm^2
                "tau_w_peak": _largest_magnitude(tau_inst),
                "Re": rho * (4 * abs(q) / (np.pi * d**2)) * d / mu,  # rho v D / mu
                "Wo": d / 2 * np.sqrt(2 * np.pi * WO_HZ * rho / mu),
                "vessel_share": (
                    128 * mu * length_m * q / (np.pi * d**4) / (dp * PA_PER_CMH2O)
                    if abs(dp) >= 0.1
                    else np.nan
                ),
            }
        )
    return pd.DataFrame(rows)


def test_windows_tile_each_stage(processed, run):
    w, t = processed.windows, processed.ticks["t_s"].to_numpy()
    stage = run.control["stage"].to_numpy()
    assert w["stage_name"].tolist() == ["settle"] * 2 + ["flow"] * 2 + ["ramp"] * 3
    for s, part in w.groupby("stage"):
        ticks_of_stage = np.flatnonzero(stage == s)
        assert part["tick_start"].iloc[0] == ticks_of_stage[0]  # from the stage's first tick
        # consecutive windows share their edge tick; none straddles a change of stage
        assert (part["tick_start"].to_numpy()[1:] == part["tick_stop"].to_numpy()[:-1]).all()
        for a, b in zip(part["tick_start"], part["tick_stop"], strict=True):
            assert (stage[a:b] == s).all()
            assert t[b] - t[a] <= WINDOW_S + 1 / 160 * 0.51
    # 3 s -> a 2 s window and a 1 s tail (kept: at least half a window); 6 s -> three, the
    # last ending at the run's last tick
    np.testing.assert_allclose(w["duration_s"], [2, 1, 2, 2, 2, 2, 2], atol=2 / 160)
    # the synchronised tick times are the simulator's true ones (test_sync checks the fit)
    assert np.max(np.abs(t - run.truth["t_true_s"].to_numpy())) < 1e-3


def test_every_column_matches_its_recomputation(processed, run):
    windows = processed.windows
    expected = expected_windows(run, processed.ticks, processed.frames, windows)
    assert list(expected) == list(WINDOW_UNITS)  # every column of the table, nothing skipped
    assert windows["n_frames"].min() >= 25 and windows["valve_switches"].sum() == 0
    for name in WINDOW_UNITS:
        got, want = windows[name], expected[name]
        if not pd.api.types.is_numeric_dtype(want):
            assert got.tolist() == want.tolist(), name
        else:
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12, err_msg=name)


def test_peaks_are_the_largest_magnitude_not_the_mean(processed):
    """The ramp's flow and shear change within each window: a peak differs from the mean."""
    ramp = processed.windows[processed.windows["stage_name"] == "ramp"]
    assert (np.abs(ramp["Q_peak"]) > np.abs(ramp["Q_mean"]) * 1.01).all()
    assert (np.abs(ramp["tau_w_peak"]) > np.abs(ramp["tau_w"]) * 1.01).all()


def test_mean_flow_and_shear_against_the_simulators_truth(processed, run):
    """Against the simulated vessel: the flow the vessel really passed, and the diameter of
    the frames the tracker measured within a pixel of the true one."""
    w, truth = processed.windows, run.truth
    q_true = np.array(
        [
            truth["Q_vessel"].to_numpy()[a:b].mean()
            for a, b in zip(w["tick_start"], w["tick_stop"], strict=True)
        ]
    )
    flowing = (w["stage_name"] != "settle").to_numpy()
    np.testing.assert_allclose(w["Q_mean"][flowing], q_true[flowing], rtol=0.02)
    # the ramp fills the side compliances: Eq. 9 overstates the vessel's flow by
    # (C1 + C2) (dP/dt / 2) / 2 = 5.95 µL/min (P1 up and P2 down by 0.25 cmH2O/s)
    storage = (4.27e-12 + 3.82e-12) * 0.25 * PA_PER_CMH2O / 2 * 6e10
    ramp = (w["stage_name"] == "ramp").to_numpy()
    np.testing.assert_allclose(w["Q_storage"][ramp], storage, rtol=0.1)
    frames = processed.frames
    error = frames["inner_diameter"] - frames["true_inner_diameter"]
    assert np.sqrt(np.mean(error**2)) < 2 * 3.5


def test_instantaneous_flow_removes_the_compliance_storage(processed, run):
    """Q_inst is the vessel's flow on the ramp (compliance correction on, the default); the
    syringes' flow (Eq. A.1, by hand) is above it by the storage."""
    ticks, control, truth = processed.ticks, run.control, run.truth
    assert processed.attrs["compliance_correction"] is True
    area = run.protocol["rig"]["plunger_area_mm2"]
    t = ticks["t_s"].to_numpy()
    syringes = area / 2 * np.gradient(control["x1"] - control["x2"], t) * 60  # no valve switch
    ramp = ((control["stage"] == 2) & (t > t[control["stage"] == 2][0] + 0.5)).to_numpy()
    true_q = truth["Q_vessel"].to_numpy()
    storage = (4.27e-12 + 3.82e-12) * 0.25 * PA_PER_CMH2O / 2 * 6e10
    assert np.mean((syringes - true_q)[ramp]) == pytest.approx(storage, rel=0.15)
    assert abs(np.mean((ticks["Q_inst"].to_numpy() - true_q)[ramp])) < 0.1 * storage


def test_coverage_counts_the_frames_that_have_a_diameter(processed, run):
    """Frames the tracker lost (NaN) count in n_frames but not in the coverage nor in the
    mean diameter: blank every other frame of the second window and all of the third."""
    w = processed.windows
    frames = processed.frames.copy()
    ft = frames["t_s"].to_numpy()
    second = np.flatnonzero((ft >= w["t_start_s"][1]) & (ft < w["t_end_s"][1]))
    third = (ft >= w["t_start_s"][2]) & (ft < w["t_end_s"][2])
    lost = np.zeros(len(frames), bool)
    lost[second[::2]] = True
    lost |= third
    frames.loc[lost, ["inner_diameter", "outer_diameter"]] = np.nan
    table = window_table(
        processed.ticks,
        Hydraulics.from_protocol(run.protocol),
        frames=frames,
        window_s=WINDOW_S,
        stage_names=run.stage_names,
        womersley_frequency_hz=WO_HZ,
    )
    expected = expected_windows(run, processed.ticks, frames, table)
    kept = len(second) - len(second[::2])  # frames of the second window left a diameter
    coverage = [1, kept / len(second), 0, 1]
    assert table["diameter_coverage"].tolist()[:4] == pytest.approx(coverage)
    np.testing.assert_array_equal(table["n_frames"], w["n_frames"])
    for name in ("diameter_coverage", "inner_diameter", "outer_diameter", "tau_w", "Re"):
        np.testing.assert_allclose(table[name], expected[name], rtol=1e-9, err_msg=name)
    assert np.isnan(table["inner_diameter"][2]) and np.isnan(table["tau_w"][2])
