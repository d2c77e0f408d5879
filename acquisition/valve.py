"""The four-way valve's toggle rule, as the original firmware applies it, and its prediction.

The valve toggles when a stage is more than ``toggle_mm`` from zero and that same stage has
crossed zero since the last toggle. Toggling swaps which syringe feeds which side of the
vessel, so the controller's u1/u2 are swapped on the drives while the valve is on.

The rule is deterministic, so a toggle is known ticks ahead: ``ticks_to_toggle`` extrapolates
the stages at their present speed. ``ScheduledValve`` goes one step further and commits to the
toggle tick ``lead_ticks`` ahead, so that a switch feedforward
(``elps.acquisition.control.valve_switch``) can act on exactly the ticks around it.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from elps.errors import InputError


class ValveLogic:
    """Tracks the valve state from stage positions; ``update`` once per tick.

    toggle_mm : the rule's threshold (mm from zero).
    """

    def __init__(self, toggle_mm: float = 15.0) -> None:
        self.toggle_mm = toggle_mm
        self.on = False
        self._armed = [True, True]  # both stages start at zero
        self._sign = [0, 0]

    def update(self, x1_mm: float, x2_mm: float) -> bool:
        """Apply the rule to this tick's positions (mm); returns True if the valve toggled."""
        self._arm(x1_mm, x2_mm)
        if self._triggering_stage(x1_mm, x2_mm) is not None:
            self._toggle()
            return True
        return False

    def toggle_fields(self) -> dict[str, Any]:
        """What the run's "valve" event records of the last toggle beyond the state and the
        positions: nothing for the rule itself."""
        return {}

    def _arm(self, x1_mm: float, x2_mm: float) -> None:
        """A stage at zero, or one that has changed sign, is armed again."""
        for i, x in enumerate((x1_mm, x2_mm)):
            s = (x > 0) - (x < 0)
            if s == 0 or (self._sign[i] != 0 and s != self._sign[i]):
                self._armed[i] = True
            if s != 0:
                self._sign[i] = s

    def _triggering_stage(self, x1_mm: float, x2_mm: float) -> int | None:
        """The first armed stage (0 or 1) beyond the threshold, or None."""
        for i, x in enumerate((x1_mm, x2_mm)):
            if self._armed[i] and abs(x) > self.toggle_mm:
                return i
        return None

    def _toggle(self) -> None:
        self.on = not self.on
        self._armed = [False, False]

    def ticks_to_toggle(
        self, x1_mm: float, x2_mm: float, dx1_mm: float, dx2_mm: float, within: int
    ) -> int | None:
        """Ticks until the rule toggles if the stages, now at ``x1_mm``, ``x2_mm``, go on
        moving ``dx1_mm``, ``dx2_mm`` per tick: j >= 1 means at the ``update`` j ticks from
        this one; None if not within ``within`` ticks. Only an armed stage moving outwards
        toggles (one that has not crossed zero since the last toggle must first come back)."""
        best = None
        for armed, x, dx in zip(self._armed, (x1_mm, x2_mm), (dx1_mm, dx2_mm), strict=True):
            if not armed or dx == 0:
                continue
            # first j with |x + j dx| > toggle_mm, moving away from zero
            for sign in (1.0, -1.0):
                if sign * dx > 0 and sign * x <= self.toggle_mm:
                    j = math.floor((self.toggle_mm - sign * x) / (sign * dx)) + 1
                    if j <= within and (best is None or j < best):
                        best = j
        return best

    def drive_voltages(self, u: np.ndarray) -> np.ndarray:
        """Drive voltages for the controller's (u1, u2): swapped while the valve is on."""
        return u[::-1].copy() if self.on else u


SPEED_TICKS = 32
"""Ticks over which ``ScheduledValve`` averages the stages' speed (0.2 s at 160 Hz): a one-tick
difference follows the commands' ripple."""


