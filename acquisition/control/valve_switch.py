"""Valve-switch compensation: a feedforward planned on the rig's own switching physics.

While the four-way valve switches (``rig.valve_switch_time_s``, three ticks at 160 Hz) both
tubing paths are closed: the vessel flow goes on from side 1 to side 2 with nothing feeding
them, so dP falls by about 10 % of its value (about 0.28 cmH2O at dP = 2.8), and the volume
the syringes pushed into their closed tubing comes back through the tubing's inertance once
the paths reopen. The identified model knows nothing of this, so no law built on it can plan
across the switch; but the rule is deterministic (``valve.ValveLogic.ticks_to_toggle``), so
the switch is known ticks ahead.

``design_switch_feedforward`` takes the rig's lumped model (``sim.rig.continuous_matrices``:
valve off, closed, then on with the drives swapped) and computes, by least squares, the drive
perturbation over a few ticks before and after the toggle that keeps dP closest to its value
before the switch: it pressurises side 1 a little before the closure and shapes the refill
after it. The perturbation is linear in the flow at the switch, so it is designed once for
dP = 1 cmH2O and scaled by the reference dP each time. ``SwitchCompensated`` adds it to the
commands of any per-tick law (in the plant's input order; the loop swaps the drives) without
telling the law's observer: the observer sees only what remains of the transient, so the law
does not fight the perturbation.

Not wired into runs: measured by ``benchmarks/bench_valve.py --feedforward``. Open loop on
the rig model it halves the spike; in closed loop on fig4 it lowers the mean spike by 20-37 %
but the largest much less, because its pre-toggle row moves the stage that triggers the
toggle (docs/identification_and_design.md has the figures).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from elps.acquisition.config import RigConfig
from elps.acquisition.control.model import zoh
from elps.acquisition.sim.rig import (
    N_STATES,
    P1,
    P2,
    VALVE_OFF,
    VALVE_ON,
    VALVE_SWITCHING,
    VL1,
    VL2,
    X1,
    X2,
    continuous_matrices,
)
from elps.acquisition.valve import ValveLogic
from elps.errors import InputError
from elps.units import M_PER_MM, PA_PER_CMH2O

TAIL_TICKS = 60
"""Ticks after the perturbation over which its effect is still weighed (0.375 s at 160 Hz)."""
SPEED_TICKS = 32
"""Ticks over which the stages' speed for the toggle prediction is averaged."""


@dataclass(frozen=True)
class SwitchFeedforward:
    """The drive perturbation around a toggle, per cmH2O of dP at the switch.

    du_per_cmH2O : (n_before + n_after, 2) V in the plant's input order; row i acts at the
        tick ``i - n_before`` from the toggle tick (the tick whose valve update toggles).
    n_before : ticks of it before the toggle tick.
    peak_before, peak_after : the largest |dP deviation| per cmH2O without and with it, in
        the rig model the design used (dimensionless).
    """

    du_per_cmH2O: np.ndarray
    n_before: int
    peak_before: float
    peak_after: float


def design_switch_feedforward(
    rig: RigConfig,
    Ts: float,
    vessel_resistance_Pa_s_per_m3: float = 0.0,
    n_before: int = 2,
    n_after: int = 8,
    weight_V2: float = 0.1,
) -> SwitchFeedforward:
    """The least-squares perturbation (module docstring) for the rig ``rig`` at tick ``Ts`` s:
    minimise the sum of squared dP deviations (cmH2O, per cmH2O of dP at the switch) over
    the window and ``TAIL_TICKS`` after it plus ``weight_V2`` times the squared perturbation
    (V^2). Refused: a window that is not positive, a switch shorter than one tick."""
    if n_before < 0 or n_after < 1:
        raise InputError(f"n_before, n_after: expected >= 0 and >= 1, got {n_before}, {n_after}")
    closed_ticks = int(round(rig.valve_switch_time_s / Ts))
    if closed_ticks < 1:
        raise InputError(
            f"rig.valve_switch_time_s = {rig.valve_switch_time_s}: shorter than one tick "
            f"({Ts:.4g} s), nothing to compensate"
        )
    R_path = 2 * rig.pipette_resistance_Pa_s_per_m3 + vessel_resistance_Pa_s_per_m3
    gain = np.asarray(rig.servo_gain_mm_s_per_V) * M_PER_MM
    # positions and leak volumes only integrate: the pressures do not depend on them
    keep = [i for i in range(N_STATES) if i not in (X1, X2, VL1, VL2)]
    steps = {}
    for valve in (VALVE_OFF, VALVE_SWITCHING, VALVE_ON):
        G, H = zoh(*continuous_matrices(rig, valve, R_path), Ts)
        steps[valve] = (G[np.ix_(keep, keep)], (H[:, :2] * gain)[keep])
    dP_row = np.zeros(len(keep))
    dP_row[keep.index(P1)], dP_row[keep.index(P2)] = 1 / PA_PER_CMH2O, -1 / PA_PER_CMH2O
    Pavg_row = np.abs(dP_row) / 2
    # the steady state at dP = 1 cmH2O, Pavg = 0, valve off
    G0, H0 = steps[VALVE_OFF]
    n = len(keep)
    steady = np.block([[np.eye(n) - G0, -H0], [np.vstack([dP_row, Pavg_row]), np.zeros((2, 2))]])
    solution = np.linalg.solve(steady, np.r_[np.zeros(n), 1.0, 0.0])
    x_s, u_s = solution[:n], solution[n:]
    ticks = np.arange(-n_before, n_after + TAIL_TICKS)
    schedule = []
    for k in ticks:
        valve = VALVE_OFF if k < 0 else VALVE_SWITCHING if k < closed_ticks else VALVE_ON
        G, H = steps[valve]
        schedule.append((G, H[:, ::-1] if k >= 0 else H))  # the loop swaps the drives

    def deviation(du: np.ndarray) -> np.ndarray:
        x, out = x_s.copy(), []
        for i, (G, H) in enumerate(schedule):
            x = G @ x + H @ (u_s + (du[i] if i < len(du) else 0.0))
            out.append(dP_row @ x - 1.0)
        return np.array(out)

    n_du = n_before + n_after
    base = deviation(np.zeros((0, 2)))
    response = np.column_stack(
        [deviation(np.eye(2 * n_du)[j].reshape(n_du, 2)) - base for j in range(2 * n_du)]
    )
    A = np.vstack([response, np.sqrt(weight_V2) * np.eye(2 * n_du)])
    b = np.r_[-base, np.zeros(2 * n_du)]
    du = np.linalg.lstsq(A, b, rcond=None)[0]
    return SwitchFeedforward(
        du_per_cmH2O=du.reshape(n_du, 2),
        n_before=n_before,
        peak_before=float(np.abs(base).max()),
        peak_after=float(np.abs(base + response @ du).max()),
    )


