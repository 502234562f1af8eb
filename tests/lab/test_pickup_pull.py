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


def test_the_predicted_weight_lifts_the_box_before_the_lift_and_halves_the_pickup_error(tmp_path):
    # GIVEN a 0.5 kg box on a jaw gripper, predicted right
    world = _world(tmp_path)
    # WHEN idob and cdob pull it up in the same world and noise
    m_i, rec_i, _, ff = _fly(world, "idob")
    m_c, rec_c, _, _ = _fly(world, "cdob")
    assert m_i["outcome"] == m_c["outcome"] == "delivered"
    # THEN when the lift reference starts to climb, idob's link already carries most of the box's
    # weight (the shelf the rest), while cdob's carries little of it (the truth's link tension)
    def tension_at_lift_n(m, rec):
        return float(np.interp(m["lift_mission_s"], rec["t_mission_s"], rec["link_force_n"]))

    weight_n = world["box_mass_kg"] * 9.81
    assert tension_at_lift_n(m_i, rec_i) > 0.7 * weight_n, ff.events
    assert tension_at_lift_n(m_c, rec_c) < 0.3 * weight_n
    # AND the total height error over the pickup is at most half of cdob's (the median target)
    assert m_i["total_peak_pickup_m"] <= 0.5 * m_c["total_peak_pickup_m"], (m_i["total_peak_pickup_m"],
                                                                           m_c["total_peak_pickup_m"])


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
    # GIVEN an airframe whose hover thrust with the 0.5 kg box is about 0.83 and a requested 2 m/s lift
    world = _world(tmp_path, thrust_scale=0.85)
    m_i, rec_i, _, ff = _fly(world, "idob", lift_speed_m_s=2.0)
    m_c, _, _, _ = _fly(world, "cdob", lift_speed_m_s=2.0)
    # THEN idob's lift lasts longer than requested (the margin rule) ...
    requested = PickupConfig(lift_speed_m_s=2.0).lift_duration_s
    assert ff.lift_duration_s > requested + 0.1
    assert any("lift slowed" in e for _, e in ff.events)
    # ... its thrust never reaches the limit and the box is delivered
    assert m_i["outcome"] == "delivered" and m_i["saturated_s"] == 0.0
    assert float(np.max(rec_i["thrust_norm"])) < 1.0
    # while feedback alone at the requested speed runs into the thrust limit
    assert m_c["saturated_s"] > 0.0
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
