"""The four-way valve's toggle rule, as the original firmware applies it, and its prediction.

The valve toggles when a stage is more than ``toggle_mm`` from zero and that same stage has
crossed zero since the last toggle. Toggling swaps which syringe feeds which side of the
vessel, so the controller's u1/u2 are swapped on the drives while the valve is on.

The rule is deterministic, so a toggle is known ticks ahead: ``ticks_to_toggle`` extrapolates
the stages at their present speed.
"""

from __future__ import annotations

import math

import numpy as np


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
        toggled = False
        for i, x in enumerate((x1_mm, x2_mm)):
            s = (x > 0) - (x < 0)
            if s == 0 or (self._sign[i] != 0 and s != self._sign[i]):
                self._armed[i] = True
            if s != 0:
                self._sign[i] = s
        for i, x in enumerate((x1_mm, x2_mm)):
            if self._armed[i] and abs(x) > self.toggle_mm:
                self.on = not self.on
                self._armed = [False, False]
                toggled = True
                break
        return toggled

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