class SwitchCompensated:
    """A per-tick law (``MPCController``, ``OffsetFreeMPC``, ``ConstrainedMPC``, ...) with the
    valve-switch feedforward added to its commands.

    The loop calls ``observe_stages`` (x1, x2 in mm, valve state) before each ``step``; from
    them a copy of the valve rule predicts the toggle tick, again every tick: at the stages'
    mean speed (``ValveLogic.ticks_to_toggle``) plus the displacement that the rows before the
    toggle add themselves (a row of 0.3 V moves a stage as far as three ticks at its own
    speed). From ``n_before`` ticks ahead to the last row after the toggle, the command is the
    law's plus the row times the reference dP, clamped to the law's ``u_limit_V``; the law
    (its observer included) sees only its own command. Every other attribute is the wrapped
    law's.
    """

    def __init__(
        self,
        controller: Any,
        feedforward: SwitchFeedforward,
        toggle_mm: float,
        servo_gain_mm_s_per_V: tuple[float, float],
    ) -> None:
        self.controller = controller
        self.feedforward = feedforward
        self._mm_per_V_tick = np.asarray(servo_gain_mm_s_per_V, float) * controller.gains.model.Ts
        self._valve = ValveLogic(toggle_mm)
        self._inner_observe = getattr(controller, "observe_stages", None)
        self._history: deque[tuple[float, float]] = deque(maxlen=SPEED_TICKS)
        self._offset: int | None = None  # ticks from the toggle tick, while planned
        self._scale_cmH2O = 0.0  # the reference dP of the last step

    def __getattr__(self, name: str) -> Any:
        return getattr(self.controller, name)

    def observe_stages(self, x1_mm: float, x2_mm: float, valve_on: bool) -> None:
        """This tick's stage positions (mm) and valve state (after the loop's valve update)."""
        if self._inner_observe is not None:
            self._inner_observe(x1_mm, x2_mm, valve_on)
        ff = self.feedforward
        toggled = self._valve.update(x1_mm, x2_mm)
        if toggled or bool(valve_on) != self._valve.on:
            self._valve.on = bool(valve_on)  # the loop's valve is the truth
            self._offset = 0
        elif self._offset is not None and self._offset >= 0:
            self._offset += 1  # after the toggle: run the rows out
        elif len(self._history) == self._history.maxlen:
            # the stages' mean speed: a one-tick difference follows the commands' ripple
            (x1_old, x2_old), ticks = self._history[0], len(self._history)
            dx = ((x1_mm - x1_old) / ticks, (x2_mm - x2_old) / ticks)
            self._offset = self._planned_offset(x1_mm, x2_mm, dx)
        self._history.append((x1_mm, x2_mm))
        if self._offset is not None and self._offset >= len(ff.du_per_cmH2O) - ff.n_before:
            self._offset = None

    def _planned_offset(self, x1_mm: float, x2_mm: float, dx_mm: tuple[float, float]) -> int | None:
        """-j if the rule toggles within j <= n_before ticks, the stages moving at ``dx_mm``
        per tick from positions shifted by the rows the j ticks would apply; None if not."""
        ff = self.feedforward
        for j in range(1, ff.n_before + 1):
            rows = ff.du_per_cmH2O[ff.n_before - j : ff.n_before] * self._scale_cmH2O
            drives = rows[:, ::-1] if self._valve.on else rows
            shift = drives.sum(axis=0) * self._mm_per_V_tick
            x1, x2 = x1_mm + shift[0], x2_mm + shift[1]
            if self._valve.ticks_to_toggle(x1, x2, *dx_mm, within=j) is not None:
                return -j
        return None

    def step(self, y: Any, Yd: Any) -> np.ndarray:
        """The law's command for this tick plus the feedforward (V, plant order)."""
        self._scale_cmH2O = float(np.asarray(Yd)[0, 0])
        u = self.controller.step(y, Yd)
        if self._offset is None:
            return u
        ff = self.feedforward
        du = ff.du_per_cmH2O[self._offset + ff.n_before] * self._scale_cmH2O
        limit = self.controller.u_limit_V
        return np.minimum(np.maximum(u + du, -limit), limit)
