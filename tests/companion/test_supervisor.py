"""The sans-I/O offboard supervisor on a fake clock: handshake, failsafe, link loss, reconnect policy."""

from __future__ import annotations

import math

import pytest

from companion.mavlink.messages import (
    PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_OFFBOARD, PX4_POSCTL, AutopilotLost, Failsafe, LinkLost,
    LinkRestored, ModeChanged, ReconnectPolicy, SessionConfig,
)
from companion.mavlink.supervisor import (
    Closed, Emit, Heartbeat, ModeRequested, OffboardConfirmed, OffboardSupervisor, OperatorAllows,
    Received, RequestMode, RequestOffboard, SetpointSent, Tick,
)


class FakeLink:
    """Drives a supervisor on a fake clock, with the autopilot's HEARTBEAT and telemetry."""

    def __init__(self, **cfg) -> None:
        self.sup = OffboardSupervisor(SessionConfig(**cfg))
        self.t = 0.0
        self.actions: list = []

    def at(self, t: float, event) -> list:
        self.t = t
        out = self.sup.step(t, event)
        self.actions += out
        return out

    def run_until(self, t_end: float, *, telemetry: bool, setpoints: bool = False, dt: float = 0.01) -> None:
        """Advance in ``dt`` steps, ticking at each deadline; packets flow only with ``telemetry``."""
        while self.t < t_end - 1e-12:
            t = self.t + dt
            if telemetry:
                self.at(t, Received())
            if setpoints:
                self.at(t, SetpointSent())
            if self.sup.next_deadline_s <= t:
                self.at(t, Tick())
            self.t = t

    def events(self, kind: type) -> list:
        return [a.event for a in self.actions if isinstance(a, Emit) and isinstance(a.event, kind)]

    def offboard(self) -> None:
        """Stream, request and confirm OFFBOARD (the normal handshake)."""
        self.at(0.0, Heartbeat(PX4_POSCTL, 3))
        self.run_until(0.2, telemetry=True, setpoints=True)
        assert self.sup.offboard_ready(self.t) == ""
        self.at(self.t, ModeRequested(PX4_OFFBOARD))
        self.at(self.t, Heartbeat(PX4_OFFBOARD, 4))
        self.at(self.t, OffboardConfirmed())
        assert self.sup.offboard_active


def test_handshake_needs_a_stream_without_gaps():
    # GIVEN a supervisor that has seen the autopilot
    link = FakeLink(offboard_min_setpoints=10, offboard_stream_max_gap_s=0.3)
    link.at(0.0, Heartbeat(PX4_POSCTL, 3))
    # WHEN 9 setpoints were sent THEN offboard is refused, naming the count
    for i in range(9):
        link.at(0.01 * i, SetpointSent())
    assert "9 sent" in link.sup.offboard_ready(0.09)
    # WHEN the 10th arrives THEN ready; WHEN the stream stops for 0.4 s THEN not ready any more
    link.at(0.1, SetpointSent())
    assert link.sup.offboard_ready(0.1) == ""
    assert "last 0.4 s ago" in link.sup.offboard_ready(0.5)
    # WHEN a new stream starts after the gap THEN the count restarts
    link.at(0.5, SetpointSent())
    assert "1 sent" in link.sup.offboard_ready(0.5)


def test_failsafe_when_the_autopilot_leaves_offboard_unasked():
    # GIVEN an active offboard session
    link = FakeLink()
    link.offboard()
    # WHEN HEARTBEAT shows AUTO.LOITER without our request, in critical state
    link.at(link.t + 0.01, Heartbeat(PX4_AUTO_LOITER, 5))
    # THEN a Failsafe is reported, commanding stops, offboard is no longer active
    (fs,) = link.events(Failsafe)
    assert fs.new == PX4_AUTO_LOITER and "critical" in fs.reason
    assert not link.sup.commanding and link.sup.suspended == "failsafe" and not link.sup.offboard_active
    # WHEN the operator allows commanding THEN setpoints may flow again
    link.at(link.t, OperatorAllows())
    assert link.sup.commanding


def test_requested_mode_change_is_not_a_failsafe():
    # GIVEN offboard WHEN we ask for AUTO.LAND and HEARTBEAT shows it THEN ModeChanged(requested), no Failsafe
    link = FakeLink()
    link.offboard()
    link.at(link.t, ModeRequested(PX4_AUTO_LAND))
    link.at(link.t + 0.1, Heartbeat(PX4_AUTO_LAND, 4))
    assert not link.events(Failsafe)
    assert link.events(ModeChanged)[-1].requested and link.sup.commanding


def test_link_loss_after_the_timeout_not_before():
    # GIVEN telemetry at 100 Hz with the default 0.5 s timeout
    link = FakeLink()
    link.offboard()
    t0 = link.t
    # WHEN telemetry stops for 0.49 s THEN no loss
    link.run_until(t0 + 0.49, telemetry=False)
    assert not link.events(LinkLost) and link.sup.commanding
    # WHEN it stays silent to 0.5 s THEN LinkLost, once, with the silence and the offboard state
    link.run_until(t0 + 1.0, telemetry=False)
    (lost,) = link.events(LinkLost)
    assert 0.5 <= lost.silence_s < 0.52 and lost.was_offboard
    assert link.sup.link_lost and link.sup.suspended == "link lost"
    with pytest.raises(ValueError, match="link is lost"):
        link.at(link.t, OperatorAllows())


