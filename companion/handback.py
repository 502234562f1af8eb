"""After the companion stops flying: the autopilot's offboard-loss time, handing back, and watching.

:func:`read_offboard_loss` reads the autopilot's ``COM_OF_LOSS_T`` at the start (PARAM_REQUEST_READ;
1 s if it does not answer): a telemetry gap shorter than that is one the autopilot rides out in
OFFBOARD, so the companion keeps commanding (the held setpoint) through it and declares the link
lost only after it. :func:`hand_back` leaves the vehicle to the autopilot the right way for how the
flight ended, then :func:`watch_after_handback` keeps watching it until it is landed and disarmed,
the autopilot is gone, the operator ends it (SIGINT, SIGTERM), ``handback_watch_s`` (if set) or the
flight's wall-clock limit: a vehicle hovering in its failsafe with the box still hanging from it is
not a flight that has ended, and the outputs are kept current meanwhile (``progress``).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from typing import Callable

from companion.mavlink.messages import LandedState, TelemetrySample
from companion.mavlink.session import Px4Session, SessionError
from companion.mission import Phase

__all__ = ["hand_back", "read_offboard_loss", "watch_after_handback"]

_LOG = logging.getLogger(__name__)

#: Wall time between two updates of the outputs while watching, s.
PROGRESS_PERIOD_S = 2.0


async def read_offboard_loss(flight, session: Px4Session, link_loss_timeout_s: float) -> None:
    """``flight.offboard_loss_s`` from the autopilot's ``COM_OF_LOSS_T`` (kept at its default if it does
    not answer); with ``link_loss_timeout_s == 0`` the session's link-loss time becomes that value."""
    value = await session.read_param("COM_OF_LOSS_T")
    if value is not None and math.isfinite(value) and 0.0 < value <= 60.0:
        flight.offboard_loss_s = value
        _LOG.info("autopilot COM_OF_LOSS_T = %.3g s", value)
    else:
        _LOG.warning("COM_OF_LOSS_T not readable from the autopilot; assuming %.3g s", flight.offboard_loss_s)
    flight.offboard_loss_read = value is not None
    if link_loss_timeout_s == 0.0:
        session.set_link_loss_timeout(flight.offboard_loss_s)


async def hand_back(flight, session: Px4Session, options, deadline_monotonic_s: float,
                    progress: Callable[[], None] | None = None) -> None:
    """Leave the vehicle to the autopilot the right way for how the flight ended; then watch it."""
    m = flight.mission
    if flight.signal is not None:
        if session.state.armed and not session.link_lost:
            try:  # stop offboard into the configured safe mode
                if options.safe_action == "land":
                    await asyncio.wait_for(session.land(), 5.0)
                else:
                    await asyncio.wait_for(session.stop_offboard(), 5.0)
            except (SessionError, TimeoutError) as exc:
                _LOG.error("could not request %s: %s", options.safe_action, exc)
        return
    if m.phase in (Phase.FAILED, Phase.ABORT_LAND) and session.state.armed and not session.link_lost:
        try:  # hand the vehicle back to the autopilot's landing
            await session.land()
        except SessionError as exc:
            _LOG.error("could not request AUTO.LAND: %s", exc)
    if m.phase in (Phase.FAILED, Phase.ABORT_LAND, Phase.HANDED_BACK):
        limit = options.handback_watch_s
        deadline = deadline_monotonic_s if limit <= 0.0 else min(deadline_monotonic_s, time.monotonic() + limit)
        await watch_after_handback(flight, session, deadline, progress)


async def watch_after_handback(flight, session: Px4Session, deadline_monotonic_s: float,
                               progress: Callable[[], None] | None = None) -> None:
    """Watch the handed-back vehicle (see the module docstring); ``flight.watch`` says how it ended."""
    if session.autopilot_lost or not session.state.armed:
        return
    box = " with the box still attached" if flight.box_attached else ""
    _LOG.warning("handed back%s: watching the vehicle until it is landed and disarmed (or SIGINT/SIGTERM)", box)
    descent = [0.0]
    watch = flight.watch
    watch["watched"] = True

    def on_sample(s: TelemetrySample) -> None:
        z_up_m, vz_up = -s.pos_ned_m[2], -s.vel_ned_m_s[2]
        watch["last_alt_m"] = z_up_m
        watch["last_time_s"] = s.time_boot_ms / 1000.0
        if z_up_m > 0.2:
            descent[0] = max(0.0, -vz_up)
        elif descent[0] > 2.0 and not flight.hard_touchdown:  # hit the ground faster than 2 m/s
            flight.hard_touchdown = f"hit the ground at {descent[0]:.1f} m/s after hand-back"

    session.add_telemetry_callback(on_sample)
    start = time.monotonic()
    next_progress = start
    try:
        while True:
            st = session.state
            if not st.armed and st.landed_state == LandedState.ON_GROUND:
                watch["ended"] = "landed and disarmed"
            elif session.autopilot_lost:
                watch["ended"] = "autopilot lost"
            elif flight.signal is not None:
                watch["ended"] = "ended by the operator"
            elif time.monotonic() >= deadline_monotonic_s:
                watch["ended"] = "watch time limit"
            if watch.get("ended"):
                break
            now = time.monotonic()
            watch["watched_s"] = now - start
            if progress is not None and now >= next_progress:
                next_progress = now + PROGRESS_PERIOD_S
                progress()
            await asyncio.sleep(0.05)
    finally:
        watch["watched_s"] = time.monotonic() - start
        session.remove_telemetry_callback(on_sample)
    _LOG.warning("watch after hand-back ended: %s after %.1f s", watch["ended"], watch["watched_s"])
