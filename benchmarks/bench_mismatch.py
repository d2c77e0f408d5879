"""Control on a rig that differs from its model: the mismatch table and the acceptance figures.

Every run uses the authors' identified model (``controller.model: reference``, the default on
hardware) on the simulated rig, without the camera.

``table`` (default): a short protocol (``SHORT_STAGES``, 30 s: a constant, a step in dP, a
sine in Pavg) on the nominal rig and on rigs changed one way at a time (``MISMATCHES``: servo
gains +-30 %, side compliances +-50 %, leak resistance / 10, sensor offsets of 0.2 cmH2O, one
tick of command delay the controller does not know of), for each control law: ``paper``,
``offset_free``, ``constrained`` (default limits) and a decoupled PI loop per channel (dP from
the differential drive, Pavg from the common one) tuned as a lab would, with the SIMC rules
from step tests of the model (``pi_tuning``). Each cell: RMS of the true dP and Pavg minus
their references after the first second, and their mean over the last 4 s of the constant
stage (the bias), cmH2O; the largest drive voltage of all runs is printed. A sensor offset
is not seen by any feedback law (each drives the measured value to the reference), so in
those columns the true error of an exact regulator is the offset; the last rows (``ZEROED``)
are the same rigs with the protocol's zeroing step on, the remedy on a rig, and print the
offsets it measured.

``acceptance``: the shipped protocols fig4, fig5, fig7 and validation (the error statistics of
``bench_tracking.tracking_errors``: RMS with and without valve transients, spike peak and
duration), the error 2 s into the quickstart's constant stage and its mean vessel flow.

    python benchmarks/bench_mismatch.py [table|acceptance|both] [--kinds paper offset_free ...]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _common import protocol_variant  # noqa: E402
from bench_tracking import tracking_errors  # noqa: E402

import elps  # noqa: E402
from elps.acquisition import session  # noqa: E402
from elps.acquisition.control.kinds import build_controller  # noqa: E402
from elps.acquisition.control.model import load_model, reference_model_path  # noqa: E402
from elps.rundir import read_metadata  # noqa: E402

SHORT_STAGES = [
    {"name": "constant", "duration_s": 8, "dP": 1, "Pavg": 3},
    {"name": "step", "duration_s": 10, "dP": {"type": "step", "before": 1, "after": 2, "at_s": 2},
     "Pavg": 3},
    {"name": "sine", "duration_s": 12, "dP": 1,
     "Pavg": {"type": "sines", "offset": 3,
              "components": [{"amplitude": 1, "frequency_hz": 0.25}]}},
]  # fmt: skip
NOMINAL = {
    "servo_gain_mm_s_per_V": [20.0, 20.0],
    "side_compliance_m3_per_Pa": [4.27e-12, 3.82e-12],
    "leak_resistance_Pa_s_per_m3": 7.0e13,
}
MISMATCHES = {
    "nominal": ({}, 0),
    "servo +30%": ({"servo_gain_mm_s_per_V": [26.0, 26.0]}, 0),
    "servo -30%": ({"servo_gain_mm_s_per_V": [14.0, 14.0]}, 0),
    "compliance +50%": ({"side_compliance_m3_per_Pa": [6.405e-12, 5.73e-12]}, 0),
    "compliance -50%": ({"side_compliance_m3_per_Pa": [2.135e-12, 1.91e-12]}, 0),
    "leak R /10": ({"leak_resistance_Pa_s_per_m3": 7.0e12}, 0),
    "offsets +0.2/+0.2": ({"sensor_offset_cmH2O": [0.2, 0.2]}, 0),
    "offsets +0.2/-0.2": ({"sensor_offset_cmH2O": [0.2, -0.2]}, 0),
    "+1 tick delay": ({}, 1),
}
#: The sensor-offset rigs again, with the protocol's zeroing step before the run
#: (``zeroing.enabled``: 2 s at 0 V with both sides open to 0 cmH2O; docs/protocols.md,
#: "Sensor zeroing"), the remedy on a rig for what no feedback law sees.
ZEROED = ("offsets +0.2/+0.2", "offsets +0.2/-0.2")
#: SIMC closed-loop time constant and the loop's effective dead time (moving average of 7
#: samples, one tick, servo), s.
PI_TAU_C_S = 0.15
PI_DEAD_TIME_S = 0.03
YS = ("dP", "Pavg")
ACCEPTANCE = ["fig4_triad", "fig5_invivo", "fig7_ramp", "validation"]


def pi_tuning(Ts: float) -> dict[str, tuple[float, float]]:
    """(Kp V/cmH2O, Ti s) per channel from step tests of the authors' model at ``Ts``.

    dP: a differential step (u1 = -u2 = 0.1 V) is first order, gain K and 63 % time tau:
    Kp = tau / (K (tau_c + theta)), Ti = min(tau, 4 (tau_c + theta)). Pavg: a common step
    (u1 = u2 = 0.1 V) integrates at slope k' at first: Kp = 1 / (k' (tau_c + theta)),
    Ti = 4 (tau_c + theta).
    """
    model = load_model(reference_model_path()).resample(Ts)
    t, y = model.step([0.1, -0.1], 5.0)
    K = y[-1, 0] / 0.1
    tau = t[np.argmax(y[:, 0] > 0.632 * y[-1, 0])]
    t, y = model.step([0.1, 0.1], 0.1)
    slope = (y[-1, 1] - y[0, 1]) / t[-1] / 0.1
    lag = PI_TAU_C_S + PI_DEAD_TIME_S
    return {"dP": (tau / (K * lag), min(tau, 4 * lag)), "Pavg": (1 / (slope * lag), 4 * lag)}


class DecoupledPI:
    """PI per channel: u1 = uc + ud, u2 = uc - ud; ud from the dP error, uc from Pavg's.

    The integrators hold while the drive is clamped (conditional integration). The loop's
    controller interface: ``gains.Hp`` (1: only the next reference), ``u_limit_V``, ``y_hat``,
    ``initialize``, ``step``.
    """

    def __init__(self, tuning: dict[str, tuple[float, float]], Ts: float, u_limit_V: float):
        self.gains = SimpleNamespace(Hp=1)
        self.u_limit_V = u_limit_V
        self._kp = np.array([tuning["dP"][0], tuning["Pavg"][0]])
        self._ki = self._kp / np.array([tuning["dP"][1], tuning["Pavg"][1]]) * Ts
        self._integral = np.zeros(2)
        self.y_hat = np.zeros(2)

    def initialize(self, y: np.ndarray) -> None:
        self._integral[:] = 0.0

    def step(self, y: np.ndarray, Yd: np.ndarray) -> np.ndarray:
        error = Yd[0] - y
        self.y_hat = y
        trial = self._integral + self._ki * error
        d, c = self._kp * error + trial
        u = np.array([c + d, c - d])
        if np.all(np.abs(u) < self.u_limit_V):
            self._integral = trial
        return np.clip(u, -self.u_limit_V, self.u_limit_V)


def run(protocol: Path, law: str, delay_ticks: int) -> Path:
    """Acquire ``protocol`` with ``law`` ('paper', 'offset_free', 'constrained' or 'pi') on a
    rig whose commands take effect ``delay_ticks`` late; the controller is not told of it."""
    out = Path(tempfile.mkdtemp(prefix="elps-mismatch-")) / "run"
    original = session.build_controller

    def unaware(kind, design, cfg, command_delay_ticks=0, *rig_and_hardware):
        if law == "pi":
            return DecoupledPI(pi_tuning(design.model.Ts), design.model.Ts, cfg.u_limit_V)
        return build_controller(kind, design, cfg, 0, *rig_and_hardware)

    session.build_controller = unaware
    try:
        session.acquire(protocol, out, progress=False, command_delay_ticks=delay_ticks or None)
    finally:
        session.build_controller = original
    return out


def variant(name: str, law: str, **changes) -> Path:
    kind = "paper" if law == "pi" else law
    return protocol_variant(
        name, camera={"enabled": False}, controller={"model": "reference", "kind": kind}, **changes
    )


U_MAX_V = [0.0]
"""The largest drive voltage (V) any run of this benchmark commanded."""


def errors(run_dir: Path) -> tuple[list[float], list[float]]:
    """RMS of the true dP, Pavg minus their references after the first second of control, and
    their mean (the bias) over the last 4 s of the first (constant) stage, cmH2O."""
    ds = elps.open_run(run_dir)
    U_MAX_V[0] = max(U_MAX_V[0], float(np.abs(ds.u1).max()), float(np.abs(ds.u2).max()))
    err = [(ds[f"true_{y}"] - ds[f"{y}_ref"]).values for y in YS]
    # a zeroed run's first tick comes after the zeroing's readings
    settled = ds.time.values > ds.time.values[0] + 1.0
    constant = np.flatnonzero(ds.stage.values == 0)[-int(4 * ds.attrs["loop_rate_hz"]) :]
    rms = [float(np.sqrt(np.mean(e[settled] ** 2))) for e in err]
    return rms, [float(e[constant].mean()) for e in err]


def table_rows() -> list[tuple[str, dict, int, dict]]:
    """(label, rig changes, command delay in ticks, zeroing section) of each row of the table:
    ``MISMATCHES``, then the ``ZEROED`` rigs with the zeroing step on."""
    rows = [(label, rig, delay, {}) for label, (rig, delay) in MISMATCHES.items()]
    zeroing = {"enabled": True}
    return rows + [(f"{label}, zeroed", *MISMATCHES[label], zeroing) for label in ZEROED]


def table(laws: list[str]) -> None:
    rows = {}
    labels = []
    for label, rig, delay, zeroing in table_rows():
        labels.append(label)
        for law in laws:
            path = variant(
                "quickstart", law, rig={**NOMINAL, **rig}, stages=SHORT_STAGES, zeroing=zeroing
            )
            run_dir = run(path, law, delay)
            rows[label, law] = errors(run_dir)
            if zeroing:
                measured = read_metadata(run_dir)["sensor_offsets_cmH2O"]
                print(f"{label}, {law}: zeroing measured offsets p1 {measured[0]:+.3f}, "
                      f"p2 {measured[1]:+.3f} cmH2O", flush=True)  # fmt: skip
    for title, which, fmt in (
        ("RMS true dP / Pavg error (cmH2O) after 1 s", 0, "{:.3f}"),
        ("bias: mean true dP / Pavg error over the last 4 s of the constant stage", 1, "{:+.3f}"),
    ):
        print(f"{title}; 30 s protocol, authors' model")
        print("| rig | " + " | ".join(laws) + " |")
        print("|---" * (len(laws) + 1) + "|")
        for label in labels:
            cells = [" / ".join(fmt.format(v) for v in rows[label, law][which]) for law in laws]
            print(f"| {label} | " + " | ".join(cells) + " |")
        print(flush=True)
    print(f"largest drive voltage commanded in the table: {U_MAX_V[0]:.3f} V")


def acceptance(laws: list[str]) -> None:
    print(
        "| protocol | law | dP RMS | Pavg RMS | dP RMS w/o transients | Pavg RMS w/o "
        "transients | valve toggles | spike peak dP / Pavg | spike > 0.1 cmH2O for |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name in ACCEPTANCE:
        for law in laws:
            e = tracking_errors(elps.open_run(run(variant(name, law), law, 0)))
            print(
                f"| {name} | {law} | {e['dP_rms']:.3f} | {e['Pavg_rms']:.3f} | "
                f"{e['dP_rms_quiet']:.3f} | {e['Pavg_rms_quiet']:.3f} | {e['toggles']} | "
                f"{e['dP_spike_peak']:.2f} / {e['Pavg_spike_peak']:.2f} | {e['spike_s']:.2f} s |",
                flush=True,
            )
    print()
    print("| quickstart, constant stage | law | mean dP error 2 s in (cmH2O) | mean Pavg error "
          "| mean vessel flow (uL/min) |")  # fmt: skip
    print("|---|---|---|---|---|")
    for law in laws:
        ds = elps.open_run(run(variant("quickstart", law), law, 0))
        t_stage = ds.time.values - float(ds.time.values[ds.stage.values == 0][0])
        mask = (ds.stage.values == 0) & (t_stage >= 2.0)
        err = [
            float((ds[f"true_{y}"] - ds[f"{y}_ref"]).values[mask].mean()) for y in ("dP", "Pavg")
        ]
        flow = float(ds.true_Q_vessel.values[mask].mean())
        print(f"| constant (dP 0, Pavg 3) | {law} | {err[0]:+.4f} | {err[1]:+.4f} | {flow:+.2f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", nargs="?", default="table", choices=["table", "acceptance", "both"])
    parser.add_argument("--kinds", nargs="+", default=["paper", "offset_free", "constrained", "pi"])
    args = parser.parse_args()
    if args.what in ("table", "both"):
        table(args.kinds)
    if args.what in ("acceptance", "both"):
        acceptance(args.kinds)


if __name__ == "__main__":
    main()
