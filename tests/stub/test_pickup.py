"""The pickup world's physics: the box on its shelf, the gripper's link, set-down, snag, momentum."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavkit.config import ConfigError
from sitl_stub import dynamics as dyn
from sitl_stub.params import AirframeParams, PickupParams, SensorNoise, StubParams, load_stub_params
from sitl_stub.sim import Simulator

LEVEL = (1.0, 0.0, 0.0, 0.0)
BOX_KG = 0.5


def world(**pickup) -> StubParams:
    return StubParams(scenario="pickup", sensors=SensorNoise.none(), pickup=PickupParams(**pickup),
                      airframe=AirframeParams(motor_time_constant_s=0.0))


class Hold:
    """A vertical PD + integral hold on the truth (level attitude), tracking ``z_up(t)``."""

    def __init__(self, sim: Simulator, z_up) -> None:
        self.sim, self.z_up, self.integral, self.ki = sim, z_up, 0.0, 3.0
        self.a = sim.params.airframe

    def fly(self, duration_s: float, dt: float = 0.01, record=None) -> None:
        sim, a = self.sim, self.a
        for _ in range(int(round(duration_s / dt))):
            st = sim.truth()
            e = self.z_up(sim.time_s) - (-st.pos_ned_m[2])
            self.integral += e * dt
            acc = 30.0 * e + self.ki * self.integral - 10.0 * (-st.vel_ned_m_s[2])
            thrust = a.mass_kg * (a.gravity_m_s2 + acc) / a.max_total_thrust_n
            sim.set_attitude_target(LEVEL, min(max(thrust, 0.0), 1.0))
            sim.step(dt)
            if record is not None:
                record(sim)


def at_pick(params: StubParams) -> Simulator:
    sim = Simulator(params, seed=1)
    sim.set_armed(True)
    p = params.pickup
    sim.set_attitude_target(LEVEL, params.airframe.hover_thrust_norm)
    sim.place((p.pick_north_m, p.pick_east_m, -(p.shelf_height_m + p.grip_offset_m)))
    return sim


def lift(z0: float, dz: float, t0: float, duration_s: float):
    def z_up(t: float) -> float:
        u = min(max((t - t0) / duration_s, 0.0), 1.0)
        return z0 + dz * u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)
    return z_up


def test_gripped_box_without_a_pull_weighs_nothing_on_the_vehicle():
    # GIVEN the vehicle hovering at the pick height over the box, jaws closed on it
    params = world()
    sim = at_pick(params)
    z0 = params.pickup.shelf_height_m + params.pickup.grip_offset_m
    hold = Hold(sim, lambda t: z0)
    sim.grab()
    tensions = []
    hold.fly(2.0, record=lambda s: tensions.append(s.pickup_truth().link_tension_n))
    truth = sim.pickup_truth()
    # THEN the link exists, the shelf carries the box, the vehicle carries none of its weight
    assert truth.linked
    assert truth.support_n == pytest.approx(BOX_KG * 9.81, rel=0.02)
    assert max(abs(t) for t in tensions[60:]) < 0.02 * BOX_KG * 9.81
    assert math.isnan(truth.lift_off_s)


def test_jaws_close_after_their_time_and_a_missed_grasp_never_links():
    # GIVEN the pickup world with close_time_s 0.4 s, once with a missed grasp
    for missed in (False, True):
        params = world(close_time_s=0.4, missed_grasp=missed)
        sim = at_pick(params)
        z0 = params.pickup.shelf_height_m + params.pickup.grip_offset_m
        hold = Hold(sim, lambda t: z0)
        sim.grab()
        # WHEN 0.3 s pass THEN nothing is linked yet; after 0.5 s only the good grasp is
        hold.fly(0.3)
        assert not sim.pickup_truth().linked
        hold.fly(0.2)
        assert sim.pickup_truth().linked is (not missed)


def test_hanging_box_tension_is_m_g_and_lift_off_is_recorded():
    # GIVEN a grasped box WHEN the vehicle lifts 0.3 m and holds
    params = world()
    sim = at_pick(params)
    z0 = params.pickup.shelf_height_m + params.pickup.grip_offset_m
    sim.grab()
    hold = Hold(sim, lift(z0, 0.3, 1.0, 1.0))
    tensions = []
    hold.fly(5.0, record=lambda s: tensions.append(s.pickup_truth().link_tension_n))
    truth = sim.pickup_truth()
    # THEN the box left the shelf during the lift and hangs on the link with tension m g
    assert 1.0 < truth.lift_off_s < 2.0
    assert truth.support_n == 0.0
    assert np.mean(tensions[-100:]) == pytest.approx(BOX_KG * 9.81, rel=0.005)
    # hanging the rest length (the separation at closing: the offset plus the shelf's compression
    # m g / k_s) plus the link's stretch m g / k_jaw below the vehicle
    below = truth.box_pos_d_m - sim.truth().pos_ned_m[2]
    assert below == pytest.approx(params.pickup.grip_offset_m + BOX_KG * 9.81 * (1 / 1e4 + 1 / 5000.0), abs=1e-4)


@pytest.mark.parametrize("link", ["jaw", "strap"])
def test_set_down_hands_the_weight_back_to_the_support(link):
    # GIVEN a box lifted from the pick shelf
    params = world(link=link)
    sim = at_pick(params)
    sim.grab()
    z0 = params.pickup.shelf_height_m + params.pickup.grip_offset_m
    hold = Hold(sim, lift(z0, 0.3, 1.0, 1.0))
    hold.fly(4.0)
    assert sim.pickup_truth().support_n == 0.0
    # WHEN it descends until the box sits on the shelf again (and a centimetre further)
    down = 0.3 + 0.01 + (params.pickup.strap_slack_m if link == "strap" else 0.0)
    hold.z_up = lift(z0 + 0.3, -down, sim.time_s, 2.0)
    hold.integral, hold.ki = 0.0, 0.0  # the box's weight flown open loop: what a placing drone unloads
    hold.fly(4.0)
    truth = sim.pickup_truth()
    # THEN the support carries the box's weight again and the link almost none of it
    assert truth.support_n == pytest.approx(BOX_KG * 9.81, rel=0.15)
    assert abs(truth.link_tension_n) < 0.15 * BOX_KG * 9.81
    assert truth.touchdown_surface_m == pytest.approx(0.7)
    assert 0.0 < truth.touchdown_speed_m_s < 0.5


def test_momentum_changes_only_by_gravity_thrust_support_and_snag():
    # GIVEN a lift with a snag that breaks (no motor lag: each step's thrust is the command)
    params = world(snag_force_n=2.0)
    sim = at_pick(params)
    sim.grab()
    z0 = params.pickup.shelf_height_m + params.pickup.grip_offset_m
    hold = Hold(sim, lift(z0, 0.3, 0.8, 0.8))
    hold.fly(0.7)
    m_v, m_b, g = params.airframe.mass_kg, BOX_KG, params.airframe.gravity_m_s2
    dt = sim.dt_s

    def momentum() -> float:
        return m_v * sim.state_view[dyn.VEL_D] + m_b * sim.pickup_truth().box_vel_d_m_s

    # WHEN it flies physics step by physics step
    worst = 0.0
    for k in range(1500):
        if k % 10 == 0:
            st = sim.truth()
            e = hold.z_up(sim.time_s) + st.pos_ned_m[2]
            thrust = m_v * (g + 30.0 * e - 10.0 * (-st.vel_ned_m_s[2])) / params.airframe.max_total_thrust_n
            sim.set_attitude_target(LEVEL, min(max(thrust, 0.0), 1.0))
        p0 = momentum()
        sim.step(dt)
        u1 = float(np.sum(sim.state_view[dyn.ROTOR0:]))
        t = sim.pickup_truth()
        expected = dt * ((m_v + m_b) * g - u1 - t.support_n + t.snag_n)
        worst = max(worst, abs(momentum() - p0 - expected))
    # THEN the pair's momentum changed by the external impulses only (the link's cancel)
    assert worst < 1e-9
    assert sim.pickup_truth().snag_broken


def test_snag_holds_the_box_until_its_force_is_exceeded():
    # GIVEN a box wedged with 3 N of holding force
    params = world(snag_force_n=3.0)
    sim = at_pick(params)
    sim.grab()
    z0 = params.pickup.shelf_height_m + params.pickup.grip_offset_m
    hold = Hold(sim, lift(z0, 0.3, 1.0, 2.0))
    log = []
    hold.fly(4.0, record=lambda s: log.append((s.time_s, s.pickup_truth())))
    # THEN while unbroken it held the box (lifted at most the snag's and the support's give)
    unbroken = [tr for _, tr in log if not tr.snag_broken]
    assert unbroken and max(-tr.box_pos_d_m for tr in unbroken) < 0.7 + 3.0 / 1e4 + 1e-5
    # and it broke when the link pulled more than m g + 3 N, after which the box lifted off
    first = next(i for i, (_, tr) in enumerate(log) if tr.snag_broken)
    assert log[first - 1][1].link_tension_n > BOX_KG * 9.81 + 3.0 - 0.5
    assert max(tr.link_tension_n for tr in unbroken) <= BOX_KG * 9.81 + 3.0 + 0.5
    assert log[-1][1].lift_off_s > log[first - 1][0] - 0.02


def test_paper_scenario_is_the_default_and_pickup_keys_are_checked(tmp_path):
    # GIVEN the defaults WHEN loaded THEN the paper's scenario; a bad pickup key is an error
    assert StubParams().scenario == "paper"
    bad = tmp_path / "bad.toml"
    bad.write_text('scenario = "pickup"\n[pickup]\nshelf_hieght_m = 1.0\n')
    with pytest.raises(ConfigError, match="shelf_hieght_m"):
        load_stub_params(bad)
    bad.write_text('[pickup]\nlink = "rope"\n')
    with pytest.raises(ConfigError, match="link"):
        load_stub_params(bad)
    bad.write_text('[pickup]\njaw_stiffness_n_m = -1.0\n')
    with pytest.raises(ConfigError, match="jaw_stiffness_n_m"):
        load_stub_params(bad)
