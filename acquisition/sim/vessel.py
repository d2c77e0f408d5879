"""A simulated lymphatic vessel (rat thoracic duct segment) with phasic contractions.

Behaviour reproduced (DESIGN.md, physics sheet):

- A pacemaker fires contractions at ``frequency_per_min`` at Pavg = 3 cmH2O, faster with
  stretch (``frequency_per_min_per_cmH2O``) and slower with wall shear stress: the rate is
  scaled by max(0, 1 - tau_s / ``shear_inhibition_dyn_cm2``), where tau_s is the wall shear
  stress low-passed over ``shear_time_constant_s``; at or above that shear, pumping stops.
  Cycle lengths vary by 10 % (a stochastic pacemaker), so double and incomplete contractions
  occur naturally at high rates.
- Each contraction narrows the lumen by ``contraction_fraction`` (weaker when shear inhibits)
  over ``contraction_time_s`` and relaxes over ``relaxation_time_s``.
- The resting diameter follows the transmural pressure (distensibility) minus basal tone;
  shear removes tone and dilates the vessel (``shear_dilation_fraction`` at the inhibiting
  shear), which is why the mean wall shear stress levels off under a dP ramp.
- The wall's cross-sectional area is conserved, so the outer diameter follows the inner.
- With a ``conduction_velocity_mm_s``, each contraction starts at the pacemaker
  (``pacemaker_position``, a fraction of the length) and travels both ways along the vessel
  at that speed: the diameter at axial position x is the pacemaker's narrowing delayed by
  |x - x_pacemaker| / velocity, on the current resting diameter
  (:meth:`SimVessel.inner_diameter_along_um`; the simulated camera renders it). The lumped
  hydraulics keep the pacemaker's diameter (``inner_diameter_um``). Without one the whole
  vessel contracts at once, as before.

Each vessel of a cohort draws its own parameters around the configured ones (``variability``)
from its seed.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from elps.acquisition.config import VesselConfig
from elps.units import DYN_CM2_PER_PA, M_PER_MM, M_PER_UM

_CYCLE_CV = 0.1


@dataclass(frozen=True)
class VesselProperties:
    """One vessel's own parameters, drawn from the configuration and the vessel seed."""

    passive_diameter_um: float
    wall_area_um2: float
    length_mm: float
    distensibility_per_cmH2O: float
    tone_fraction: float
    contraction_fraction: float
    frequency_per_min: float
    frequency_per_min_per_cmH2O: float
    shear_inhibition_dyn_cm2: float
    shear_dilation_fraction: float
    shear_time_constant_s: float
    contraction_time_s: float
    relaxation_time_s: float
    conduction_velocity_mm_s: float = math.inf
    pacemaker_position: float = 0.5


def draw_vessel(cfg: VesselConfig, rng: np.random.Generator) -> VesselProperties:
    """Draw one vessel of a cohort: each main parameter scaled by (1 + variability * N(0, 1)).

    With a conduction velocity, the velocity (spread the same way) and, unless configured,
    the pacemaker position (uniform along the vessel) come from a generator spawned from
    ``rng``, which leaves ``rng``'s own stream, and so every other draw, as it was.
    """

    def spread(value: float) -> float:
        return float(value * max(0.3, 1 + cfg.variability * rng.standard_normal()))

    d0 = spread(cfg.passive_diameter_um)
    wall = cfg.wall_thickness_um
    wave: dict[str, float] = {}
    if cfg.conduction_velocity_mm_s is not None:
        own = rng.spawn(1)[0]
        wave["conduction_velocity_mm_s"] = float(
            cfg.conduction_velocity_mm_s * max(0.3, 1 + cfg.variability * own.standard_normal())
        )
        position = cfg.pacemaker_position
        wave["pacemaker_position"] = float(own.uniform(0, 1) if position is None else position)
    return VesselProperties(
        passive_diameter_um=d0,
        wall_area_um2=float(np.pi / 4 * ((d0 + 2 * wall) ** 2 - d0**2)),
        length_mm=cfg.length_mm,
        distensibility_per_cmH2O=cfg.distensibility_per_cmH2O,
        tone_fraction=cfg.tone_fraction,
        contraction_fraction=min(0.6, spread(cfg.contraction_fraction)),
        frequency_per_min=spread(cfg.frequency_per_min),
        frequency_per_min_per_cmH2O=cfg.frequency_per_min_per_cmH2O,
        shear_inhibition_dyn_cm2=spread(cfg.shear_inhibition_dyn_cm2),
        shear_dilation_fraction=spread(cfg.shear_dilation_fraction),
        shear_time_constant_s=cfg.shear_time_constant_s,
        contraction_time_s=spread(cfg.contraction_time_s),
        relaxation_time_s=spread(cfg.relaxation_time_s),
        **wave,
    )


