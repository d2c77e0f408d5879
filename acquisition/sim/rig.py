"""The simulated rig: two velocity-mode stages driving glass syringes, a four-way valve, a
compliant fluid path through two pipettes and the vessel, pressure sensors, encoders, DAC and
a device clock.

Lumped hydraulics (SI inside, rig units at the boundary). For syringe i = 1, 2:

    tau_s dv_i/dt = k_i u_i - v_i                 servo lag, k_i in m/s per V
    dx_i/dt = v_i                                 stage position
    Cs dPs_i/dt = A_c v_i - q_i                   syringe + tubing compliance
    Lt dq_i/dt = Ps_i - P_side(i) - Rv q_i        tubing inertance and resistance

and for the two sides of the vessel (pressures P1, P2 at the sensors):

    C1 dP1/dt = q_to_1 - (P1 - P2)/Rp - P1/Rleak - w/2
    C2 dP2/dt = q_to_2 + (P1 - P2)/Rp - P2/Rleak - w/2

with Rp = 2 R_pipette + R_vessel the path resistance and w = dV_vessel/dt the vessel's volume
change (a contraction, w < 0, pushes fluid into both sides). The valve connects syringe 1 to
side 1 and syringe 2 to side 2 when off and swaps them when on; while it switches
(``valve_switch_time_s``) both tubing paths are closed. Cumulative leak volumes are states too,
so that volume is conserved exactly:

    A_c (x1 + x2) = C1 P1 + C2 P2 + Cs (Ps1 + Ps2) + V_leak + (V_vessel - V_vessel(0))

The linear part is discretised exactly (zero-order hold) at the tick; the vessel's volume
change and the change of its own resistance enter as inputs held over the tick.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from elps.acquisition.backend import RigReading
from elps.acquisition.config import RigConfig
from elps.acquisition.control.model import zoh
from elps.acquisition.sensors import HSC_COUNTS
from elps.units import CMH2O_PER_PSI, M_PER_MM, M_PER_UM, PA_PER_CMH2O

# State vector layout.
V1, V2, X1, X2, PS1, PS2, Q1, Q2, P1, P2, VL1, VL2 = range(12)
N_STATES = 12
# Input vector layout: commanded stage speeds (m/s), vessel volume rate w and a resistance
# correction flow c from side 1 to side 2 (both m^3/s).
N_INPUTS = 4

VALVE_OFF, VALVE_ON, VALVE_SWITCHING = 0, 1, 2
_CLOSED_VALVE_RESISTANCE_PA_S_PER_M3 = 1e16

_NOISE_BLOCK = 4096


def continuous_matrices(
    cfg: RigConfig, valve: int, path_resistance_Pa_s_per_m3: float
) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of the linear hydraulics for one valve configuration (VALVE_OFF/ON/SWITCHING)."""
    A = np.zeros((N_STATES, N_STATES))
    B = np.zeros((N_STATES, N_INPUTS))
    Ac = cfg.plunger_area_mm2 * M_PER_MM**2
    Cs = cfg.syringe_compliance_m3_per_Pa
    Lt = cfg.tubing_inertance_Pa_s2_per_m3
    Rt = cfg.tubing_resistance_Pa_s_per_m3
    if valve == VALVE_SWITCHING:
        Rt = _CLOSED_VALVE_RESISTANCE_PA_S_PER_M3
    C_side = cfg.side_compliance_m3_per_Pa
    Rp = path_resistance_Pa_s_per_m3
    Rl = cfg.leak_resistance_Pa_s_per_m3
    tau = cfg.servo_time_constant_s
    # Which side each syringe feeds; while switching the valve is closed, so pairing is moot.
    side_of = (P2, P1) if valve == VALVE_ON else (P1, P2)
    syringes = ((V1, X1, PS1, Q1, side_of[0], 0), (V2, X2, PS2, Q2, side_of[1], 1))
    for v, x, ps, q, side, i in syringes:
        A[v, v] = -1.0 / tau
        B[v, i] = 1.0 / tau
        A[x, v] = 1.0
        A[ps, v] = Ac / Cs
        A[ps, q] = -1.0 / Cs
        A[q, ps] = 1.0 / Lt
        A[q, side] = -1.0 / Lt
        A[q, q] = -Rt / Lt
        A[side, q] += 1.0 / C_side[0 if side == P1 else 1]
    for side, other, vl, C in ((P1, P2, VL1, C_side[0]), (P2, P1, VL2, C_side[1])):
        A[side, side] += -1.0 / (Rp * C) - 1.0 / (Rl * C)
        A[side, other] += 1.0 / (Rp * C)
        A[vl, side] = 1.0 / Rl
        B[side, 2] = -0.5 / C
    B[P1, 3] = -1.0 / C_side[0]
    B[P2, 3] = 1.0 / C_side[1]
    return A, B


