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

The rows must act on exactly the ticks around the toggle: predicted from the stages alone, the
toggle came a tick early or late as often as not (the pre-toggle row moves the triggering
stage by up to three ticks of its own motion), and a mistimed row costs as much as it saves.
So the compensated loop runs the valve rule scheduled (``valve.ScheduledValve``): the toggle
is committed ``n_before`` ticks ahead and comes on that tick. ``controller.valve_compensation``
selects it (``compensate_switches``; 'auto': on for the offset-free and constrained laws
wherever the host runs the valve rule, the sim and link backends); the uno32 board keeps its
own rule. docs/identification_and_design.md has the figures (``benchmarks/bench_valve.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from elps.acquisition.config import ControllerConfig, RigConfig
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
from elps.acquisition.valve import ScheduledValve
from elps.errors import InputError
from elps.units import M_PER_MM, PA_PER_CMH2O

TAIL_TICKS = 60
"""Ticks after the perturbation over which its effect is still weighed (0.375 s at 160 Hz)."""
COMPENSATIONS = ("none", "feedforward")
AUTO_KINDS = ("offset_free", "constrained")
"""The laws 'auto' compensates (the paper law is left as published)."""
HOST_VALVE_BACKENDS = ("sim", "link")
"""The backends whose valve rule runs on the host (the uno32 board runs its own)."""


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
    valve-switch feedforward added to its commands around each scheduled toggle.

    ``valve`` is the loop's valve (``run_protocol(..., valve=...)``), updated by the loop
    before each ``step``; its ``ticks_from_toggle`` places the tick exactly. From ``n_before``
    ticks before the toggle to the last row after it, the command is the law's plus the row
    times the reference dP (of the tick the command acts on), clamped to the law's
    ``u_limit_V`` and, for a law with a rate bound (``limits.du_limit_V``), to that bound
    from the last command given. The law (its observer included) sees only its own commands,
    so it does not fight the perturbation: only what remains of the transient reaches it,
    through the measurements. Every other attribute is the wrapped law's.
    """

    def __init__(
        self, controller: Any, feedforward: SwitchFeedforward, valve: ScheduledValve
    ) -> None:
        if valve.lead_ticks < feedforward.n_before:
            raise InputError(
                f"valve.lead_ticks = {valve.lead_ticks}: the feedforward starts "
                f"{feedforward.n_before} ticks before the toggle; expected at least that"
            )
        self.controller = controller
        self.feedforward = feedforward
        self.valve = valve
        limits = getattr(controller, "limits", None)
        self._du_limit_V = getattr(limits, "du_limit_V", None)
        self._u_last: np.ndarray | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self.controller, name)

    def step(self, y: Any, Yd: Any) -> np.ndarray:
        """The law's command for this tick plus the feedforward (V, plant order)."""
        u = self.controller.step(y, Yd)
        ff = self.feedforward
        offset = self.valve.ticks_from_toggle()
        if offset is not None and -ff.n_before <= offset < len(ff.du_per_cmH2O) - ff.n_before:
            limit = self.controller.u_limit_V
            u = u + ff.du_per_cmH2O[offset + ff.n_before] * float(np.asarray(Yd)[0, 0])
            if self._du_limit_V is not None and self._u_last is not None:
                u = np.clip(u, self._u_last - self._du_limit_V, self._u_last + self._du_limit_V)
            u = np.minimum(np.maximum(u, -limit), limit)
        self._u_last = u
        return u

    def switch_metadata(self) -> dict[str, Any]:
        """What the run's metadata records of the compensation."""
        ff = self.feedforward
        return {
            "compensation": "feedforward",
            "lead_ticks": self.valve.lead_ticks,
            "n_before": ff.n_before,
            "du_V_per_cmH2O": ff.du_per_cmH2O.tolist(),
            "model_peak_per_cmH2O": {"without": ff.peak_before, "with": ff.peak_after},
        }


def resolve_compensation(cfg: ControllerConfig, kind: str, backend: str) -> str:
    """``cfg.valve_compensation`` with 'auto' resolved for the law ``kind`` on ``backend``:
    'feedforward' for the offset-free and constrained laws where the host runs the valve rule
    (sim, link), 'none' otherwise. Refused: 'feedforward' on the uno32 backend, whose board
    (mode c) or open-loop modes (no valve switching) leave the host no toggle to schedule."""
    choice = cfg.valve_compensation
    if choice == "auto":
        return "feedforward" if kind in AUTO_KINDS and backend in HOST_VALVE_BACKENDS else "none"
    if choice == "feedforward" and backend not in HOST_VALVE_BACKENDS:
        raise InputError(
            f"controller.valve_compensation: feedforward needs the host to run the valve "
            f"rule; on the {backend} backend the board runs its own (or none), so use none or "
            "auto, or the link backend"
        )
    return choice


def compensate_switches(
    controller: Any, kind: str, cfg: ControllerConfig, rig: RigConfig, backend: str, Ts: float
) -> tuple[Any, ScheduledValve | None]:
    """The run's law and its valve: with the compensation ``resolve_compensation`` chooses,
    ``controller`` wrapped in ``SwitchCompensated`` (the feedforward designed on ``rig`` at
    tick ``Ts`` s) and the scheduled valve the loop must run (``run_protocol(valve=...)``);
    without, ``controller`` and None (the loop's plain rule)."""
    if resolve_compensation(cfg, kind, backend) == "none":
        return controller, None
    feedforward = design_switch_feedforward(rig, Ts)
    valve = ScheduledValve(rig.valve_toggle_mm, lead_ticks=feedforward.n_before)
    return SwitchCompensated(controller, feedforward, valve), valve
