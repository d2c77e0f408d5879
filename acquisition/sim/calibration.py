"""Calibrate the simulated rig's lumped parameters against an identified model.

The rig's defaults (acquisition/config.py) come from ``fit_rig`` run on the authors'
identified model; ``frequency_match`` reports how well they agree from 0.1 to 20 Hz. The slow
leak mode of the identified model is treated as an artefact (DESIGN.md), so the leak
resistance is held at its configured value and not fitted.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import scipy.optimize

from elps.acquisition.config import RigConfig
from elps.acquisition.control.model import StateSpaceModel
from elps.acquisition.sim.rig import linear_model

# The servo gain stays at the physics sheet's 20 mm/s per V (from the paper's maximum flow)
# and the syringe-side compliance at its configured value: with either free, gain, compliance,
# inertance and resistance trade against each other and the fit is not unique.
_FITTED = (
    "servo_time_constant_s",
    "side_compliance_m3_per_Pa",
    "tubing_inertance_Pa_s2_per_m3",
    "tubing_resistance_Pa_s_per_m3",
    "pipette_resistance_Pa_s_per_m3",
)


def frequency_response(model: StateSpaceModel, f_hz: np.ndarray) -> np.ndarray:
    """Complex response (p, m, n_f) of a discrete model at frequencies ``f_hz``."""
    z = np.exp(2j * np.pi * np.asarray(f_hz) * model.Ts)
    eye = np.eye(model.n)
    out = np.empty((model.p, model.m, len(z)), complex)
    for i, zi in enumerate(z):
        out[:, :, i] = model.C @ np.linalg.solve(zi * eye - model.G, model.H) + model.D
    return out


def frequency_match(
    rig: RigConfig,
    model: StateSpaceModel,
    f_hz: np.ndarray | None = None,
    vessel_resistance_Pa_s_per_m3: float = 0.0,
) -> pd.DataFrame:
    """Gain (dB) and phase (deg) differences of the rig's linear model from ``model``.

    One row per frequency; columns per channel ``dP<-u1`` etc: ``*_gain_ref``, ``*_gain_sim``
    (cmH2O/V), ``*_dB`` (sim relative to ref) and ``*_dphase_deg``.
    """
    f_hz = np.logspace(-1, np.log10(20), 13) if f_hz is None else np.asarray(f_hz)
    sim = linear_model(rig, model.Ts, vessel_resistance_Pa_s_per_m3)
    r, s = frequency_response(model, f_hz), frequency_response(sim, f_hz)
    cols: dict[str, np.ndarray] = {"f_hz": f_hz}
    for i, yname in enumerate(("dP", "Pavg")):
        for j in range(2):
            ch = f"{yname}<-u{j + 1}"
            cols[f"{ch}_gain_ref"] = np.abs(r[i, j])
            cols[f"{ch}_gain_sim"] = np.abs(s[i, j])
            cols[f"{ch}_dB"] = 20 * np.log10(np.abs(s[i, j]) / np.abs(r[i, j]))
            cols[f"{ch}_dphase_deg"] = np.degrees(np.angle(s[i, j] / r[i, j]))
    return pd.DataFrame(cols)


def _pack(rig: RigConfig) -> np.ndarray:
    d = rig.model_dump()
    vals: list[float] = []
    for k in _FITTED:
        v = d[k]
        vals.extend(v if isinstance(v, (tuple, list)) else [v])
    return np.log(np.asarray(vals, float))


def _unpack(theta: np.ndarray, rig: RigConfig) -> RigConfig:
    vals = list(np.exp(theta))
    upd: dict[str, object] = {}
    for k in _FITTED:
        cur = getattr(rig, k)
        if isinstance(cur, tuple):
            upd[k] = (vals.pop(0), vals.pop(0))
        else:
            upd[k] = vals.pop(0)
    return rig.model_copy(update=upd)


def fit_rig(
    model: StateSpaceModel, rig: RigConfig | None = None, f_hz: np.ndarray | None = None
) -> RigConfig:
    """Least-squares fit of the rig's lumped parameters to ``model``'s frequency response.

    The residual is the complex log-ratio (gain in nepers, phase in rad) of each of the four
    channels at ``f_hz`` (default 0.3 to 20 Hz, where the identified leak mode matters little).
    """
    rig = RigConfig() if rig is None else rig
    f_hz = np.logspace(np.log10(0.3), np.log10(20), 30) if f_hz is None else f_hz
    ref = frequency_response(model, f_hz)

    def residual(theta: np.ndarray) -> np.ndarray:
        sim = frequency_response(linear_model(_unpack(theta, rig), model.Ts), f_hz)
        e = np.log(sim / ref)
        return np.concatenate([e.real.ravel(), e.imag.ravel()])

    theta0 = _pack(rig)
    # each parameter may move by up to a factor of 10 from its physically reasoned start
    sol = scipy.optimize.least_squares(
        residual, theta0, bounds=(theta0 - np.log(10), theta0 + np.log(10)), x_scale=1.0
    )
    return _unpack(sol.x, rig)
