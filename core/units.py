"""Units used across ELPS and the conversions between them.

Stored quantities use: pressure cmH2O, time s, stage position mm, diameter µm, flow µL/min,
wall shear stress dyn/cm², voltage V. Physics inside the simulator runs in SI; these constants
convert at the boundaries.
"""

PA_PER_CMH2O = 98.0665
"""Pascal per cmH2O (conventional, 4 °C water column)."""

CMH2O_PER_PSI = 70.30696
"""cmH2O per psi, as in the original firmware."""

M3_PER_UL = 1e-9
"""Cubic metres per microlitre."""

M3_PER_MM3 = 1e-9
"""Cubic metres per cubic millimetre (1 mm³ = 1 µL)."""

M_PER_UM = 1e-6
"""Metres per micrometre."""

M_PER_MM = 1e-3
"""Metres per millimetre."""

DYN_CM2_PER_PA = 10.0
"""dyn/cm² per pascal."""

S_PER_MIN = 60.0
"""Seconds per minute."""


def m3s_to_ul_min(q_m3_s: float) -> float:
    """Convert a flow from m³/s to µL/min."""
    return q_m3_s / M3_PER_UL * S_PER_MIN


def ul_min_to_m3s(q_ul_min: float) -> float:
    """Convert a flow from µL/min to m³/s."""
    return q_ul_min * M3_PER_UL / S_PER_MIN
