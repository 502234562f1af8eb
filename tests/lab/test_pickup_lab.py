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
    # AND the mission, its missed rule off, flies the whole delivery (a load measured a little under zero
    # is no miss), while the outcome the user sees is a missed pickup
    assert m["mission_outcome"] == "delivered" and m["outcome"] == "missed"
    assert math.isfinite(m["total_peak_place_m"])


@pytest.mark.parametrize("seed", range(4))
def test_with_the_missed_rule_off_an_empty_drop_flies_to_its_release(seed):
    # GIVEN the empty gripper on a drop, the missed rule off (the campaigns' empty-gripper runs)
    world = dict(WORLD, delivery="drop")
    m, _, _ = fly_pickup(config_for_mode("cdob"), stub_params_for_pickup(world, empty=True), seed,
                         pickup=PickupConfig(missed_load_fraction=0.0, delivery="drop"))
    # THEN the mission reaches the release, so the post-release peak exists to compare against
    assert m["mission_outcome"] == "delivered", m["reason"]
    assert math.isfinite(m["release_mission_s"]) and math.isfinite(m["total_peak_place_m"])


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


def test_a_pickup_sample_replays_with_its_signals_and_the_campaigns_metrics(tmp_path):
    # GIVEN a finished two-world pickup campaign with labels (idob flies the predicted pull)
    from companion.cli import main as cli_main
    from lab.campaign import replay_sample
    from lab.pickup_campaign import replay_pickup_sample, run_pickup_campaign

    doc = run_pickup_campaign(out_dir=tmp_path, world_path=shipped_world_path("pickup"), n=2, seed=5,
                              modes=("cdob", "idob"), workers=1, figures=False, label_fraction=1.0,
                              mislabel_fraction=0.5)
    # WHEN sample 1 is flown again through the campaign command's --replay-sample
    assert cli_main(["campaign", "--replay-sample", str(tmp_path), "1"]) == 0
    folder = tmp_path / "sample_1"
    # THEN every mode's flight is the campaign's (the same world, photo and seeds) ...
    again = json.loads((folder / "flights.json").read_text())["flights"]
    before = {f["mode"]: f for f in doc["flights"] if f["sample"] == 1}
    assert {f["mode"] for f in again} == set(before)
    for f in again:
        assert f["outcome"] == before[f["mode"]]["outcome"]
        assert f["total_peak_pickup_m"] == pytest.approx(before[f["mode"]]["total_peak_pickup_m"], rel=1e-9)
        assert f["label_check"] == before[f["mode"]]["label_check"]
    # ... with its signals per step, the mission phase included
    lines = (folder / "idob@0.5.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert header[0] == "t_mission_s" and header[-1] == "phase" and "d_f_n" in header
    assert {row.split(",")[-1] for row in lines[1:]} >= {"hover", "pull", "lift"}
    # AND a sample outside the campaign, or a folder that is not one, is a clear error
    with pytest.raises(ValueError, match="outside 0..1"):
        replay_pickup_sample(tmp_path, 2)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "campaign.json").write_text(json.dumps({"scenario": "pickup", "settings": {}}))
    with pytest.raises(ValueError, match="not a pickup campaign"):
        replay_pickup_sample(tmp_path / "bad", 0)
    # AND the hover campaigns' replay names the pickup one instead of failing on a missing key
    with pytest.raises(ValueError, match="replay_pickup_sample"):
        replay_sample(tmp_path, 0)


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


# ----------------------------------------------------------------------------- the label's check in flight
def _idob_flight(world: dict, declared_kg: float | None, seed: int = 3):
    """idob's pull made for ``declared_kg`` (the label read), the label checked by the mission (CNN: 0.5 kg)."""
    from companion.pickup_pull import PredictedPull, PullParams

    cfg = config_for_mode("cdob")
    mass = 0.5 if declared_kg is None else declared_kg
    ff = PredictedPull(mass, cfg, PullParams(link=world["link"]))
    m, rec, truth = fly_pickup(cfg, stub_params_for_pickup(world), seed, pickup=PickupConfig(grab_hold="measured"),
                               feedforward=ff, predicted_box_mass_kg=mass, label_declared_kg=declared_kg,
                               label_fallback_kg=0.5)
    return m, ff, truth


@pytest.mark.parametrize("box_class, declared_kg", [(5, 0.2), (5, 0.3), (2, 0.5)])
def test_a_mislabelled_box_is_caught_by_the_pull_and_flown_safely(box_class, declared_kg):
    # GIVEN a box on a stiff jaw whose label is off by more than one class (lighter or heavier), and
    # idob's pull made for the label's declared mass
    world = sample_pickup_world({"payload": {"box_class": box_class}}, 0, 0)
    m, ff, truth = _idob_flight(world, declared_kg)
    # THEN the check refused the label: against the load measured with the box hanging, or earlier
    # against a bound on it the truth respects (a load held before lift-off is at most the weight,
    # the pull at lift-off at least it)
    check = m["label_check"]
    assert check["outcome"] == "refused"
    true_kg = world["box_mass_kg"]
    if check["bound"] == "value":
        assert check["stage"] == "held" and check["measured_mass_kg"] == pytest.approx(true_kg, abs=0.05)
    elif check["bound"] == "at_least":
        assert check["stage"] in ("grab", "pull", "lift") and declared_kg < check["measured_mass_kg"] <= true_kg + 0.05
        assert check["mission_s"] < truth["lift_off_mission_s"] + 0.15   # judged on the load before the box left
    else:
        assert check["stage"] == "lift_off" and true_kg - 0.05 <= check["measured_mass_kg"] < declared_kg
    # AND the feed-forward made for the declared mass was withdrawn (or never acted: a box predicted
    # under the plan's threshold), and the box was delivered without a crash (the stub's truth)
    # (or, refused at the lift-off by the plan's own pull, it keeps the lift-off level it measured)
    held_level = any("lighter than predicted in the pull" in e for e in ff.summary()["events"])
    assert ff.summary()["withdrawn"] or not ff.active or (check["stage"] == "lift_off" and held_level)
    assert not m["crashed"] and m["outcome"] == "delivered"
    assert truth["jaws_took_box"] and truth["box_final_height_m"] == pytest.approx(0.7, abs=0.01)


