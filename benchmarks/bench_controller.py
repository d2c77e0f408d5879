"""Per-tick cost of MPCController.step (MPC, Eq. 7, plus observer, Eq. 8).

The reference model resampled to the paper's 160 Hz loop, the authors' design with Hp = 5,
closed on the model itself and tracking dP = sin(2 pi 0.2 t), Pavg = 3 cmH2O. Only the step
call is timed. Run: python benchmarks/bench_controller.py [n_calls]
"""

from __future__ import annotations

import sys
import time

import numpy as np

from elps.acquisition.control.model import load_model, reference_model_path
from elps.acquisition.control.mpc import MPCController, design_authors

LOOP_TS_S = 1 / 160
HP = 5


def main(n_calls: int = 50_000) -> None:
    model = load_model(reference_model_path()).resample(LOOP_TS_S)
    gains, L = design_authors(model, Hp=HP)
    ctrl = MPCController(gains, L)
    t = np.arange(n_calls + HP + 1) * LOOP_TS_S
    refs = np.column_stack([np.sin(2 * np.pi * 0.2 * t), np.full_like(t, 3.0)])
    x = np.zeros(model.n)
    elapsed_ns = np.empty(n_calls)
    clock = time.perf_counter_ns
    for k in range(n_calls):
        y = model.C @ x
        Yd = refs[k + 1 : k + 1 + HP]
        start = clock()
        u = ctrl.step(y, Yd)
        elapsed_ns[k] = clock() - start
        x = model.G @ x + model.H @ u
    us = elapsed_ns / 1e3
    print(f"MPCController.step, Hp={HP}, n={model.n}, Ts={LOOP_TS_S * 1e3:.3f} ms, {n_calls} calls")
    print(f"{'statistic':<10} {'us':>8}")
    for name, value in (
        ("min", us.min()),
        ("median", np.median(us)),
        ("mean", us.mean()),
        ("p99", np.percentile(us, 99)),
        ("max", us.max()),
    ):
        print(f"{name:<10} {value:8.2f}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 50_000)
