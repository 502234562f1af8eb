"""Message intervals: what SET_MESSAGE_INTERVAL may change, as PX4 allows it."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mav

from sitl_stub.streams import StreamScheduler


@pytest.mark.parametrize("interval_us", [-1.0, 0.0, 5e6])
def test_the_heartbeat_interval_cannot_be_changed(interval_us):
    # GIVEN the PX4 onboard defaults WHEN a client asks to change HEARTBEAT's interval
    s = StreamScheduler()
    before = s.interval_us[mav.MAVLINK_MSG_ID_HEARTBEAT]
    # THEN it is refused (PX4 answers FAILED) and the heartbeat keeps its 1 Hz
    assert s.set_interval(mav.MAVLINK_MSG_ID_HEARTBEAT, interval_us) is False
    assert s.interval_us[mav.MAVLINK_MSG_ID_HEARTBEAT] == before == 1_000_000


def test_other_streams_can_be_switched_off_and_back_to_their_default():
    s = StreamScheduler()
    lp = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    default = s.interval_us[lp]
    assert s.set_interval(lp, -1.0) is True and s.interval_us[lp] == -1
    assert s.set_interval(lp, 0.0) is True and s.interval_us[lp] == default