def test_a_true_label_passes_the_check_and_changes_nothing_in_the_flight():
    # GIVEN the default 0.5 kg box WHEN idob flies it with a true label, and with no label at all
    world = sample_pickup_world({}, 0, 0)
    with_label, ff, _ = _idob_flight(world, world["box_mass_kg"])
    without, _, _ = _idob_flight(world, None)
    # THEN the label agrees with the load, the feed-forward is kept, and the flight is the same one
    assert with_label["label_check"]["outcome"] == "consistent" and not ff.summary()["withdrawn"]
    assert without["label_check"] is None
    assert with_label["total_peak_pickup_m"] == without["total_peak_pickup_m"]
    assert with_label["outcome"] == without["outcome"] == "delivered"


def test_a_labelled_pickup_campaign_records_the_check_per_flight_judged_from_the_truth(tmp_path):
    from lab.pickup_campaign import label_error_classes, run_pickup_campaign

    # GIVEN four worlds whose boxes are all labelled, every label wrong (seed 11: four labels read,
    # one of them on a missed grasp) WHEN cdob and idob fly them
    doc = run_pickup_campaign(out_dir=tmp_path, world_path=shipped_world_path("pickup"), n=4, seed=11,
                              modes=("cdob", "idob"), workers=1, figures=False, label_fraction=1.0,
                              mislabel_fraction=1.0)
    flights = json.loads((tmp_path / "campaign.json").read_text())["flights"]
    assert doc["settings"]["label_fraction"] == 1.0
    # THEN each flight with a label read checked that label (the one read off the photo), none crashed
    for f in flights:
        read = f["perception"]["label_read_mass_kg"]
        assert (f["label_check"] is None) == (read is None)
        if read is not None:
            assert f["label_check"]["declared_mass_kg"] == read
        assert f["outcome"] != "crashed"
    # AND every wrong label more than one class off on a box the jaws took was refused
    far = [f for f in flights if f["label_check"] and f["jaws_took_box"]
           and label_error_classes(f["label_check"]["declared_mass_kg"], f["world"]["box_mass_kg"]) > 1]
    assert far and all(f["label_check"]["outcome"] == "refused" for f in far)
    # AND the summary counts the flights by their truth: the missed grasps apart from the labels
    for key, row in doc["label_checks"].items():
        mode = key.split("@")[0]
        mine = [f for f in flights if f["mode"] == mode and f["label_check"]]
        assert row["labels_read"] == len(mine)
        assert row["jaws_empty"]["n"] == sum(1 for f in mine if not f["jaws_took_box"])
        assert row["more_than_one_class_off"]["n"] == len([f for f in far if f["mode"] == mode])
        assert row["more_than_one_class_off"]["refused"]["rate"] == 1.0
        assert row["true"]["n"] == 0


def test_label_check_summary_rates_carry_wilson_intervals():
    from lab.pickup_campaign import label_check_summary

    # GIVEN 20 flights of one mode: 10 labels two classes off (9 refused), 10 true labels (1 refused)
    def f(sample, declared, outcome):
        return {"mode": "idob", "sample": sample, "lift_speed_m_s": 0.5, "outcome": "delivered", "jaws_took_box": True,
                "world": {"box_mass_kg": 0.3}, "total_peak_pickup_m": 0.02,
                "label_check": {"outcome": outcome, "declared_mass_kg": declared}}
    flights = [f(i, 0.5, "refused" if i < 9 else "consistent") for i in range(10)]
    flights += [f(10 + i, 0.3, "refused" if i == 0 else "consistent") for i in range(10)]
    row = label_check_summary(flights)["idob@0.5"]
    # THEN 9/10 caught with the 95 % Wilson interval, 1/10 true labels refused
    far = row["more_than_one_class_off"]["refused"]
    assert (far["k"], far["n"]) == (9, 10) and far["ci95"][0] == pytest.approx(0.596, abs=1e-3)
    assert row["true"]["refused"]["k"] == 1 and row["one_class_off"]["n"] == 0


@pytest.mark.soak
def test_mislabelled_boxes_are_caught_in_at_least_95_percent_of_checked_pulls(tmp_path):
    from lab.pickup_campaign import run_pickup_campaign

    # GIVEN 60 pickup worlds, every box labelled and every label wrong (seed 13) WHEN idob flies them
    doc = run_pickup_campaign(out_dir=tmp_path, world_path=shipped_world_path("pickup"), n=60, seed=13,
                              modes=("idob",), workers=1, figures=False, label_fraction=1.0, mislabel_fraction=1.0)
    row = doc["label_checks"]["idob@0.5"]
    far = row["more_than_one_class_off"]
    # THEN (the requirement) labels more than one class off are caught in >= 95 % of the pulls that
    # reached the check, and no flight crashed
    assert far["checked"] >= 10
    assert far["refused"]["rate"] >= 0.95
    assert all(row[cat]["crashed"] == 0 for cat in ("true", "one_class_off", "more_than_one_class_off"))
    assert doc["summary"]["idob@0.5"]["outcomes"]["crashed"]["k"] == 0
