"""A family of contraction traces on drifting and stepping diastolic baselines, written
independently of the simulator (its own contraction shape, baseline and noise), whose every
contraction relaxes to a plateau before the next onset: the truth for the completeness rule
of ``elps.metrics.contractions`` (tests/metrics and benchmarks/bench_metrics.py use it).

- Baseline: D0 (150-700 um) drifting by 10-20 % of D0 over the trace, falling or rising,
  linearly or along an exponential approach (an in-vivo diameter settling), plus, for the
  "steps" kind, one to three fast steps of 2-6 % of D0 (a smooth 0.3-s transition) in the
  middle of long diastolic rests.
- Contractions: diameter B(t) (1 - f a(t)), f 8-30 % (and at least 8 noise sigmas of depth),
  a(t) a smoothstep fall over tc (0.4-1.2 s) and a relaxation (1 - x)^3 (1 + 3x) over tr
  (1-4 s), which reaches its plateau with zero slope and curvature; rests of 1.5-8 s.
- Noise: white, sigma 1-3 um; 30 fps.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

FPS = 30.0
KINDS = ("falling", "rising", "steps")


def _fall(x: np.ndarray) -> np.ndarray:
    return x * x * (3 - 2 * x)


def _relax(x: np.ndarray) -> np.ndarray:
    return (1 - x) ** 3 * (1 + 3 * x)


def relaxed_90_fraction() -> float:
    """x in (0, 1) where the relaxation shape has recovered 90 % (a(x) = 0.1)."""
    x = np.linspace(0, 1, 200001)
    return float(x[np.argmax(_relax(x) <= 0.1)])


def activation(t: np.ndarray, onset_s: float, tc_s: float, tr_s: float) -> np.ndarray:
    """Activation 0..1 of one contraction (fall over tc, relaxation over tr)."""
    x = t - onset_s
    fall = (x >= 0) & (x < tc_s)
    relax = (x >= tc_s) & (x < tc_s + tr_s)
    a = np.zeros_like(t)
    a[fall] = _fall(x[fall] / tc_s)
    a[relax] = _relax((x[relax] - tc_s) / tr_s)
    return a


def drifting_trace(
    seed: int, kind: str = "falling"
) -> tuple[np.ndarray, np.ndarray, np.ndarray, pd.DataFrame]:
    """(time s, noisy diameter um, noise-free diameter um, truth) of one trace; truth has
    one row per contraction: t_start, t_min (the activation's peak), relaxation_time (to
    90 % of the shape's recovery), depth_um, and complete (always True)."""
    if kind not in KINDS:
        raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")
    rng = np.random.default_rng([seed, KINDS.index(kind)])
    d0 = rng.uniform(150, 700)
    sigma = rng.uniform(1, 3)
    n = int(rng.integers(4, 17))
    tc = rng.uniform(0.4, 1.2, n)
    tr = rng.uniform(1.0, 4.0, n)
    rest = rng.uniform(1.5, 8.0, n)
    if kind == "steps":
        long_rests = rng.choice(n - 1, size=min(n - 1, int(rng.integers(1, 4))), replace=False)
        rest[long_rests] = rng.uniform(5.0, 8.0, long_rests.size)
    onsets = rng.uniform(2, 4) + np.concatenate(([0.0], np.cumsum((tc + tr + rest)[:-1])))
    duration = onsets[-1] + tc[-1] + tr[-1] + rest[-1]
    t = np.arange(0.0, duration, 1 / FPS)
    drift = rng.uniform(0.10, 0.20) * (1 if kind == "rising" else -1)
    if kind == "steps":
        drift *= rng.choice([-1, 1])
    u = t / duration
    shape = u if rng.uniform() < 0.5 else (1 - np.exp(-3 * u)) / (1 - np.exp(-3))
    baseline = d0 * (1 + drift * shape)
    if kind == "steps":
        for k in long_rests:
            at = onsets[k] + tc[k] + tr[k] + rest[k] / 2
            step = rng.uniform(0.02, 0.06) * rng.choice([-1, 1]) * d0
            baseline += step * _fall(np.clip((t - at) / 0.3 + 0.5, 0, 1))
    f = np.maximum(rng.uniform(0.08, 0.30, n), 8 * sigma / d0)
    squeeze = sum(f[k] * activation(t, onsets[k], tc[k], tr[k]) for k in range(n))
    clean = baseline * (1 - squeeze)
    noisy = clean + sigma * rng.standard_normal(t.size)
    truth = pd.DataFrame(
        {
            "t_start": onsets,
            "t_min": onsets + tc,
            "relaxation_time": tr * relaxed_90_fraction(),
            "depth_um": f * np.interp(onsets + tc, t, baseline),
            "complete": True,
        }
    )
    truth.attrs.update(noise_sigma_um=sigma, drift=drift, d0_um=d0)
    return t, noisy, clean, truth