def linear_model(cfg: RigConfig, Ts: float, vessel_resistance_Pa_s_per_m3: float = 0.0):
    """The rig's small-signal model from drive voltages [u1, u2] (V) to [dP, Pavg] (cmH2O),
    valve off, no stiction or cogging, sampled with zero-order hold at ``Ts`` s.

    Used to calibrate the rig against the authors' identified model and as the truth when
    identifying the simulated rig.
    """
    from elps.acquisition.control.model import StateSpaceModel

    Rp = 2 * cfg.pipette_resistance_Pa_s_per_m3 + vessel_resistance_Pa_s_per_m3
    A, B = continuous_matrices(cfg, VALVE_OFF, Rp)
    keep = [V1, V2, PS1, PS2, Q1, Q2, P1, P2]  # positions and leak volumes are outputs only
    A = A[np.ix_(keep, keep)]
    Bu = B[keep, :2] * (np.asarray(cfg.servo_gain_mm_s_per_V) * M_PER_MM)
    C = np.zeros((2, len(keep)))
    C[0, 6], C[0, 7] = 1 / PA_PER_CMH2O, -1 / PA_PER_CMH2O
    C[1, 6], C[1, 7] = 0.5 / PA_PER_CMH2O, 0.5 / PA_PER_CMH2O
    G, H = zoh(A, Bu, Ts)
    return StateSpaceModel(G, H, C, Ts=Ts, meta={"description": "linearised simulated rig"})


def stored_volume_m3(cfg: RigConfig, state: np.ndarray) -> float:
    """Volume held in compliances and lost to leaks (m^3), for the conservation check."""
    Cs = cfg.syringe_compliance_m3_per_Pa
    C1, C2 = cfg.side_compliance_m3_per_Pa
    return float(
        C1 * state[P1] + C2 * state[P2] + Cs * (state[PS1] + state[PS2]) + state[VL1] + state[VL2]
    )


def displaced_volume_m3(cfg: RigConfig, state: np.ndarray) -> float:
    """Volume pushed in by both plungers (m^3)."""
    return float(cfg.plunger_area_mm2 * M_PER_MM**2 * (state[X1] + state[X2]))


def leak_travel_mm(cfg: RigConfig, Pavg_cmH2O: np.ndarray, rate_hz: float) -> float:
    """Plunger travel x1 + x2 (mm) that the leaks take over a run holding ``Pavg_cmH2O`` (N,)
    at ``rate_hz``: each side leaks P / Rleak, so the pair loses 2 Pavg / Rleak (module
    equations; P1 + P2 = 2 Pavg). The valve rule does not take this drift back; measured,
    runs under flow reached the stroke limit after 14-41 mm of it."""
    volume_m3 = 2.0 * float(np.sum(Pavg_cmH2O)) * PA_PER_CMH2O / rate_hz
    area_m2 = cfg.plunger_area_mm2 * M_PER_MM**2
    return volume_m3 / cfg.leak_resistance_Pa_s_per_m3 / area_m2 / M_PER_MM


