"""How closely the simulated rig matches the authors' identified model.

Prints the +-0.1 V differential step (dP at 0.1 s and 1 s) of both, and the frequency
response of the differential (u1 = -u2) and common (u1 = u2) inputs from 0.1 to 20 Hz:
gain of each in cmH2O/V and the simulator's gain (dB) and phase (deg) relative to the model.
Also refits the rig (``fit_rig``) to show the shipped defaults are its rounded result.

    python benchmarks/bench_calibration.py
"""

from __future__ import annotations

import numpy as np

from elps.acquisition.config import RigConfig, VesselConfig
from elps.acquisition.control.model import load_model, reference_model_path
from elps.acquisition.sim.calibration import fit_rig, frequency_response
from elps.acquisition.sim.rig import linear_model
from elps.acquisition.sim.vessel import poiseuille_resistance


def main() -> None:
    ref = load_model(reference_model_path())
    cfg = RigConfig()
    v = VesselConfig()
    r_vessel = poiseuille_resistance(
        v.passive_diameter_um * (1 - v.tone_fraction), v.length_mm, cfg.viscosity_Pa_s
    )
    sim = linear_model(cfg, ref.Ts, r_vessel)
    print("Differential step u1 = +0.1 V, u2 = -0.1 V: dP (cmH2O)")
    print("| t | reference model | simulated rig | difference |")
    print("|---|---|---|---|")
    _, y_ref = ref.step([0.1, -0.1], 1.0)
    _, y_sim = sim.step([0.1, -0.1], 1.0)
    for t in (0.1, 0.3, 1.0):
        k = int(round(t / ref.Ts))
        print(
            f"| {t} s | {y_ref[k, 0]:.3f} | {y_sim[k, 0]:.3f} | "
            f"{100 * (y_sim[k, 0] / y_ref[k, 0] - 1):+.1f} % |"
        )
    f = np.array([0.1, 0.2, 0.5, 1, 2, 5, 10, 18, 20])
    r, s = frequency_response(ref, f), frequency_response(sim, f)
    print("\nFrequency response: differential input -> dP, common input -> Pavg")
    print("| f (Hz) | diff->dP ref | sim | dB | dphase | common->Pavg ref | sim | dB | dphase |")
    print("|---|---|---|---|---|---|---|---|---|")
    for i, fi in enumerate(f):
        d_ref = (r[0, 0, i] - r[0, 1, i]) / 2
        d_sim = (s[0, 0, i] - s[0, 1, i]) / 2
        c_ref = (r[1, 0, i] + r[1, 1, i]) / 2
        c_sim = (s[1, 0, i] + s[1, 1, i]) / 2
        cells = []
        for a, b in ((d_ref, d_sim), (c_ref, c_sim)):
            cells += [
                f"{2 * abs(a):.2f}",
                f"{2 * abs(b):.2f}",
                f"{20 * np.log10(abs(b / a)):+.2f}",
                f"{np.degrees(np.angle(b / a)):+.1f}",
            ]
        print(f"| {fi:g} | " + " | ".join(cells) + " |")
    fitted = fit_rig(ref)
    print("\nRefit of the lumped parameters (fit_rig) vs shipped defaults:")
    for name in (
        "servo_time_constant_s",
        "side_compliance_m3_per_Pa",
        "tubing_inertance_Pa_s2_per_m3",
        "tubing_resistance_Pa_s_per_m3",
        "pipette_resistance_Pa_s_per_m3",
    ):
        print(
            f"- {name}: fitted {np.round(getattr(fitted, name), 15)}, default {getattr(cfg, name)}"
        )


if __name__ == "__main__":
    main()
