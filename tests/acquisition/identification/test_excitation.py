"""Specifications of the identification input signals (acquisition/identification/excitation.py)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
import scipy.signal

from elps.acquisition.identification.excitation import hold_samples, multisine, prbs, random_binary
from elps.errors import InputError

TS = 1.0 / 300.0  # the paper's sampling: 300 Hz


def test_random_binary_levels_hold_and_shape():
    u = random_binary(4500, 0.6, 30.0, TS, rng=0, n_inputs=2)
    assert u.shape == (4500, 2)
    assert set(np.unique(u)) == {-0.6, 0.6}
    assert hold_samples(30.0, TS) == 5  # band 30 / 150 = 0.2 of Nyquist -> ceil(1 / 0.2)
    blocks = u.reshape(900, 5, 2)
    assert np.all(blocks == blocks[:, :1])  # constant within each hold of 5 samples
    switches = np.flatnonzero(np.diff(u[:, 0]))
    assert np.all((switches + 1) % 5 == 0)  # switching only on the hold grid
    assert abs(np.mean(u[:, 0] * u[:, 1])) < 0.05 * 0.36  # independent channels


def test_random_binary_reproducible_by_seed():
    a = random_binary(1000, 1.0, 30.0, TS, rng=3, n_inputs=2)
    assert np.array_equal(a, random_binary(1000, 1.0, 30.0, TS, rng=3, n_inputs=2))
    assert not np.array_equal(a, random_binary(1000, 1.0, 30.0, TS, rng=4, n_inputs=2))
    gen = np.random.default_rng(3)
    assert np.array_equal(a, random_binary(1000, 1.0, 30.0, TS, rng=gen, n_inputs=2))


def test_random_binary_power_lies_in_the_band_as_the_hold_predicts():
    """A random level held L samples has the Fejér spectrum |sin(π f L) / sin(π f)|² / L; the
    fraction of its power below the band edge 1 / (2 L) cycles per sample is computed here by
    quadrature and compared with Welch's estimate of the generated signal."""
    L = hold_samples(30.0, TS)
    fejer = lambda f: np.sin(np.pi * f * L) ** 2 / np.sin(np.pi * f) ** 2 / L  # noqa: E731
    expected = 2.0 * scipy.integrate.quad(fejer, 1e-12, 1.0 / (2 * L))[0]
    assert expected == pytest.approx(0.780, abs=1e-3)
    u = random_binary(200_000, 0.6, 30.0, TS, rng=1)[:, 0]
    f, P = scipy.signal.welch(u, fs=1 / TS, nperseg=1000)
    band = f <= 30.0
    measured = np.trapezoid(P[band], f[band]) / np.trapezoid(P, f)
    assert measured == pytest.approx(expected, abs=0.01)
    white = random_binary(200_000, 0.6, 150.0, TS, rng=1)[:, 0]  # band = Nyquist: no hold
    f, P = scipy.signal.welch(white, fs=1 / TS, nperseg=1000)
    assert np.trapezoid(P[f <= 30.0], f[f <= 30.0]) / np.trapezoid(P, f) == pytest.approx(
        0.2, abs=0.01
    )


def test_prbs_is_a_maximum_length_sequence():
    u = prbs(31, 1.0, 150.0, TS, nbits=5)[:, 0]  # one period, no hold
    assert set(np.unique(u)) == {-1.0, 1.0}
    circular = np.array([np.mean(u * np.roll(u, k)) for k in range(31)])
    assert circular[0] == pytest.approx(1.0)
    assert np.allclose(circular[1:], -1.0 / 31)  # flat spectrum
    two = prbs(31, 1.0, 150.0, TS, n_inputs=2, nbits=5)
    assert np.mean(two[:, 0] * two[:, 1]) == pytest.approx(-1.0 / 31)  # shifted copies
    held = prbs(1000, 0.6, 30.0, TS, nbits=5)[:, 0]
    assert np.array_equal(held[:155], held[155:310])  # period (2^5 - 1) chips x hold 5
    assert np.array_equal(held[:155:5], 0.6 * u)


def test_prbs_default_register_covers_the_record():
    u = prbs(4500, 0.6, 30.0, TS)  # 900 chips -> 10 bits (period 1023)
    ref = scipy.signal.max_len_seq(10)[0] * 1.2 - 0.6
    assert np.array_equal(u[::5, 0], ref[:900])


def test_multisine_spectrum_peak_and_crest_factor():
    u = multisine(1000, 1.0, 10.0, 0.01, n_inputs=2)  # f0 = 0.1 Hz: harmonics 1..100
    assert np.allclose(np.max(np.abs(u), axis=0), 1.0)
    X = np.abs(np.fft.rfft(u, axis=0))
    for j, harmonics in enumerate((np.arange(1, 101, 2), np.arange(2, 101, 2))):
        assert np.allclose(X[harmonics, j], X[harmonics[0], j])  # flat amplitude
        others = np.setdiff1d(np.arange(X.shape[0]), harmonics)
        assert np.all(X[others, j] < 1e-9 * X[harmonics[0], j])  # nothing else, none >10 Hz
    crest = np.max(np.abs(u), axis=0) / u.std(axis=0)
    assert np.all(crest < 1.8)  # Schroeder phases; all-zero phases give sqrt(2 * 50) = 10
    zero_phase = np.fft.irfft(np.isin(np.arange(501), np.arange(1, 101, 2)).astype(float), 1000)
    assert np.max(np.abs(zero_phase)) / zero_phase.std() == pytest.approx(10.0, rel=0.01)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: random_binary(100, 0.0, 30.0, TS), "amplitude must be"),
        (lambda: random_binary(100, 0.6, 200.0, TS), r"band_hz must be in \(0, 150\] Hz"),
        (lambda: random_binary(100, 0.6, 30.0, 0.0), "sample time Ts must be"),
        (lambda: random_binary(0, 0.6, 30.0, TS), "n_samples must be"),
        (lambda: prbs(100, 0.6, 30.0, TS, nbits=40), r"nbits must be an integer in \[2, 32\]"),
        (lambda: multisine(10, 1.0, 1.0, TS, n_inputs=2), "need at least one per input"),
    ],
)
def test_bad_arguments(call, match):
    with pytest.raises(InputError, match=match):
        call()
