"""The scheduled valve rule: the toggle is committed ``lead_ticks`` ahead and lands there."""

from __future__ import annotations

import pytest

from elps.acquisition.valve import ScheduledValve, ValveLogic
from elps.errors import InputError


def drive(valve: ValveLogic, x1_of_tick, ticks: int) -> list[int]:
    """The ticks at which ``valve`` toggles with stage 1 at ``x1_of_tick(k)`` mm and stage 2
    mirroring it."""
    toggles = []
    for k in range(ticks):
        x1 = x1_of_tick(k)
        if valve.update(x1, -x1):
            toggles.append(k)
    return toggles


def steady(k: int) -> float:
    return 10.0 + 0.013 * k  # a stage at a steady speed: 15 mm crossed at tick 385


def test_at_a_steady_speed_the_scheduled_toggle_is_the_rules_own_tick():
    rule, scheduled = ValveLogic(15.0), ScheduledValve(15.0, lead_ticks=2)
    assert drive(rule, steady, 500) == drive(scheduled, steady, 500) == [385]
    fields = scheduled.toggle_fields()
    assert fields["scheduled_tick"] == 385 and fields["decided_tick"] == 383
    assert fields["stage"] == 1
    assert 0 < fields["past_threshold_mm"] < 0.013


def test_the_offset_from_the_toggle_counts_through_the_schedule():
    valve = ScheduledValve(15.0, lead_ticks=3)
    offsets = []
    for k in range(400):
        valve.update(steady(k), -steady(k))
        offsets.append(valve.ticks_from_toggle())
    assert set(offsets[:382]) == {None}
    assert offsets[382:390] == [-3, -2, -1, 0, 1, 2, 3, 4]


def test_a_committed_toggle_lands_on_its_tick_whatever_the_stage_does_after():
    def stops(k):  # turns back 1 tick after the commitment, short of the threshold
        return steady(min(k, 384)) - max(0, k - 384) * 0.01

    def rushes(k):  # speeds up 20-fold once committed: past the threshold at once
        return steady(k) if k <= 383 else steady(383) + (k - 383) * 0.26

    for path in (stops, rushes):
        valve = ScheduledValve(15.0, lead_ticks=2)
        assert drive(valve, path, 500) == [385], path.__name__
    # the overshoot is bounded by lead_ticks ticks of the stage's motion
    assert valve.toggle_fields()["past_threshold_mm"] <= 2 * 0.26
    assert valve.toggle_fields()["past_threshold_mm"] > 0.26


def test_an_armed_stage_found_past_the_threshold_toggles_at_once():
    valve = ScheduledValve(15.0)
    assert valve.update(15.2, -15.2) and valve.on  # no speed known yet: the rule's toggle
    assert valve.toggle_fields()["scheduled_tick"] is None
    assert valve.ticks_from_toggle() == 0


def test_the_scheduled_rule_keeps_the_zero_crossing_condition():
    valve = ScheduledValve(15.0)
    toggles = drive(valve, lambda k: 14.0 + 0.047 * k, 200)  # out past 15 mm and on
    assert toggles == [22]  # once: no zero crossing since


@pytest.mark.parametrize("lead", [0, -1, 1.5, True])
def test_a_lead_that_is_not_a_positive_integer_is_refused(lead):
    with pytest.raises(InputError, match=f"lead_ticks: expected an integer >= 1, got {lead!r}"):
        ScheduledValve(15.0, lead_ticks=lead)
