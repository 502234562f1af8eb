"""idob's predicted pull (companion.pickup_pull) on the stub's pickup world, in-process, fixed seeds."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from companion.control.pipeline import config_for_mode
from companion.pickup import PickupConfig
from companion.pickup_pull import OpenTimeLearner, PredictedPull, PullParams, lift_duration_for_margin
from lab.pickup import fly_pickup, load_pickup_world, sample_pickup_world, stub_params_for_pickup

WORLD = """scenario = "pickup"
[payload]
box_class = 5
mass_offset_kg = 0.0
missed_grasp_probability = {missed}
[pickup]
link = "jaw"
jaw_stiffness_n_m = 5000.0
close_time_s = 0.4
shelf_height_error_m = 0.0
delivery = "{delivery}"
gripper_ack = "ardupilot"
[airframe]
thrust_scale = {thrust_scale}
[sensors]
noise_scale = 1.0
"""


def _world(tmp_path, *, missed: float = 0.0, delivery: str = "set_down", thrust_scale: float = 1.0) -> dict:
    path = tmp_path / "w.toml"
    path.write_text(WORLD.format(missed=missed, delivery=delivery, thrust_scale=thrust_scale))
    return sample_pickup_world(load_pickup_world(path), 1, 0)


def _fly(world: dict, mode: str, seed: int = 11, predicted_kg: float = 0.5, lift_speed_m_s: float = 0.5):
    cfg = config_for_mode("cdob" if mode == "idob" else mode)
    ff = PredictedPull(predicted_kg, cfg, PullParams(link=world["link"])) if mode == "idob" else None
    pickup = PickupConfig(delivery=world["delivery"], grab_hold="measured", lift_speed_m_s=lift_speed_m_s)
    metrics, rec, truth = fly_pickup(cfg, stub_params_for_pickup(world), seed, pickup=pickup, feedforward=ff,
                                     gripper_ack=world["gripper_ack"], predicted_box_mass_kg=predicted_kg)
    return metrics, rec, truth, ff


def test_a_right_prediction_is_never_worse_than_feedback_and_cuts_the_median_error_by_a_quarter(tmp_path):
    # GIVEN a 0.5 kg box on a jaw gripper, predicted right, flown on 12 noise seeds
    world = _world(tmp_path)
    ratios = []
    for seed in range(11, 23):
        # WHEN idob and cdob pull it up in the same world and noise
        m_i, _, _, ff = _fly(world, "idob", seed=seed)
        m_c, _, _, _ = _fly(world, "cdob", seed=seed)
        assert m_i["outcome"] == m_c["outcome"] == "delivered"
        ratios.append(m_i["total_peak_pickup_m"] / m_c["total_peak_pickup_m"])
    # THEN idob's total height error over the pickup is below feedback alone's on every seed (the issue
    # allows worse in at most 1 % of samples) and at most 75 % of it at the median (the p90
    # target; its median target, 50 %, is not reached: docs/pickup-prediction.md)
    assert max(ratios) < 1.0, ratios
    assert float(np.median(ratios)) <= 0.75, ratios


def test_a_missed_grasp_holds_the_feed_forward_at_the_lift_off_level(tmp_path):
    # GIVEN jaws that close on nothing while 0.5 kg is predicted
    world = _world(tmp_path, missed=1.0)
    m_i, rec, _, ff = _fly(world, "idob")
    m_c, _, _, _ = _fly(world, "cdob")
    # THEN the monitor sees the vehicle rise in the pull and holds the prediction near zero
    held = [e for _, e in ff.events if "lighter than predicted in the pull" in e]
    assert held, ff.events
    assert float(held[0].split("held at ")[1].split(" kg")[0]) < 0.25
    # AND the mission reports the miss; the climb it caused stays within 3 cm of feedback alone's
    assert m_i["outcome"] == m_c["outcome"] == "missed"
    assert m_i["total_peak_pickup_m"] <= m_c["total_peak_pickup_m"] + 0.03


def test_the_lift_is_slowed_to_keep_the_thrust_margin_on_a_weak_airframe(tmp_path):
    # GIVEN an airframe whose hover thrust with the 0.5 kg box is about 0.83 and a requested 2 m/s lift,
    # flown on 12 noise seeds
    world = _world(tmp_path, thrust_scale=0.85)
    requested = PickupConfig(lift_speed_m_s=2.0).lift_duration_s
    sat_i, sat_c = [], []
    for seed in range(11, 23):
        m_i, rec_i, _, ff = _fly(world, "idob", seed=seed, lift_speed_m_s=2.0)
        m_c, _, _, _ = _fly(world, "cdob", seed=seed, lift_speed_m_s=2.0)
        # THEN idob's lift lasts longer than requested (the margin rule) and the box is delivered,
        # while feedback alone at the requested speed runs into the thrust limit and stalls
        assert ff.lift_duration_s > requested + 0.1
        assert any("lift slowed" in e for _, e in ff.events)
        assert m_i["outcome"] == "delivered", (seed, m_i["reason"])
        assert m_c["outcome"] == "snag" and m_c["saturated_s"] > 0.0
        # AND the planned lift keeps the margin: what remains at the limit is feedback catching up with the
        # part of the weight the pull did not take over, never longer than feedback alone's
        assert m_i["saturated_s"] <= m_c["saturated_s"] + 1e-9, seed
        sat_i.append(m_i["saturated_s"])
        sat_c.append(m_c["saturated_s"])
    assert float(np.median(sat_i)) < float(np.median(sat_c))
    # AND the formula: the peak thrust of the planned lift is 1 - margin
    hover = 0.8
    T = lift_duration_for_margin(0.5, hover, 0.1, 0.0)
    assert hover * (1.0 + 5.7735 * 0.5 / T ** 2 / 9.81) == pytest.approx(0.9, rel=1e-3)


def test_a_box_whose_predicted_weight_leaves_no_margin_has_no_lift_duration():
    # GIVEN a hover thrust of 0.95 with the box and a 10 % margin THEN there is no safe lift
    assert math.isinf(lift_duration_for_margin(0.5, 0.95, 0.1, 1.0))


def test_the_gripper_open_time_is_learnt_across_flights_and_kept(tmp_path):
    # GIVEN a store with nothing learnt
    path = tmp_path / "gripper.json"
    learner = OpenTimeLearner(path, default_s=0.5)
    assert learner.open_time_s == 0.5
    # WHEN three flights measure their delays (one absurd value is ignored)
    for d in (0.21, 0.25, 0.23, 99.0):
        learner.add(d)
    # THEN the estimate is their median, and a new flight reads it back from the vehicle's file
    assert learner.open_time_s == pytest.approx(0.23)
    assert OpenTimeLearner(path).open_time_s == pytest.approx(0.23)
    assert json.loads(path.read_text())["open_delays_s"] == [0.21, 0.25, 0.23]


def test_an_unreadable_store_starts_afresh(tmp_path):
    path = tmp_path / "gripper.json"
    path.write_text("{not json")
    assert OpenTimeLearner(path, default_s=0.4).open_time_s == 0.4


@pytest.mark.parametrize("kwargs", [{"link": "rope"}, {"residual_n": 0.0}, {"unknown_key": 1}])
def test_bad_pull_settings_are_rejected(kwargs):
    with pytest.raises((ValueError, TypeError)):
        PullParams(**kwargs)


def test_a_light_or_strap_box_flies_the_dob_alone(tmp_path):
    # GIVEN the frozen rule (feed-forward for predicted boxes >= 0.25 kg on a jaw)
    cfg = config_for_mode("cdob")
    # THEN a 0.2 kg prediction or a strap link leaves the plan inactive (d_f stays 0)
    assert not PredictedPull(0.2, cfg).active
    assert not PredictedPull(0.5, cfg, PullParams(link="strap")).active
    assert PredictedPull(0.5, cfg).active
    with pytest.raises(ValueError):
        PredictedPull(float("nan"), cfg)
    # AND an inactive plan flies exactly cdob's flight
    world = _world(tmp_path)
    m_i, rec_i, _, _ = _fly(world, "idob", predicted_kg=0.2)
    cfg = config_for_mode("cdob")
    m_c, rec_c, _, _ = _fly(world, "cdob", predicted_kg=0.2)
    assert np.array_equal(rec_i["z_m"], rec_c["z_m"])


def test_with_sensor_noise_the_pull_carries_most_of_the_weight_at_the_lift_start_over_seeds():
    # GIVEN the stub's default pickup (0.5 kg box, jaw) with the calibrated sensor noise, 12 seeds
    import dataclasses

    from sitl_stub.params import StubParams

    sp = StubParams(scenario="pickup")
    sp = dataclasses.replace(sp, payload=dataclasses.replace(sp.payload, mass_kg=0.5))
    share = {"idob": [], "cdob": []}
    for seed in range(12):
        for mode in share:
            cfg = config_for_mode("cdob")
            ff = PredictedPull(0.5, cfg) if mode == "idob" else None
            m, rec, _ = fly_pickup(cfg, sp, seed, pickup=PickupConfig(grab_hold="measured"), feedforward=ff,
                                   gripper_ack="ardupilot", predicted_box_mass_kg=0.5)
            share[mode].append(np.interp(m["lift_mission_s"], rec["t_mission_s"], rec["link_force_n"]) / (0.5 * 9.81))
    # THEN at the lift's start idob's link carries most of the weight in the median flight, cdob's little of it
    # (the contact's wind-up spreads single flights: these are medians)
    assert np.median(share["idob"]) > 0.5, share
    assert np.median(share["cdob"]) < 0.3, share


class _StubMission:
    """The few mission fields PredictedPull reads (a 0.5 s pull, a 1 s lift of 0.3 m, no label)."""

    def __init__(self) -> None:
        from types import SimpleNamespace

        self.pickup = SimpleNamespace(pull_s=0.5, lift_height_m=0.3, lift_duration_s=1.0, min_thrust_margin=0.1)
        self.lift_duration_s = 1.0
        self.last_mission_time_s = 0.0
        self.label_refused = False

    def hover_with_box_norm(self, box_mass_kg: float) -> float:
        return 0.5

    def plan_lift(self, duration_s: float) -> None:
        self.lift_duration_s = duration_s


@pytest.mark.parametrize("carried_n", [-3.0, 0.0, 2.0])
def test_the_pull_ramps_from_what_the_dob_already_carries_whatever_its_sign(carried_n):
    # GIVEN a 0.4 kg prediction on a jaw, the DOB's estimate at 0 N over 3 s of hover, then at the pull's
    # start `carried_n` over it: the closed jaws already hang part of the box on the vehicle (< 0), or the
    # support pushes the gripper up (> 0)
    from types import SimpleNamespace

    from companion.mission import Phase

    cfg = config_for_mode("cdob")
    ts = cfg.sample_time_s
    pull = PredictedPull(0.4, cfg, PullParams(link="jaw"))
    mission = _StubMission()

    def step(phase, t, tau, d_hat_n):
        mission.last_mission_time_s = t
        d_f = pull.pull_force_n(phase, tau, mission)
        pull.observe(t, SimpleNamespace(valid=True, d_hat_n=d_hat_n, z_m=1.0, vz_m_s=0.0, az_m_s2=0.0))
        return d_f

    t = 0.0
    for _ in range(int(3.0 / ts)):
        step(Phase.HOVER, t, 0.0, 0.0)
        t += ts
    step(Phase.GRAB, t, 0.0, carried_n)
    t += ts
    # WHEN the pull runs while the DOB's estimate follows the prediction's shadow (a right prediction in
    # contact: the estimate is Q d_pred)
    d_f, d_pred = [], []
    for k in range(int(0.5 / ts)):
        d_f.append(step(Phase.PULL, t, k * ts, carried_n if k == 0 else pull._shadow_n))
        d_pred.append(pull._d_pred_hist[-1][1])
        t += ts
    # THEN the prediction starts from what the estimate already holds and ends at the box's weight ...
    assert d_pred[0] == pytest.approx(carried_n, abs=1e-9)
    assert d_pred[-1] == pytest.approx(-0.4 * 9.81, rel=1e-6)
    # ... and what is fed forward at the start is nothing: the part already carried is not counted twice
    assert abs(d_f[0]) < 1e-9
    # AND over the pull the feed-forward adds only the rest of the weight (d_f sums to d_pred's change in
    # the shadow's steady state: its largest step is a fraction of what remains)
    assert max(abs(v) for v in d_f) < abs(-0.4 * 9.81 - carried_n) + 1e-9