class ScheduledValve(ValveLogic):
    """The valve rule with its toggle committed ``lead_ticks`` ahead (host-side loops only).

    Each ``update``: when the rule's prediction (``ticks_to_toggle``, the stages at their mean
    speed over the last ``SPEED_TICKS`` ticks) puts the threshold crossing within
    ``lead_ticks`` ticks, the toggle is committed to the tick ``lead_ticks`` from this one and
    happens there, wherever the stages are then: ``ticks_from_toggle`` says exactly where each
    tick is relative to it, with no timing uncertainty. With the stages at a steady speed that
    is the tick the rule itself toggles at; the scheduled toggle comes later than the rule's
    only when a stage speeds up after the commitment, by at most ``lead_ticks`` ticks of its
    motion (at most ``lead_ticks`` u_limit x servo gain x Ts: 2.5 mm at 10 V, 20 mm/s per V,
    160 Hz, against the 15 mm from the threshold to the stroke interlock), and earlier when one
    slows down or turns back. An armed stage found beyond the threshold with nothing scheduled
    (a speed the prediction could not see coming) toggles at once, as the rule does. The
    interlocks are the loop's and are not changed.
    """

    def __init__(self, toggle_mm: float = 15.0, lead_ticks: int = 2) -> None:
        if isinstance(lead_ticks, bool) or not isinstance(lead_ticks, int) or lead_ticks < 1:
            raise InputError(f"lead_ticks: expected an integer >= 1, got {lead_ticks!r}")
        super().__init__(toggle_mm)
        self.lead_ticks = lead_ticks
        self.tick = -1  # of the last update
        self._history: deque[tuple[float, float]] = deque(maxlen=SPEED_TICKS)
        self._scheduled: tuple[int, int, int] | None = None  # (toggle tick, decided at, stage)
        self._last: tuple[int, dict[str, Any]] | None = None  # toggle tick, its event fields

    def update(self, x1_mm: float, x2_mm: float) -> bool:
        """Apply the scheduled rule to this tick's positions (mm); True if the valve toggled."""
        self.tick += 1
        self._arm(x1_mm, x2_mm)
        toggled = False
        if self._scheduled is not None and self._scheduled[0] == self.tick:
            _, decided, stage = self._scheduled
            self._record(stage, (x1_mm, x2_mm), decided)
            toggled = True
        elif self._scheduled is None:
            stage = self._triggering_stage(x1_mm, x2_mm)
            if stage is not None:  # the prediction missed it: the rule's toggle, at once
                self._record(stage, (x1_mm, x2_mm), None)
                toggled = True
            elif len(self._history) > 1:
                (x1_old, x2_old), ticks = self._history[0], len(self._history)
                dx = ((x1_mm - x1_old) / ticks, (x2_mm - x2_old) / ticks)
                stage = self._predicted_stage(x1_mm, x2_mm, dx)
                if stage is not None:
                    self._scheduled = (self.tick + self.lead_ticks, self.tick, stage)
        self._history.append((x1_mm, x2_mm))
        return toggled

    def ticks_from_toggle(self) -> int | None:
        """This tick's offset from the toggle scheduled or last made: -j while one is scheduled
        j ticks ahead, 0 on the toggle tick, j > 0 j ticks after; None before any."""
        if self._scheduled is not None:
            return self.tick - self._scheduled[0]
        return None if self._last is None else self.tick - self._last[0]

    def toggle_fields(self) -> dict[str, Any]:
        """The last toggle's record: ``scheduled_tick`` (None: the rule's own, unscheduled),
        ``decided_tick``, the triggering ``stage`` (1 or 2) and how far it was beyond the
        threshold (``past_threshold_mm``, negative if short of it)."""
        return {} if self._last is None else dict(self._last[1])

    def _predicted_stage(
        self, x1_mm: float, x2_mm: float, dx_mm: tuple[float, float]
    ) -> int | None:
        """The stage (0, 1) the rule predicts to toggle within ``lead_ticks``, or None."""
        x_mm = (x1_mm, x2_mm)
        ticks = [
            self.ticks_to_toggle(
                *(x_mm[i] if s == i else 0.0 for s in (0, 1)),
                *(dx_mm[i] if s == i else 0.0 for s in (0, 1)),
                within=self.lead_ticks,
            )
            for i in (0, 1)
        ]
        ahead = [(j, i) for i, j in enumerate(ticks) if j is not None]
        return min(ahead)[1] if ahead else None

    def _record(self, stage: int, x_mm: tuple[float, float], decided: int | None) -> None:
        self._toggle()
        self._scheduled = None
        fields = {
            "scheduled_tick": None if decided is None else self.tick,
            "decided_tick": decided,
            "stage": stage + 1,
            "past_threshold_mm": abs(x_mm[stage]) - self.toggle_mm,
        }
        self._last = (self.tick, fields)
