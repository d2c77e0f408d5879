"""Windowed flow and wall shear stress (paper §2.3), and an instantaneous estimate.

Windows (:func:`stage_windows`). Each stage of the protocol is cut into consecutive windows
of ``window_s`` starting at the stage's first tick, so no window straddles a change of
stage; each edge is the tick nearest its time, and a last, shorter window is kept when it
lasts at least ``min_fraction`` of ``window_s`` (less half a tick, so that clock drift does
not decide). A window owns the encoder increments ``x[k+1] - x[k]`` of its ticks
``start <= k < stop``, so consecutive windows share their edge tick and every increment is
counted exactly once; its duration is ``t[stop] - t[start]`` on the synchronised host clock.

Mean flow, Eq. 9: ``Q = A_c / (2 dt) [sum dx1_k delta_k - sum dx2_k delta_k]`` with
``delta_k = +1`` while the valve is off and ``-1`` while it is on. ``delta_k`` is the valve
state logged at tick k, the state under which the rig moved from tick k to k + 1 (the loop
applies the valve rule before it drives the stages; on a backend with a command delay, the
state logged that many ticks earlier), so a window holding valve switches is summed
piecewise, each run of increments with its own sign (:func:`eq9_flow`).

Beyond the paper (``Q_storage``): the syringes' displacement does not all pass the vessel
while the pressures change; the side compliances C1, C2 take up ``C1 dP1 - C2 dP2`` and
the leaks ``(P1 - P2) / R_leak``, so the mean vessel flow is
``Q_eq9 - [C1 (P1(end) - P1(start)) - C2 (P2(end) - P2(start))] / (2 dt) -
mean(P1 - P2) / (2 R_leak)`` (the lumped rig of docs/simulator.md; pressures at the window
edges from a Savitzky-Golay fit of the sensors). ``Q_mean`` is Eq. 9 with this correction
(the configured compliances) unless it is switched off.

Per window also: D (mean inner and outer diameter of the frames exposed in the window),
wall shear stress Eq. 11 ``tau_w = 32 mu Q / (pi D^3)`` with the inner diameter, Reynolds
number ``Re = rho v D / mu = 4 rho |Q| / (pi mu D)``, Womersley number
``Wo = (D / 2) sqrt(2 pi f rho / mu)`` at one frequency f for the run (the dominant
frequency of the diameter: the vessel's pumping; :func:`dominant_frequency`), and the
vessel's share of the measured P1 - P2 drop, ``128 mu L Q / (pi D^4) / dP`` (Poiseuille
with the configured vessel length L).

Instantaneous flow (:func:`instantaneous_flow`): the volume passed from side 1 to side 2,
``V = A_c / 2 sum delta (dx1 - dx2) - (C1 P1 - C2 P2) / 2 - sum (P1 - P2) dt / (2 R_leak)``,
differentiated by a Savitzky-Golay filter over ``smoothing_s``: Eq. A.1's syringe velocity
with the storage of the rig's compliances removed. With the tick-aligned diameter it gives
an instantaneous shear stress and each window's peak.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy.signal import savgol_filter, welch

from elps.acquisition.config import RigConfig, VesselConfig
from elps.errors import InputError
from elps.units import DYN_CM2_PER_PA, M3_PER_UL, M_PER_MM, M_PER_UM, PA_PER_CMH2O, S_PER_MIN

_M3_S_TO_UL_MIN = S_PER_MIN / M3_PER_UL
EDGE_SMOOTHING_S = 0.25
"""Savitzky-Golay span (s) of the pressures read at window edges for ``Q_storage``."""

WINDOW_UNITS = {
    "window": "1",
    "stage": "1",
    "stage_name": "",
    "t_start_s": "s",
    "t_end_s": "s",
    "t_mid_s": "s",
    "duration_s": "s",
    "n_ticks": "1",
    "tick_start": "1",
    "tick_stop": "1",
    "n_frames": "1",
    "valve_switches": "1",
    "dP": "cmH2O",
    "Pavg": "cmH2O",
    "Q_eq9": "uL/min",
    "Q_storage": "uL/min",
    "Q_mean": "uL/min",
    "Q_peak": "uL/min",
    "inner_diameter": "um",
    "outer_diameter": "um",
    "diameter_coverage": "1",
    "tau_w": "dyn/cm2",
    "tau_w_peak": "dyn/cm2",
    "Re": "1",
    "Wo": "1",
    "vessel_share": "1",
}
"""Columns of :func:`window_table` and their units."""


@dataclass(frozen=True)
class Hydraulics:
    """What the flow estimates need to know about the rig, the fluid and the vessel.

    ``plunger_area_mm2`` A_c; ``side_compliance_m3_per_Pa`` (C1, C2);
    ``leak_resistance_Pa_s_per_m3`` per side; ``viscosity_Pa_s`` mu; ``density_kg_m3`` rho;
    ``vessel_length_mm`` L.
    """

    plunger_area_mm2: float = 1.67
    side_compliance_m3_per_Pa: tuple[float, float] = (4.27e-12, 3.82e-12)
    leak_resistance_Pa_s_per_m3: float = 7.0e13
    viscosity_Pa_s: float = 0.69e-3
    density_kg_m3: float = 993.0
    vessel_length_mm: float = 5.0

    @classmethod
    def from_protocol(cls, protocol: dict[str, Any]) -> Hydraulics:
        """From a run's resolved protocol (``metadata["protocol"]``): its ``rig`` and
        ``vessel`` sections, defaults (``elps.acquisition.config``) for what is missing;
        keys this version does not know (a run written by another version) are ignored."""

        def known(section: str, model: type) -> dict[str, Any]:
            given = protocol.get(section) or {}
            return {k: v for k, v in given.items() if k in model.model_fields}

        try:
            rig = RigConfig(**known("rig", RigConfig))
            vessel = VesselConfig(**known("vessel", VesselConfig))
        except ValueError as exc:
            raise InputError(f"metadata.json: protocol rig/vessel sections: {exc}") from None
        return cls(
            plunger_area_mm2=rig.plunger_area_mm2,
            side_compliance_m3_per_Pa=tuple(rig.side_compliance_m3_per_Pa),
            leak_resistance_Pa_s_per_m3=rig.leak_resistance_Pa_s_per_m3,
            viscosity_Pa_s=rig.viscosity_Pa_s,
            density_kg_m3=rig.density_kg_m3,
            vessel_length_mm=vessel.length_mm,
        )


def stage_windows(
    t_s: np.ndarray, stage: np.ndarray, window_s: float = 5.0, min_fraction: float = 0.5
) -> pd.DataFrame:
    """Windows of ``window_s`` within each stage (module docstring).

    ``t_s`` (n,) tick times (s, increasing), ``stage`` (n,) stage index per tick. Returns one
    row per window: ``start``, ``stop`` (tick indices; the window owns increments
    ``start <= k < stop`` and spans ``t[start]`` to ``t[stop]``), ``stage``, ``t_start_s``,
    ``t_end_s``, ``duration_s``.
    """
    t = np.asarray(t_s, float)
    st = np.asarray(stage)
    if not (np.isfinite(window_s) and window_s > 0):
        raise InputError(f"window_s: expected a positive duration, got {window_s}")
    if not 0 < min_fraction <= 1:
        raise InputError(f"min_fraction: expected 0 < min_fraction <= 1, got {min_fraction}")
    if t.size < 2 or st.shape != t.shape:
        raise InputError("t_s, stage: expected (n,) arrays of at least 2 ticks")
    half_tick = 0.5 * float(np.median(np.diff(t)))
    change = np.flatnonzero(np.diff(st) != 0) + 1
    seg_starts = np.r_[0, change]
    seg_ends = np.r_[change, t.size - 1]
    rows = []
    for s0, s1 in zip(seg_starts, seg_ends, strict=True):
        if s1 <= s0:
            continue
        edges_t = t[s0] + window_s * np.arange(1, int((t[s1] - t[s0]) / window_s) + 1)
        inner = np.searchsorted(t, edges_t - half_tick)
        bounds = np.unique(np.r_[s0, inner[inner < s1], s1])
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            if t[b] - t[a] >= min_fraction * window_s - half_tick:
                rows.append((a, b, int(st[s0])))
    a, b, st_w = (np.array([r[i] for r in rows], dtype=np.int64) for i in range(3))
    return pd.DataFrame(
        {
            "start": a,
            "stop": b,
            "stage": st_w,
            "t_start_s": t[a],
            "t_end_s": t[b],
            "duration_s": t[b] - t[a],
        }
    )


def _window_sums(per_increment: np.ndarray, windows: pd.DataFrame) -> np.ndarray:
    cs = np.r_[0.0, np.cumsum(per_increment)]
    return cs[windows["stop"].to_numpy()] - cs[windows["start"].to_numpy()]


def valve_sign(valve: np.ndarray, delay_ticks: int = 0) -> np.ndarray:
    """delta of Eq. 9 per tick: +1 while the valve is off, -1 while it is on, from the logged
    valve state (0/1). ``delay_ticks``: ticks between a logged command and the rig acting on
    it (``command_delay_ticks`` of the run's metadata: 1 on the link backends), so that
    increment k takes the state logged at tick k - delay."""
    on = np.asarray(valve) > 0.5
    if delay_ticks > 0:
        on = np.r_[np.repeat(on[:1], delay_ticks), on[:-delay_ticks]]
    return np.where(on, -1.0, 1.0)


def eq9_flow(
    x1_mm: np.ndarray,
    x2_mm: np.ndarray,
    valve: np.ndarray,
    windows: pd.DataFrame,
    plunger_area_mm2: float,
    valve_delay_ticks: int = 0,
) -> np.ndarray:
    """Eq. 9 mean flow of each window, µL/min, from stage positions (mm) and the logged
    valve state (:func:`valve_sign`)."""
    delta = valve_sign(valve, valve_delay_ticks)[:-1]
    dx = delta * (np.diff(np.asarray(x1_mm, float)) - np.diff(np.asarray(x2_mm, float)))
    dt = windows["duration_s"].to_numpy()
    return plunger_area_mm2 * _window_sums(dx, windows) / (2 * dt) * S_PER_MIN


def _odd_span(span_s: float, dt_s: float, n: int, minimum: int) -> int:
    k = max(minimum, int(round(span_s / dt_s)) | 1)
    return min(k, n if n % 2 else n - 1)


def storage_flow(
    p1_cmH2O: np.ndarray,
    p2_cmH2O: np.ndarray,
    t_s: np.ndarray,
    windows: pd.DataFrame,
    hydraulics: Hydraulics,
    edge_smoothing_s: float = EDGE_SMOOTHING_S,
) -> np.ndarray:
    """Flow taken up by the side compliances and leaks in each window, µL/min (module
    docstring); subtract it from Eq. 9 for the flow through the vessel."""
    p1 = np.asarray(p1_cmH2O, float) * PA_PER_CMH2O
    p2 = np.asarray(p2_cmH2O, float) * PA_PER_CMH2O
    dt_tick = float(np.median(np.diff(np.asarray(t_s, float))))
    span = _odd_span(edge_smoothing_s, dt_tick, p1.size, 5)
    if span >= 3:
        p1s, p2s = savgol_filter(p1, span, 2), savgol_filter(p2, span, 2)
    else:
        p1s, p2s = p1, p2
    c1, c2 = hydraulics.side_compliance_m3_per_Pa
    start, stop = windows["start"].to_numpy(), windows["stop"].to_numpy()
    dt = windows["duration_s"].to_numpy()
    stored = c1 * (p1s[stop] - p1s[start]) - c2 * (p2s[stop] - p2s[start])
    dp_integral = _window_sums((p1 - p2)[:-1] * np.diff(np.asarray(t_s, float)), windows)
    leaked = dp_integral / hydraulics.leak_resistance_Pa_s_per_m3
    return (stored + leaked) / (2 * dt) * _M3_S_TO_UL_MIN


def instantaneous_flow(
    t_s: np.ndarray,
    x1_mm: np.ndarray,
    x2_mm: np.ndarray,
    valve: np.ndarray,
    p1_cmH2O: np.ndarray,
    p2_cmH2O: np.ndarray,
    hydraulics: Hydraulics,
    smoothing_s: float = 0.25,
    compliance: bool = True,
    valve_delay_ticks: int = 0,
) -> np.ndarray:
    """Flow through the vessel at every tick, µL/min (module docstring).

    ``smoothing_s``: Savitzky-Golay span (quadratic) of the derivative. ``compliance``:
    remove the side compliances' storage and the leaks (False: Eq. A.1's syringe flow,
    only smoothed). ``valve_delay_ticks``: see :func:`valve_sign`.
    """
    t = np.asarray(t_s, float)
    if t.size < 5:
        raise InputError("t_s: expected at least 5 ticks for an instantaneous flow")
    delta = valve_sign(valve, valve_delay_ticks)[:-1]
    dx = delta * (np.diff(np.asarray(x1_mm, float)) - np.diff(np.asarray(x2_mm, float)))
    volume_m3 = np.r_[0.0, np.cumsum(dx)] * hydraulics.plunger_area_mm2 / 2 * M_PER_MM**3
    if compliance:
        p1 = np.asarray(p1_cmH2O, float) * PA_PER_CMH2O
        p2 = np.asarray(p2_cmH2O, float) * PA_PER_CMH2O
        c1, c2 = hydraulics.side_compliance_m3_per_Pa
        leaked = np.r_[0.0, np.cumsum((p1 - p2)[:-1] * np.diff(t))]
        volume_m3 = volume_m3 - (c1 * p1 - c2 * p2) / 2
        volume_m3 = volume_m3 - leaked / (2 * hydraulics.leak_resistance_Pa_s_per_m3)
    dt = float(np.median(np.diff(t)))
    span = _odd_span(smoothing_s, dt, t.size, 5)
    flow = savgol_filter(volume_m3, span, 2, deriv=1, delta=dt)
    return flow * _M3_S_TO_UL_MIN


def wall_shear_stress(q_ul_min: np.ndarray, diameter_um: np.ndarray, viscosity_Pa_s: float):
    """Eq. 11, Poiseuille wall shear stress 32 mu Q / (pi D^3), dyn/cm², from flow (µL/min)
    and inner diameter (µm)."""
    q = np.asarray(q_ul_min, float) / _M3_S_TO_UL_MIN
    d = np.asarray(diameter_um, float) * M_PER_UM
    return 32 * viscosity_Pa_s * q / (np.pi * d**3) * DYN_CM2_PER_PA


def reynolds_number(
    q_ul_min: np.ndarray, diameter_um: np.ndarray, viscosity_Pa_s: float, density_kg_m3: float
):
    """Re = rho v D / mu with the mean velocity v = 4 |Q| / (pi D^2): 4 rho |Q| / (pi mu D)."""
    q = np.abs(np.asarray(q_ul_min, float)) / _M3_S_TO_UL_MIN
    d = np.asarray(diameter_um, float) * M_PER_UM
    return 4 * density_kg_m3 * q / (np.pi * viscosity_Pa_s * d)


def womersley_number(
    diameter_um: np.ndarray, frequency_hz: float, viscosity_Pa_s: float, density_kg_m3: float
):
    """Wo = (D / 2) sqrt(omega rho / mu), omega = 2 pi ``frequency_hz``."""
    d = np.asarray(diameter_um, float) * M_PER_UM
    return d / 2 * np.sqrt(2 * np.pi * frequency_hz * density_kg_m3 / viscosity_Pa_s)


def vessel_share(
    q_ul_min: np.ndarray,
    diameter_um: np.ndarray,
    dP_cmH2O: np.ndarray,
    length_mm: float,
    viscosity_Pa_s: float,
    min_dP_cmH2O: float = 0.1,
) -> np.ndarray:
    """Fraction of the P1 - P2 drop across the vessel: Poiseuille's 128 mu L Q / (pi D^4)
    over the measured dP; NaN where |dP| < ``min_dP_cmH2O`` (the ratio is noise there)."""
    q = np.asarray(q_ul_min, float) / _M3_S_TO_UL_MIN
    d = np.asarray(diameter_um, float) * M_PER_UM
    dp = np.asarray(dP_cmH2O, float)
    drop = 128 * viscosity_Pa_s * length_mm * M_PER_MM * q / (np.pi * d**4)
    with np.errstate(divide="ignore", invalid="ignore"):
        share = drop / (dp * PA_PER_CMH2O)
    return np.where(np.abs(dp) >= min_dP_cmH2O, share, np.nan)


def dominant_frequency(
    t_s: np.ndarray, values: np.ndarray, f_min_hz: float = 0.02, f_max_hz: float = 2.0
) -> float:
    """Frequency (Hz) of the highest peak of the Welch spectrum of ``values`` sampled at the
    (near-uniform) times ``t_s``, between ``f_min_hz`` and ``f_max_hz``; NaN when fewer than
    two cycles of ``f_min_hz`` are finite. Gaps (NaN) are bridged linearly."""
    t = np.asarray(t_s, float)
    y = np.asarray(values, float)
    ok = np.isfinite(t) & np.isfinite(y)
    if ok.sum() < 8 or np.ptp(t[ok]) < 2 / f_min_hz:
        return float("nan")
    fs = min(4 * f_max_hz, 1 / float(np.median(np.diff(t[ok]))))
    grid = np.arange(t[ok][0], t[ok][-1], 1 / fs)
    series = np.interp(grid, t[ok], y[ok])
    nperseg = min(series.size, int(round(4 / f_min_hz * fs)))
    f, pxx = welch(series, fs=fs, nperseg=nperseg, detrend="linear")
    band = (f >= f_min_hz) & (f <= f_max_hz)
    if not band.any() or not np.any(pxx[band] > 0):
        return float("nan")
    return float(f[band][np.argmax(pxx[band])])


def window_means(values: np.ndarray, windows: pd.DataFrame) -> np.ndarray:
    """Mean of per-tick ``values`` over each window's ticks ``start <= k < stop`` (NaNs
    ignored; NaN when all are)."""
    v = np.asarray(values, float)
    ok = np.isfinite(v)
    sums = _window_sums(np.where(ok, v, 0.0)[: v.size - 1], windows)
    counts = _window_sums(ok[: v.size - 1].astype(float), windows)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / counts, np.nan)


def window_peaks(values: np.ndarray, windows: pd.DataFrame) -> np.ndarray:
    """Per window, the value of largest magnitude among its ticks (sign kept; NaN if none)."""
    v = np.asarray(values, float)
    out = np.full(len(windows), np.nan)
    for i, (a, b) in enumerate(zip(windows["start"], windows["stop"], strict=True)):
        seg = v[a:b]
        seg = seg[np.isfinite(seg)]
        if seg.size:
            out[i] = seg[np.argmax(np.abs(seg))]
    return out


def frame_means(
    frame_t_s: np.ndarray, values: np.ndarray, windows: pd.DataFrame
) -> tuple[np.ndarray, np.ndarray]:
    """Mean of per-frame ``values`` over the frames exposed in each window
    ``[t_start_s, t_end_s)`` (NaNs ignored), and the count of finite frames per window."""
    t = np.asarray(frame_t_s, float)
    v = np.asarray(values, float)
    ok = np.isfinite(v) & np.isfinite(t)
    t, v = t[ok], v[ok]
    cs = np.r_[0.0, np.cumsum(v)]
    lo = np.searchsorted(t, windows["t_start_s"].to_numpy(), side="left")
    hi = np.searchsorted(t, windows["t_end_s"].to_numpy(), side="left")
    n = hi - lo
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (cs[hi] - cs[lo]) / n, np.nan), n


def window_table(
    ticks: pd.DataFrame,
    hydraulics: Hydraulics,
    *,
    frames: pd.DataFrame | None = None,
    window_s: float = 5.0,
    min_fraction: float = 0.5,
    stage_names: list[str] | None = None,
    womersley_frequency_hz: float = float("nan"),
    compliance_correction: bool = True,
    min_dP_cmH2O: float = 0.1,
    valve_delay_ticks: int = 0,
) -> pd.DataFrame:
    """The windows table (columns and units :data:`WINDOW_UNITS`).

    ``ticks``: one row per tick with ``t_s`` (synchronised host time), ``stage``, ``x1``,
    ``x2`` (mm), ``valve``, ``p1``, ``p2``, ``dP``, ``Pavg`` (cmH2O) and, when known,
    ``Q_inst`` (µL/min) and ``tau_w_inst`` (dyn/cm²). ``frames``: one row per frame with
    ``t_s`` (exposure, host clock), ``inner_diameter``, ``outer_diameter`` (µm); without
    it diameters and shear are NaN. ``womersley_frequency_hz``: the frequency of Wo.
    ``compliance_correction``: ``Q_mean`` = Eq. 9 - ``Q_storage`` (else Eq. 9 alone).
    ``min_dP_cmH2O``: smallest |dP| with a vessel share. ``valve_delay_ticks``: see
    :func:`valve_sign`.
    """
    t = ticks["t_s"].to_numpy()
    win = stage_windows(t, ticks["stage"].to_numpy(), window_s, min_fraction)
    names = stage_names or []
    valve = ticks["valve"].to_numpy()
    changes = np.r_[0, np.cumsum(np.diff(valve) != 0)]
    out = pd.DataFrame(
        {
            "window": np.arange(len(win)),
            "stage": win["stage"],
            "stage_name": [names[s] if s < len(names) else f"stage {s}" for s in win["stage"]],
            "t_start_s": win["t_start_s"],
            "t_end_s": win["t_end_s"],
            "t_mid_s": (win["t_start_s"] + win["t_end_s"]) / 2,
            "duration_s": win["duration_s"],
            "n_ticks": win["stop"] - win["start"],
        }
    )
    start, stop = win["start"].to_numpy(), win["stop"].to_numpy()
    out["tick_start"], out["tick_stop"] = start, stop
    out["valve_switches"] = changes[stop - 1] - changes[start]
    out["dP"] = window_means(ticks["dP"].to_numpy(), win)
    out["Pavg"] = window_means(ticks["Pavg"].to_numpy(), win)
    q9 = eq9_flow(
        ticks["x1"], ticks["x2"], valve, win, hydraulics.plunger_area_mm2, valve_delay_ticks
    )
    storage = np.full(len(win), np.nan)
    # part of the flow estimate: none without syringes and pressures (an imported recording)
    if np.isfinite(ticks[["p1", "p2", "x1", "x2"]].to_numpy()).all():
        storage = storage_flow(ticks["p1"], ticks["p2"], t, win, hydraulics)
    out["Q_eq9"] = q9
    out["Q_storage"] = storage
    out["Q_mean"] = q9 - storage if compliance_correction else q9
    out["Q_peak"] = window_peaks(ticks["Q_inst"], win) if "Q_inst" in ticks else np.nan
    if frames is not None and len(frames):
        t_frames = frames["t_s"].to_numpy()
        inner, n_frames = frame_means(t_frames, frames["inner_diameter"], win)
        outer, _ = frame_means(t_frames, frames["outer_diameter"], win)
        total = np.searchsorted(t_frames, win["t_end_s"]) - np.searchsorted(
            t_frames, win["t_start_s"]
        )
    else:
        inner = outer = np.full(len(win), np.nan)
        n_frames = total = np.zeros(len(win), int)
    out["n_frames"] = total
    with np.errstate(invalid="ignore", divide="ignore"):
        out["diameter_coverage"] = np.where(total > 0, n_frames / np.maximum(total, 1), 0.0)
    out["inner_diameter"] = inner
    out["outer_diameter"] = outer
    mu, rho = hydraulics.viscosity_Pa_s, hydraulics.density_kg_m3
    out["tau_w"] = wall_shear_stress(out["Q_mean"], inner, mu)
    out["tau_w_peak"] = window_peaks(ticks["tau_w_inst"], win) if "tau_w_inst" in ticks else np.nan
    out["Re"] = reynolds_number(out["Q_mean"], inner, mu, rho)
    out["Wo"] = womersley_number(inner, womersley_frequency_hz, mu, rho)
    out["vessel_share"] = vessel_share(
        out["Q_mean"], inner, out["dP"], hydraulics.vessel_length_mm, mu, min_dP_cmH2O
    )
    out = out[list(WINDOW_UNITS)]
    out.attrs["units"] = dict(WINDOW_UNITS)
    return out
