"""Log replay: recorded flights through the same estimators as live flight.

Sources (:mod:`.sources`, :mod:`.tlog`, :mod:`.ulog`) reduce a MAVLink ``.tlog`` of any
autopilot, a PX4 ``.ulg`` or a ``companion fly`` folder to :class:`~.logdata.LogData` on the
log's own clock; :mod:`.segments` finds the airborne spans from the armed and landed state;
:mod:`.estimate` feeds the flight code's conventional DOB and hover-thrust estimator exactly as
the live loop does; :mod:`.run` ties them together (``companion replay``) and :mod:`.plots`
draws the figures. Playback of a tlog as a live vehicle is :mod:`sitl_stub.playback`.
"""

from companion.replay.logdata import LogData, ReplayError
from companion.replay.run import ReplayOptions, ReplayResult, replay_log
from companion.replay.sources import open_log

__all__ = ["LogData", "ReplayError", "ReplayOptions", "ReplayResult", "open_log", "replay_log"]
