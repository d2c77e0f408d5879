"""The offset-free law in C (control.offset_free_c): compiled with gcc, it gives the Python
controller's commands within 1e-9 V."""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from elps.acquisition.control.model import load_model, reference_model_path
from elps.acquisition.control.mpc import (
    AUTHORS_KALMAN_QN,
    AUTHORS_KALMAN_RN,
    MovingAverage,
    authors_weights,
)
from elps.acquisition.control.offset_free import (
    DEFAULT_FILTER_SAMPLES,
    OffsetFreeMPC,
    design_offset_free,
)
from elps.acquisition.control.offset_free_c import write_c_reference

HP = 5
DRIVER = r"""
#include <stdio.h>
#include "elps_offset_free.h"
/* stdin: n_ticks, y0 (P), then per tick y (P) and Yd (HP*P); stdout: u (M) per tick */
int main(void)
{
    int n;
    elps_real xa[NA], y[P], Yd[HP * P], u[M];
    if (scanf("%d", &n) != 1) return 1;
    for (int j = 0; j < P; j++) if (scanf("%lf", &y[j]) != 1) return 1;
    elps_offset_free_init(xa, y);
    for (int k = 0; k < n; k++) {
        for (int j = 0; j < P; j++) if (scanf("%lf", &y[j]) != 1) return 1;
        for (int j = 0; j < HP * P; j++) if (scanf("%lf", &Yd[j]) != 1) return 1;
        elps_offset_free_step(xa, y, Yd, u);
        for (int j = 0; j < M; j++) printf("%.17g%c", u[j], j + 1 < M ? ' ' : '\n');
    }
    return 0;
}
"""


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_c_reference_tick_matches_the_python_controller(tmp_path):
    """A closed loop on the authors' model with an unmodelled drive offset, a sine in dP and
    a drive pushed into its clamp (u_limit 0.2 V), the outputs through the firmware's 7-tick
    moving average that the observer models: the C tick's u equals Python's within 1e-9 V at
    every one of 800 ticks."""
    model = load_model(reference_model_path()).resample(1 / 160)
    Q, R = authors_weights(HP)
    design = design_offset_free(
        model,
        HP,
        Q,
        R,
        AUTHORS_KALMAN_QN,
        AUTHORS_KALMAN_RN,
        filter_samples=DEFAULT_FILTER_SAMPLES,
    )
    write_c_reference(design, tmp_path, u_limit_V=0.2, comment="test")
    (tmp_path / "driver.c").write_text(DRIVER)
    exe = tmp_path / "tick"
    subprocess.run(
        ["gcc", "-std=c99", "-O2", "-Wall", "-Werror", "-o", str(exe),
         str(tmp_path / "driver.c"), str(tmp_path / "elps_offset_free.c"), "-I", str(tmp_path)],
        check=True,
    )  # fmt: skip
    ctrl = OffsetFreeMPC(design, u_limit_V=0.2)
    n = 800
    t = np.arange(n + HP + 1) / 160
    refs = np.column_stack([2 * np.sin(2 * np.pi * 1.0 * t), np.full_like(t, 3.0)])
    x = np.zeros(model.n)
    y0 = model.C @ x
    ma = MovingAverage(DEFAULT_FILTER_SAMPLES, 2)
    ma.fill(y0)
    ctrl.initialize(y0)
    lines = [str(n), " ".join(f"{v:.17g}" for v in y0)]
    expected = np.empty((n, 2))
    for k in range(n):
        y = ma(model.C @ x)
        Yd = refs[k + 1 : k + 1 + HP]
        expected[k] = ctrl.step(y, Yd)
        lines.append(" ".join(f"{v:.17g}" for v in np.concatenate([y, Yd.ravel()])))
        x = model.G @ x + model.H @ (expected[k] + np.array([0.02, -0.01]))
    out = subprocess.run(
        [str(exe)], input="\n".join(lines), capture_output=True, text=True, check=True
    ).stdout
    got = np.array([[float(v) for v in line.split()] for line in out.splitlines()])
    assert got.shape == (n, 2)
    assert np.abs(expected).max() == pytest.approx(0.2)  # the clamp was reached
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
