"""Per-tick cost of the control laws' ``step`` (law plus observer update).

The reference model resampled to the paper's 160 Hz loop, the authors' design with Hp = 5
(and the offset-free law built from it, ``control.kinds.build_controller``), closed on the
model itself through the loop's moving average of the outputs
(``controller.moving_average_samples``, which the offset-free observer models) and tracking
dP = sin(2 pi 0.2 t), Pavg = 3 cmH2O. Only the step call is timed.

    python benchmarks/bench_controller.py [n_calls] [--kinds paper offset_free]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from elps.acquisition.config import ControllerConfig
from elps.acquisition.control.design import design
from elps.acquisition.control.kinds import KINDS, build_controller
from elps.acquisition.control.model import load_model, reference_model_path
from elps.acquisition.control.mpc import MovingAverage

LOOP_RATE_HZ = 160.0
HP = 5


def time_steps(kind: str, n_calls: int) -> np.ndarray:
    """Wall time of each of ``n_calls`` step calls of ``kind`` (us)."""
    model = load_model(reference_model_path())
    paper = design(model, rate_hz=LOOP_RATE_HZ, Hp=HP)
    plant = paper.model
    cfg = ControllerConfig(kind=kind)
    ctrl = build_controller(kind, paper, cfg)
    ma = MovingAverage(cfg.moving_average_samples, plant.p)
    t = np.arange(n_calls + HP + 1) / LOOP_RATE_HZ
    refs = np.column_stack([np.sin(2 * np.pi * 0.2 * t), np.full_like(t, 3.0)])
    x = np.zeros(plant.n)
    ma.fill(plant.C @ x)
    ctrl.initialize(plant.C @ x)
    elapsed_ns = np.empty(n_calls)
    clock = time.perf_counter_ns
    for k in range(n_calls):
        y = ma(plant.C @ x)
        Yd = refs[k + 1 : k + 1 + HP]
        start = clock()
        u = ctrl.step(y, Yd)
        elapsed_ns[k] = clock() - start
        x = plant.G @ x + plant.H @ u
    return elapsed_ns / 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("n_calls", nargs="?", type=int, default=50_000)
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    args = parser.parse_args()
    print(f"step(), Hp={HP}, {LOOP_RATE_HZ:g} Hz, authors' model, {args.n_calls} calls (us)")
    print("| kind | min | median | mean | p99 | max |")
    print("|---|---|---|---|---|---|")
    for kind in args.kinds:
        us = time_steps(kind, args.n_calls)
        stats = (us.min(), np.median(us), us.mean(), np.percentile(us, 99), us.max())
        print(f"| {kind} | " + " | ".join(f"{v:.2f}" for v in stats) + " |", flush=True)


if __name__ == "__main__":
    main()
