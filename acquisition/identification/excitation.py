"""Excitation signals for system identification.

The paper identified the rig from a random binary input of ±0.6 V on each servo drive,
band-limited to 30 Hz, sampled at 300 Hz (MATLAB ``idinput(N, 'rbs', [0 B], [-0.6 0.6])``
with B = 30 / 150 = 0.2 of the Nyquist frequency). Every generator returns an (N, n_inputs)
array in the unit of ``amplitude`` (V for the rig's drives), one row per sample of ``Ts`` s.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.signal

from elps.errors import InputError


def band_fraction(band_hz: float, Ts: float) -> float:
    """The band's upper edge as a fraction of the Nyquist frequency 1 / (2 Ts), in (0, 1]."""
    if not (np.isfinite(Ts) and Ts > 0):
        raise InputError(f"sample time Ts must be a finite number > 0 s, got {Ts!r}")
    fraction = 2.0 * band_hz * Ts
    if not (np.isfinite(fraction) and 0 < fraction <= 1 + 1e-12):
        raise InputError(
            f"band_hz must be in (0, {0.5 / Ts:g}] Hz (the Nyquist frequency at Ts = {Ts:g} s), "
            f"got {band_hz!r}"
        )
    return min(fraction, 1.0)


def hold_samples(band_hz: float, Ts: float) -> int:
    """Samples each level is held for a band edge of ``band_hz``: ceil(1 / band fraction)."""
    return max(1, math.ceil(1.0 / band_fraction(band_hz, Ts) - 1e-9))


def random_binary(
    n_samples: int,
    amplitude: float,
    band_hz: float,
    Ts: float,
    rng: np.random.Generator | int | None = None,
    n_inputs: int = 1,
) -> np.ndarray:
    """Band-limited random binary signal (RBS), independent on each input.

    Each input holds a random level, +amplitude or -amplitude with equal probability, for
    ``hold_samples(band_hz, Ts)`` samples at a time (for the paper: 30 Hz at 300 Hz, a hold of
    5 samples). Most of the power then lies below ``band_hz`` (the spectrum is sinc² with its
    first null at 1 / (hold Ts)). Unlike MATLAB's ``idinput`` (the sign of filtered noise),
    switching happens only on the hold grid.

    Parameters
    ----------
    n_samples : number of samples N.
    amplitude : level (e.g. V); the signal takes the values ±amplitude.
    band_hz : upper band edge in Hz, at most the Nyquist frequency 1 / (2 Ts).
    Ts : sample time in s.
    rng : numpy Generator or seed; the same seed gives the same signal.
    n_inputs : number of independent channels.

    Returns
    -------
    (n_samples, n_inputs) array.
    """
    _check_common(n_samples, amplitude, n_inputs)
    hold = hold_samples(band_hz, Ts)
    rng = np.random.default_rng(rng)
    n_levels = -(-n_samples // hold)
    levels = rng.choice([-amplitude, amplitude], size=(n_levels, n_inputs))
    return np.repeat(levels, hold, axis=0)[:n_samples]


def prbs(
    n_samples: int,
    amplitude: float,
    band_hz: float,
    Ts: float,
    n_inputs: int = 1,
    nbits: int | None = None,
) -> np.ndarray:
    """Pseudo-random binary sequence: a maximum-length sequence (``scipy.signal.max_len_seq``).

    The sequence of period 2**nbits - 1 chips takes ±amplitude, each chip held for
    ``hold_samples(band_hz, Ts)`` samples. Over one period its circular autocorrelation is
    flat (-1 / period off the peak), so its spectrum is flat up to the hold's sinc² roll-off.
    Input j is the same sequence circularly shifted by j * period // n_inputs chips, which
    makes the inputs nearly uncorrelated. Deterministic.

    Parameters
    ----------
    n_samples, amplitude, band_hz, Ts, n_inputs : as for ``random_binary``.
    nbits : register length; by default the smallest (>= 2) whose period covers n_samples.

    Returns
    -------
    (n_samples, n_inputs) array, periodic with (2**nbits - 1) * hold samples.
    """
    _check_common(n_samples, amplitude, n_inputs)
    hold = hold_samples(band_hz, Ts)
    if nbits is None:
        nbits = max(2, math.ceil(math.log2(-(-n_samples // hold) + 1)))
    if int(nbits) != nbits or not 2 <= nbits <= 32:
        raise InputError(f"nbits must be an integer in [2, 32], got {nbits!r}")
    seq = scipy.signal.max_len_seq(int(nbits))[0].astype(float) * 2.0 - 1.0
    period = seq.size
    if n_inputs > period:
        raise InputError(f"n_inputs {n_inputs} exceeds the sequence period {period}; raise nbits")
    chips = np.column_stack([np.roll(seq, -(j * period // n_inputs)) for j in range(n_inputs)])
    reps = -(-n_samples // (period * hold))
    return amplitude * np.tile(np.repeat(chips, hold, axis=0), (reps, 1))[:n_samples]


def multisine(
    n_samples: int,
    amplitude: float,
    band_hz: float,
    Ts: float,
    n_inputs: int = 1,
) -> np.ndarray:
    """Multisine with Schroeder phases, one period over the record, peak ``amplitude``.

    The harmonics of f0 = 1 / (n_samples Ts) in (0, band_hz] are shared out among the inputs
    in turn (input j gets harmonics j + 1, j + 1 + n_inputs, ...), so the inputs are
    orthogonal over the record. On each input its L harmonics have equal amplitude and the
    Schroeder phases φ_l = -π l (l - 1) / L (Schroeder 1970), which keep the crest factor low;
    the sum is scaled to a peak of ``amplitude``. Deterministic.

    Parameters
    ----------
    n_samples, amplitude, band_hz, Ts, n_inputs : as for ``random_binary``.

    Returns
    -------
    (n_samples, n_inputs) array.
    """
    _check_common(n_samples, amplitude, n_inputs)
    band_fraction(band_hz, Ts)
    n_harmonics = min(int(math.floor(band_hz * n_samples * Ts + 1e-9)), (n_samples - 1) // 2)
    if n_harmonics < n_inputs:
        raise InputError(
            f"band_hz {band_hz} Hz holds {n_harmonics} harmonic(s) of 1 / ({n_samples} x {Ts} s) "
            f"= {1 / (n_samples * Ts):.4g} Hz; need at least one per input ({n_inputs}): "
            "use a longer record or a wider band"
        )
    out = np.empty((n_samples, n_inputs))
    for j in range(n_inputs):
        k = np.arange(j + 1, n_harmonics + 1, n_inputs)
        ell = np.arange(1, k.size + 1)
        spectrum = np.zeros(n_samples // 2 + 1, complex)
        spectrum[k] = np.exp(-1j * np.pi * ell * (ell - 1) / k.size)
        signal = np.fft.irfft(spectrum, n_samples)
        out[:, j] = amplitude * signal / np.max(np.abs(signal))
    return out


def _check_common(n_samples: int, amplitude: float, n_inputs: int) -> None:
    if int(n_samples) != n_samples or n_samples < 1:
        raise InputError(f"n_samples must be an integer >= 1, got {n_samples!r}")
    if not (np.isfinite(amplitude) and amplitude > 0):
        raise InputError(f"amplitude must be a finite number > 0, got {amplitude!r}")
    if int(n_inputs) != n_inputs or n_inputs < 1:
        raise InputError(f"n_inputs must be an integer >= 1, got {n_inputs!r}")
