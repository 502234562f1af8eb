"""In-process pickup flights, pickup worlds and the pickup campaign's document."""

from __future__ import annotations

import json
import math

import pytest

from companion.control.pipeline import config_for_mode
from companion.pickup import PickupConfig
from lab.pickup import fly_pickup, load_pickup_world, sample_pickup_world, stub_params_for_pickup
from lab.world import WorldError, shipped_world_path

WORLD = sample_pickup_world({}, 0, 0)  # the defaults: a 0.5 kg box, stiff jaw, set-down, PX4 acks


def test_cdob_delivers_in_process_and_the_truth_records_the_lift_off():
    # GIVEN the default pickup world WHEN cdob flies it in-process
    m, rec, truth = fly_pickup(config_for_mode("cdob"), stub_params_for_pickup(WORLD), 3)
    # THEN delivered; the box left the shelf after the grab and touched down on the drop shelf
    assert m["outcome"] == "delivered", m["reason"]
    assert m["grab_mission_s"] < truth["lift_off_mission_s"] < m["grab_mission_s"] + 5.0
    assert truth["box_touchdown_surface_m"] == pytest.approx(0.7)
    assert truth["box_final_height_m"] == pytest.approx(0.7, abs=0.002)
    for key in ("pickup_duration_s", "total_peak_pickup_m", "total_peak_place_m", "saturated_s", "thrust_noise_pct"):
        assert math.isfinite(m[key]), key


def test_an_empty_gripper_is_no_box_to_the_vehicle():
    # GIVEN the same world with the jaws closing on nothing WHEN flown with missed detection off
    m, rec, truth = fly_pickup(config_for_mode("cdob"), stub_params_for_pickup(WORLD, empty=True), 3,
                               pickup=PickupConfig(missed_load_fraction=0.0))
    # THEN the link never carried anything and the box stayed on its shelf
    assert not truth["jaws_took_box"] and math.isnan(truth["lift_off_mission_s"])
    assert float(abs(rec["link_force_n"]).max()) == 0.0
    # AND whatever the mission called (its missed rule is off here: it may fly on as if delivering),
    # the outcome the user sees is a missed pickup
    assert m["mission_outcome"] in ("delivered", "missed") and m["outcome"] == "missed"


def test_shipped_pickup_worlds_load_and_unknown_keys_are_errors(tmp_path):
    # GIVEN the shipped pickup and heavy worlds THEN they load; a typo or a bad choice is refused
    for name in ("pickup", "heavy"):
        assert "pickup" in load_pickup_world(shipped_world_path(name))
    bad = tmp_path / "w.toml"
    bad.write_text('scenario = "pickup"\n[pickup]\nclose_tme_s = 0.3\n')
    with pytest.raises(WorldError, match="close_tme_s"):
        load_pickup_world(bad)
    bad.write_text('scenario = "pickup"\n[pickup]\nlink = ["jaw", "rope"]\n')
    with pytest.raises(WorldError, match="link"):
        load_pickup_world(bad)


def test_a_small_pickup_campaign_writes_every_field(tmp_path):
    # GIVEN two samples of the pickup world WHEN cdob and indi fly them at two lift speeds
    from lab.pickup_campaign import run_pickup_campaign

    doc = run_pickup_campaign(out_dir=tmp_path, world_path=shipped_world_path("pickup"), n=2, seed=5,
                              modes=("cdob", "indi"), lift_speeds=(0.5, 1.0), workers=1, figures=False)
    # THEN campaign.json holds every flight's fields, the summary per mode and speed, and the pareto table
    flights = json.loads((tmp_path / "campaign.json").read_text())["flights"]
    assert len(flights) == 2 * 2 * 2
    for f in flights:
        for key in ("scenario", "outcome", "lift_speed_m_s", "lift_off_mission_s", "pickup_duration_s",
                    "total_peak_pickup_m", "total_peak_place_m", "box_induced_peak_m", "saturated_s",
                    "box_touchdown_speed_m_s", "thrust_noise_pct"):
            assert key in f, key
        if f["outcome"] == "delivered":
            assert f["lift_off_mission_s"] is not None
    assert set(doc["summary"]) == {"cdob@0.5", "cdob@1", "indi@0.5", "indi@1"}
    assert len(doc["pareto"]) == 4 and "pareto" in (tmp_path / "report.md").read_text()
    assert set(doc["paired"]) == {"indi@0.5", "indi@1"}
    assert "paired against cdob" in (tmp_path / "report.md").read_text()


def _flight(mode: str, sample: int, outcome: str, total_m: float, induced_m: float) -> dict:
    return {"mode": mode, "sample": sample, "lift_speed_m_s": 0.5, "outcome": outcome,
            "total_peak_pickup_m": total_m, "total_peak_place_m": total_m, "box_induced_peak_m": induced_m}


def test_the_paired_table_compares_totals_and_box_induced_world_by_world():
    from lab.pickup_campaign import paired_pickup

    # GIVEN three worlds: idob halves cdob's total peak in two, doubles it in the third; in a fourth
    # cdob snagged (no pair); cdob's box-induced peak in world 2 is 0 (floored at 1 mm)
    flights = [_flight("cdob", 0, "delivered", 0.020, 0.010), _flight("idob", 0, "delivered", 0.010, 0.005),
               _flight("cdob", 1, "delivered", 0.040, 0.020), _flight("idob", 1, "delivered", 0.020, 0.010),
               _flight("cdob", 2, "delivered", 0.010, 0.0), _flight("idob", 2, "delivered", 0.020, 0.002),
               _flight("cdob", 3, "snag", 0.300, 0.300), _flight("idob", 3, "delivered", 0.010, 0.010)]
    # WHEN paired against cdob
    row = paired_pickup(flights)["idob@0.5"]
    # THEN three pairs; the total's median ratio 0.5, smaller in 2 of 3
    assert row["n"] == 3
    total = row["total_peak_pickup_m"]
    assert total["ratio_median"] == pytest.approx(0.5) and total["smaller_fraction"] == pytest.approx(2 / 3)
    assert total["diff_median_m"] == pytest.approx(-0.010)
    induced = row["box_induced_peak_m"]  # ratios 0.5, 0.5 and 0.002 / 0.001 (the floor) = 2
    assert induced["ratio_median"] == pytest.approx(0.5) and induced["ratio_p90"] == pytest.approx(1.7)
    assert "cdob@0.5" not in paired_pickup(flights)
    # AND without cdob flown there is nothing to pair
    assert paired_pickup([f for f in flights if f["mode"] == "idob"]) == {}
