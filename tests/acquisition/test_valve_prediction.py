"""The valve rule's prediction: ``ticks_to_toggle`` names the tick ``update`` toggles at."""

from __future__ import annotations

import pytest

from elps.acquisition.valve import ValveLogic


def first_toggle(valve: ValveLogic, x, dx, within):
    """Ticks until ``update`` toggles with the stages moving dx per tick from x (None)."""
    for j in range(1, within + 1):
        if valve.update(x[0] + j * dx[0], x[1] + j * dx[1]):
            return j
    return None


@pytest.mark.parametrize(
    ("x", "dx"),
    [
        ((14.0, -3.0), (0.3, -0.1)),  # stage 1 outwards, 4 ticks
        ((-14.95, 2.0), (-0.01, 0.0)),  # a slow stage, 6 ticks
        ((13.0, -14.5), (0.1, -0.2)),  # stage 2 first
        ((15.0, 0.0), (0.0, 0.0)),  # at rest: never
        ((14.0, 0.0), (-0.5, 0.0)),  # moving inwards: never within the horizon
    ],
)
def test_the_predicted_tick_is_the_one_the_rule_toggles_at(x, dx):
    valve = ValveLogic(15.0)
    valve.update(*x)
    predicted = valve.ticks_to_toggle(*x, *dx, within=20)
    assert predicted == first_toggle(valve, x, dx, 20)


def test_a_stage_that_has_not_crossed_zero_since_the_last_toggle_does_not_toggle():
    valve = ValveLogic(15.0)
    assert valve.update(15.5, 0.0)  # toggled, both stages disarmed
    assert valve.ticks_to_toggle(15.5, 0.0, 0.5, 0.0, within=20) is None
    assert valve.ticks_to_toggle(14.0, 0.0, 0.5, 0.0, within=2) is None  # beyond the horizon