@pytest.mark.parametrize("policy,wanted,action", [
    (ReconnectPolicy(), RequestMode(PX4_AUTO_LOITER, "reconnect-hold"), "hold: commanded AUTO.LOITER"),
    (ReconnectPolicy("land"), RequestMode(PX4_AUTO_LAND, "reconnect-land"), "land"),
    (ReconnectPolicy("resume"), RequestMode(PX4_AUTO_LOITER, "reconnect-hold"),
     "hold (resume not allowed by the operator): commanded AUTO.LOITER"),
])
def test_reconnect_policy_on_the_first_heartbeat(policy, wanted, action):
    # GIVEN a 1 s outage during offboard (the vehicle still shows OFFBOARD when the link returns)
    link = FakeLink(reconnect=policy)
    link.offboard()
    link.run_until(link.t + 1.0, telemetry=False)
    link.run_until(link.t + 0.05, telemetry=True)
    assert not link.events(LinkRestored)  # waits for the fresh mode
    # WHEN the HEARTBEAT arrives
    link.at(link.t, Heartbeat(PX4_OFFBOARD, 4))
    # THEN the policy's mode is requested and LinkRestored says what was done
    (restored,) = link.events(LinkRestored)
    assert restored.action == action and 1.0 <= restored.outage_s < 1.1
    assert [a for a in link.actions if isinstance(a, RequestMode)] == [wanted]
    assert not link.sup.commanding  # hold and land keep commanding stopped


def test_resume_only_with_permission_and_after_a_stream():
    # GIVEN resume permitted by the operator after 20 setpoints
    link = FakeLink(reconnect=ReconnectPolicy("resume", 20, True))
    link.offboard()
    link.run_until(link.t + 1.0, telemetry=False)
    link.at(link.t + 0.01, Heartbeat(PX4_OFFBOARD, 4))
    assert link.events(LinkRestored)[0].action == "resume after 20 setpoints"
    assert link.sup.commanding
    # WHEN 19 setpoints are sent THEN no request; the 20th asks for OFFBOARD once
    for _ in range(19):
        link.at(link.t + 0.01, SetpointSent())
    assert RequestOffboard() not in link.actions
    link.at(link.t + 0.01, SetpointSent())
    assert link.actions.count(RequestOffboard()) == 1


def test_policy_acts_on_the_last_mode_without_a_fresh_heartbeat():
    # GIVEN packets back after an outage but no HEARTBEAT WHEN reconnect_heartbeat_wait_s passes
    link = FakeLink(reconnect_heartbeat_wait_s=0.3)
    link.offboard()
    link.run_until(link.t + 0.8, telemetry=False)
    t_back = link.t
    link.run_until(t_back + 0.29, telemetry=True)
    assert not link.events(LinkRestored)
    link.run_until(t_back + 0.35, telemetry=True)
    # THEN the policy acted on the last known mode (OFFBOARD -> hold)
    assert link.events(LinkRestored)[0].action == "hold: commanded AUTO.LOITER"


def test_link_loss_outside_offboard_resumes_commanding_silently():
    # GIVEN a loss before offboard WHEN the link returns THEN commanding resumes, no mode request
    link = FakeLink()
    link.at(0.0, Heartbeat(PX4_POSCTL, 3))
    link.run_until(1.0, telemetry=False)
    link.at(1.01, Heartbeat(PX4_POSCTL, 3))
    assert link.events(LinkRestored)[0].action == "none (offboard was not active)"
    assert link.sup.commanding and not any(isinstance(a, RequestMode) for a in link.actions)


@pytest.mark.parametrize("lost_s", [1.0, 3.0])
def test_a_silent_autopilot_is_given_up_after_a_bounded_grace(lost_s):
    # GIVEN offboard and an autopilot that never returns
    link = FakeLink(autopilot_lost_s=lost_s)
    link.offboard()
    t0 = link.t
    # WHEN the silence lasts
    link.run_until(t0 + lost_s + 1.0, telemetry=False)
    # THEN LinkLost at 0.5 s, then AutopilotLost once at autopilot_lost_s; no timer after that
    (gone,) = link.events(AutopilotLost)
    assert lost_s <= gone.silence_s < lost_s + 0.02
    assert link.sup.autopilot_lost and link.sup.next_deadline_s == math.inf
    # WHEN packets come back later THEN nothing is restored (the session has given up)
    link.at(link.t + 0.1, Heartbeat(PX4_OFFBOARD, 4))
    assert not link.events(LinkRestored) and not link.sup.commanding


def test_closed_ignores_everything():
    # GIVEN a closed supervisor WHEN events arrive THEN no actions
    link = FakeLink()
    link.offboard()
    link.at(link.t, Closed())
    assert link.at(link.t + 5.0, Tick()) == [] and link.at(link.t, Heartbeat(PX4_AUTO_LAND, 4)) == []
    with pytest.raises(TypeError, match="not a supervisor event"):
        FakeLink().at(0.0, "tick")


def test_default_total_grace_is_at_most_three_seconds():
    # GIVEN the defaults THEN a lost autopilot ends within 3 s of silence
    cfg = SessionConfig()
    assert cfg.link_loss_timeout_s == 0.5 and cfg.autopilot_lost_s <= 3.0
