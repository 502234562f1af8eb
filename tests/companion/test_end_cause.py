"""Naming how a flight ended: who took OFFBOARD away, and the companion's own stalls."""

from __future__ import annotations

import pytest

from companion import end_cause
from companion.end_cause import StallWatch, mode_loss_cause


@pytest.mark.parametrize("kwargs, code", [
    # the companion's own stall comes first: it explains the autopilot's failsafe
    (dict(own_stall_s=1.5, setpoint_gap_s=1.5, failsafe_text="Failsafe activated: no offboard signal"),
     end_cause.COMPANION_STALL),
    (dict(own_stall_s=0.0, setpoint_gap_s=0.01, failsafe_text="Failsafe activated: no offboard signal"),
     end_cause.FAILSAFE),
    (dict(own_stall_s=0.0, setpoint_gap_s=0.01, system_status=5), end_cause.FAILSAFE),
    (dict(own_stall_s=0.0, setpoint_gap_s=1.2), end_cause.FAILSAFE),
    # setpoints streaming, nothing said: someone else changed the mode
    (dict(own_stall_s=0.1, setpoint_gap_s=0.01), end_cause.EXTERNAL_MODE_CHANGE),
])
def test_a_lost_offboard_is_named_by_what_the_companion_saw(kwargs, code):
    # GIVEN what the companion saw WHEN OFFBOARD is left without its asking THEN the cause is named
    got, detail = mode_loss_cause("POSCTL", offboard_loss_s=1.0, **kwargs)
    assert got == code and "POSCTL" in detail


def test_stall_watch_measures_gaps_of_its_own_ticks():
    # GIVEN ticks every 50 ms, then nothing for 1.5 s (the process stopped), then ticks again
    w = StallWatch(period_s=0.05)
    for i in range(10):
        assert w.tick(0.05 * i) == 0.0
    # WHEN asked during the gap THEN the stall going on is reported
    assert w.recent_s(0.45 + 1.0) == pytest.approx(0.95)
    # WHEN the tick after the gap comes THEN it records the stall, recent for memory_s
    assert w.tick(0.45 + 1.55) == pytest.approx(1.5)
    assert w.recent_s(2.1) == pytest.approx(1.5)
    for i in range(1, 130):  # ticking again for 6.45 s: the stall is no longer recent
        w.tick(2.0 + 0.05 * i)
    assert w.recent_s(2.0 + 0.05 * 129) == 0.0
    assert w.longest_s == pytest.approx(1.5)


def test_an_unnamed_end_is_named_by_its_phase():
    assert end_cause.cause_of_phase("done", True, False) == "delivered"
    assert end_cause.cause_of_phase("crashed", False, True) == "crash"
    assert end_cause.cause_of_phase("handed_back", False, False) == "handed_back"
