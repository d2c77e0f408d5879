"""The pressure sensors' transfer function: Honeywell HSC, +-1 psi (+-70.3 cmH2O), 14-bit
counts, 10-90 % of full scale (the physics sheet of DESIGN.md). The simulated rig encodes with
it, and the serial backends decode the firmware's counts with it.
"""

from __future__ import annotations

import numpy as np

from elps.units import CMH2O_PER_PSI

HSC_COUNTS = 16383
"""Full scale of the sensors' 14-bit output, counts."""


def hsc_counts(p_cmH2O: np.ndarray, range_psi: float = 1.0) -> np.ndarray:
    """Honeywell HSC 10-90 % transfer function: pressure (cmH2O) to 14-bit counts (clipped)."""
    psi = np.asarray(p_cmH2O, float) / CMH2O_PER_PSI
    frac = 0.1 + 0.8 * (psi + range_psi) / (2 * range_psi)
    return np.clip(np.rint(frac * HSC_COUNTS), 0, HSC_COUNTS).astype(np.int64)


def hsc_pressure(counts: np.ndarray, range_psi: float = 1.0) -> np.ndarray:
    """Inverse transfer function, as the firmware computes it: counts to cmH2O."""
    frac = np.asarray(counts, float) / HSC_COUNTS
    psi = (frac - 0.1) * (2 * range_psi) / 0.8 - range_psi
    return psi * CMH2O_PER_PSI