class SimRig:
    """The rig's hardware, advanced one control tick at a time.

    Parameters
    ----------
    cfg : rig parameters.
    tick_s : true (physical) tick period in s.
    vessel_resistance_Pa_s_per_m3 : nominal vessel resistance used in the exact
        discretisation; departures from it enter as the correction input.
    rng : random generator for sensor noise and clock jitter.
    """

    def __init__(
        self,
        cfg: RigConfig,
        tick_s: float,
        vessel_resistance_Pa_s_per_m3: float,
        rng: np.random.Generator,
    ) -> None:
        self.cfg = cfg
        self.tick_s = tick_s
        self.rng = rng
        self.R0 = 2 * cfg.pipette_resistance_Pa_s_per_m3 + vessel_resistance_Pa_s_per_m3
        # one tick is one product [G H] [state; inputs] on a buffer that holds both (the
        # state a view of it): a third of the cost of G state + H inputs at this size
        self._transition = {
            valve: np.hstack(zoh(*continuous_matrices(cfg, valve, self.R0), tick_s))
            for valve in (VALVE_OFF, VALVE_ON, VALVE_SWITCHING)
        }
        self._buffer = np.zeros(N_STATES + N_INPUTS)
        self._state = self._buffer[:N_STATES]
        self._inv_R0 = 1.0 / self.R0
        self._linear_servo = not (cfg.stiction_mm_s > 0 or cfg.cogging_fraction > 0)
        # constants of ``read`` and ``device_time_s``, computed as they were per tick
        r = cfg.sensor_range_psi
        self._range_psi, self._span_psi = r, 2 * r
        self._sensor_offsets = tuple(
            zip(cfg.sensor_offset_cmH2O, cfg.sensor_drift_cmH2O_per_s, strict=True)
        )
        self._counts_to_cmH2O = (
            (2 * r) / 0.8 * CMH2O_PER_PSI / HSC_COUNTS,
            0.1 * HSC_COUNTS,
            r * CMH2O_PER_PSI,
        )
        self._encoder_m = cfg.encoder_resolution_um * M_PER_UM
        self._device_clock = (cfg.device_clock_offset_s, 1 + cfg.device_clock_drift_ppm * 1e-6)
        self.valve_on = False
        self._switch_ticks_left = 0
        self._switch_ticks = int(round(cfg.valve_switch_time_s / tick_s))
        self.tick = 0
        self._k_m_s_per_V = tuple(k * M_PER_MM for k in cfg.servo_gain_mm_s_per_V)
        self._dac_step_V = 2 * cfg.dac_range_V / 2**cfg.dac_bits
        self._noise_block: list[list[float]] = []
        self._noise_next = 0

    @property
    def state(self) -> np.ndarray:
        """The state vector (``N_STATES``,), SI units, in the layout of the module constants;
        updated in place each tick (assigning copies into it)."""
        return self._state

    @state.setter
    def state(self, value: np.ndarray) -> None:
        self._state[:] = value

    def dac(self, u_V: np.ndarray) -> list[float]:
        """Voltages as the 16-bit bipolar DAC produces them (quantised, clipped to range)."""
        lim, step = self.cfg.dac_range_V, self._dac_step_V
        return [round(min(lim, max(-lim, u)) / step) * step for u in np.asarray(u_V).tolist()]

    def commanded_speed_m_s(self, u_V: Sequence[float]) -> list[float]:
        """Stage speed demand (m/s) for drive voltages, with optional stiction and cogging."""
        cfg = self.cfg
        v = [k * u for k, u in zip(self._k_m_s_per_V, u_V, strict=True)]
        if cfg.stiction_mm_s > 0:
            v = [0.0 if abs(vi) < cfg.stiction_mm_s * M_PER_MM else vi for vi in v]
        if cfg.cogging_fraction > 0:
            x_mm = (self.state[X1] / M_PER_MM, self.state[X2] / M_PER_MM)
            v = [
                vi * (1 + cfg.cogging_fraction * math.sin(2 * math.pi * x / cfg.cogging_pitch_mm))
                for vi, x in zip(v, x_mm, strict=True)
            ]
        return v

    def advance(
        self,
        drive_V: Sequence[float],
        valve_on: bool,
        vessel_rate_m3_s: float,
        path_resistance_Pa_s_per_m3: float,
    ) -> None:
        """Hold drive voltages (V, DAC-quantised by the caller) and the valve for one tick.

        ``vessel_rate_m3_s`` is the vessel's dV/dt over the tick and
        ``path_resistance_Pa_s_per_m3`` the actual pipette + vessel resistance; its
        departure from the nominal enters as a flow correction from the tick's start pressures.
        """
        if valve_on != self.valve_on:
            self.valve_on = valve_on
            self._switch_ticks_left = self._switch_ticks
        if self._switch_ticks_left > 0:
            config = VALVE_SWITCHING
            self._switch_ticks_left -= 1
        else:
            config = VALVE_ON if self.valve_on else VALVE_OFF
        state = self._state
        if self._linear_servo:
            k1, k2 = self._k_m_s_per_V
            v1, v2 = k1 * drive_V[0], k2 * drive_V[1]
        else:
            v1, v2 = self.commanded_speed_m_s(drive_V)
        correction = (state[P1] - state[P2]) * (1.0 / path_resistance_Pa_s_per_m3 - self._inv_R0)
        buffer = self._buffer
        buffer[N_STATES:] = (v1, v2, vessel_rate_m3_s, correction)
        state[:] = self._transition[config].dot(buffer)
        self.tick += 1

    @property
    def switching(self) -> bool:
        """True while the valve is moving between positions."""
        return self._switch_ticks_left > 0

    def true_pressures_cmH2O(self) -> tuple[float, float]:
        """Side pressures P1, P2 (cmH2O), noise-free."""
        state = self._state
        return float(state[P1]) / PA_PER_CMH2O, float(state[P2]) / PA_PER_CMH2O

    def hold_sides_at(self, level_cmH2O: float) -> None:
        """Set P1 and P2 to ``level_cmH2O``: both sides open to a reservoir at that level.

        The fluid exchanged with the reservoir is booked in the leak volumes, so the volume
        balance (``displaced_volume_m3`` = ``stored_volume_m3`` + the vessel's change) holds.
        """
        state, level_Pa = self._state, level_cmH2O * PA_PER_CMH2O
        for p, leaked, compliance in zip(
            (P1, P2), (VL1, VL2), self.cfg.side_compliance_m3_per_Pa, strict=True
        ):
            state[leaked] += compliance * (state[p] - level_Pa)
            state[p] = level_Pa

    def path_flow_m3_s(self, path_resistance_Pa_s_per_m3: float) -> float:
        """Mean flow through pipettes and vessel from side 1 to side 2 (m^3/s)."""
        state = self._state
        return float((state[P1] - state[P2]) / path_resistance_Pa_s_per_m3)

    def device_time_s(self, true_time_s: float) -> float:
        """The device clock (offset and drift against true time), in whole microseconds."""
        offset_s, rate = self._device_clock
        return round((offset_s + rate * true_time_s) * 1e6) * 1e-6

    def _noise(self) -> tuple[float, float]:
        """Sensor noise (counts) for both sensors, drawn in blocks for speed."""
        if self._noise_next >= len(self._noise_block):
            self._noise_block = (
                self.rng.standard_normal((_NOISE_BLOCK, 2)) * self.cfg.sensor_noise_counts
            ).tolist()
            self._noise_next = 0
        n = self._noise_block[self._noise_next]
        self._noise_next += 1
        return n[0], n[1]

    def read(self, true_time_s: float) -> RigReading:
        """Sample sensors and encoders as the firmware reports them.

        Each sensor's analogue output (true pressure plus offset, the offset drifting by
        ``sensor_drift_cmH2O_per_s`` of true time, through the HSC transfer function, plus
        noise in counts) is quantised to 14 bits and converted back to cmH2O with the
        firmware's formula; positions are quantised to the encoder resolution.
        """
        state = self._state.tolist()
        r, two_r, t = self._range_psi, self._span_psi, true_time_s
        psi = [
            (p_Pa / PA_PER_CMH2O + offset + drift * t) / CMH2O_PER_PSI
            for p_Pa, (offset, drift) in zip(
                (state[P1], state[P2]), self._sensor_offsets, strict=True
            )
        ]
        counts = [
            min(HSC_COUNTS, max(0, round((0.1 + 0.8 * (v + r) / two_r) * HSC_COUNTS + noise)))
            for v, noise in zip(psi, self._noise(), strict=True)
        ]
        to_cm, zero_counts, zero_cmH2O = self._counts_to_cmH2O
        p1 = (counts[0] - zero_counts) * to_cm - zero_cmH2O
        p2 = (counts[1] - zero_counts) * to_cm - zero_cmH2O
        res_m = self._encoder_m
        return RigReading(
            device_time_s=self.device_time_s(true_time_s),
            x1_mm=round(state[X1] / res_m) * res_m / M_PER_MM,
            x2_mm=round(state[X2] / res_m) * res_m / M_PER_MM,
            p1_cmH2O=p1,
            p2_cmH2O=p2,
            p1_counts=counts[0],
            p2_counts=counts[1],
            valve_on=self.valve_on,
        )