def poiseuille_resistance(diameter_um: float, length_mm: float, viscosity_Pa_s: float) -> float:
    """Hydraulic resistance 128 mu L / (pi D^4) of a tube, Pa s / m^3."""
    d = diameter_um * M_PER_UM
    return 128 * viscosity_Pa_s * length_mm * M_PER_MM / (math.pi * d**4)


def wall_shear_stress_dyn_cm2(flow_m3_s: float, diameter_um: float, viscosity_Pa_s: float) -> float:
    """Poiseuille wall shear stress 32 mu Q / (pi D^3) (Eq. 11), dyn/cm^2."""
    d = diameter_um * M_PER_UM
    return 32 * viscosity_Pa_s * flow_m3_s / (math.pi * d**3) * DYN_CM2_PER_PA


class SimVessel:
    """The vessel's state, advanced one tick at a time by ``step``."""

    def __init__(
        self, props: VesselProperties, rng: np.random.Generator, viscosity_Pa_s: float
    ) -> None:
        self.props = props
        self.rng = rng
        self.viscosity_Pa_s = viscosity_Pa_s
        self.phase = rng.uniform(0, 1)
        self._threshold = self._next_threshold()
        self.shear_dyn_cm2 = 0.0
        self._since_trigger_s = np.inf
        self._activation_start = 0.0
        self._amplitude = 0.0
        self.activation = 0.0
        self.contraction_count = 0
        self.inner_diameter_um = self.resting_diameter_um(3.0)
        self._resting_um = self.inner_diameter_um
        self.time_s = 0.0
        # the pacemaker's narrowing over the longest delay along the vessel (travelling wave)
        self._history: deque[tuple[float, float]] = deque()

    def _next_threshold(self) -> float:
        return float(max(0.5, 1 + _CYCLE_CV * self.rng.standard_normal()))

    def resting_diameter_um(self, Pavg_cmH2O: float) -> float:
        """Diameter between contractions at this transmural pressure and current shear."""
        p = self.props
        stretch = max(0.5, 1 + p.distensibility_per_cmH2O * (Pavg_cmH2O - 3.0))
        dilation = p.shear_dilation_fraction * min(
            2.0, self.shear_dyn_cm2 / p.shear_inhibition_dyn_cm2
        )
        return p.passive_diameter_um * stretch * (1 - p.tone_fraction + dilation)

    def shear_factor(self) -> float:
        """Fraction of the unstimulated pacemaker rate left by the current shear (0..1)."""
        return min(1.0, max(0.0, 1 - self.shear_dyn_cm2 / self.props.shear_inhibition_dyn_cm2))

    def frequency_per_min(self, Pavg_cmH2O: float) -> float:
        """Current pacemaker rate (contractions per minute)."""
        p = self.props
        f = p.frequency_per_min + p.frequency_per_min_per_cmH2O * (Pavg_cmH2O - 3.0)
        return max(0.0, f) * self.shear_factor()

    def _activation(self) -> float:
        p, t = self.props, self._since_trigger_s
        a0 = self._activation_start
        if t < p.contraction_time_s:
            return a0 + (1 - a0) * math.sin(math.pi / 2 * t / p.contraction_time_s) ** 2
        t -= p.contraction_time_s
        if t < p.relaxation_time_s:
            return math.cos(math.pi / 2 * t / p.relaxation_time_s) ** 2
        return 0.0

    def outer_diameter_um(self) -> float:
        """Outer diameter (µm) from the inner, conserving the wall's cross-sectional area."""
        return math.sqrt(self.inner_diameter_um**2 + 4 * self.props.wall_area_um2 / math.pi)

    def volume_m3(self) -> float:
        """Luminal volume (m^3), a cylinder of the vessel's length."""
        d = self.inner_diameter_um * M_PER_UM
        return math.pi / 4 * d**2 * self.props.length_mm * M_PER_MM

    def resistance_Pa_s_per_m3(self) -> float:
        """The vessel's own Poiseuille resistance at its current diameter."""
        return poiseuille_resistance(
            self.inner_diameter_um, self.props.length_mm, self.viscosity_Pa_s
        )

    def step(self, dt_s: float, Pavg_cmH2O: float, flow_m3_s: float) -> None:
        """Advance by ``dt_s`` under transmural pressure ``Pavg_cmH2O`` and luminal flow."""
        p = self.props
        tau = abs(wall_shear_stress_dyn_cm2(flow_m3_s, self.inner_diameter_um, self.viscosity_Pa_s))
        self.shear_dyn_cm2 += (tau - self.shear_dyn_cm2) * (
            1 - math.exp(-dt_s / p.shear_time_constant_s)
        )
        self.phase += self.frequency_per_min(Pavg_cmH2O) / 60.0 * dt_s
        self._since_trigger_s += dt_s
        refractory = self._since_trigger_s < p.contraction_time_s
        if self.phase >= self._threshold and not refractory:
            self.phase = 0.0
            self._threshold = self._next_threshold()
            self._activation_start = self.activation
            self._since_trigger_s = 0.0
            self._amplitude = p.contraction_fraction * math.sqrt(self.shear_factor())
            self.contraction_count += 1
        self.activation = self._activation() if self._since_trigger_s < math.inf else 0.0
        self._resting_um = self.resting_diameter_um(Pavg_cmH2O)
        self.inner_diameter_um = self._resting_um * (1 - self._amplitude * self.activation)
        self.time_s += dt_s
        if math.isfinite(p.conduction_velocity_mm_s):
            self._history.append((self.time_s, self._amplitude * self.activation))
            horizon = p.length_mm / p.conduction_velocity_mm_s + 2 * dt_s
            while self._history[0][0] < self.time_s - horizon:
                self._history.popleft()

    def inner_diameter_along_um(
        self, position_mm: np.ndarray, t_s: float | None = None
    ) -> np.ndarray:
        """Inner diameter (µm) at axial positions (mm from the x = 0 end, clipped to the
        vessel): the pacemaker's narrowing delayed by the conduction from it. ``t_s``: the
        time (s; default now), at most one tick back (a camera exposure within the last
        tick), on the current resting diameter."""
        p = self.props
        x = np.clip(np.asarray(position_mm, dtype=float), 0.0, p.length_mm)
        if not self._history:
            return np.full(x.shape, self.inner_diameter_um)
        t = self.time_s if t_s is None else t_s
        delay = np.abs(x - p.pacemaker_position * p.length_mm) / p.conduction_velocity_mm_s
        times, squeeze = np.array(self._history).T
        return self._resting_um * (1 - np.interp(t - delay, times, squeeze))

    def outer_diameter_along_um(
        self, position_mm: np.ndarray, t_s: float | None = None
    ) -> np.ndarray:
        """Outer diameter (µm) at axial positions (and time ``t_s``), conserving the wall's
        area."""
        inner = self.inner_diameter_along_um(position_mm, t_s)
        return np.sqrt(inner**2 + 4 * self.props.wall_area_um2 / math.pi)
