"""Campaigns: identical flights whatever the engine and worker count; files and summaries; replay."""

from __future__ import annotations

import json
import math

import pytest

from lab.campaign import CampaignSettings, replay_sample, run_campaign, summarise, thrust_noise_pct

FIGURES = ("crashed", "min_z_m", "box_induced_peak_m", "peak_err_m", "thrust_noise_pct", "world", "seed")


def _run(tmp_path, name, **kw):
    s = CampaignSettings(out_dir=tmp_path / name, n=3, seed=11, modes=("cdob", "idob"), progress=False,
                         figures=False, **kw)
    return run_campaign(s)


def _figures(doc):
    return [(f["mode"], f["sample"], *(json.dumps(f[k], sort_keys=True) for k in FIGURES)) for f in doc["flights"]]


def test_same_seed_gives_identical_flights_on_one_worker_two_workers_and_ray(tmp_path):
    # GIVEN the same campaign seed
    pytest.importorskip("ray")
    one = _run(tmp_path, "one", workers=1)
    two = _run(tmp_path, "two", workers=2)
    ray_two = _run(tmp_path, "ray", workers=2, engine="ray")
    # THEN every flight figure is identical whatever the engine and worker count
    assert len(one["flights"]) == 6
    assert _figures(one) == _figures(two) == _figures(ray_two)
    # AND the files hold the documented sections and per-flight world records
    doc = json.loads((tmp_path / "one" / "campaign.json").read_text())
    assert {"settings", "world", "flights", "summary", "paired", "elapsed_s", "flights_per_s"} <= set(doc)
    w = doc["flights"][0]["world"]
    assert {"box_class", "predicted_class", "box_mass_kg", "onset_delay_s", "release_delay_s", "transient_s", "shape",
            "missed_grasp", "mass_scale", "thrust_scale", "motor_time_constant_s", "noise_scale", "gust_peak_m_s",
            "gust_duration_s"} <= set(w)
    assert set(doc["summary"]["cdob"]["box_induced_peak_m"]) == {"median", "p90", "p99", "max"}
    assert doc["paired"]["cdob"]["ratio_median"] == 1.0 and doc["paired"]["cdob"]["worse_fraction"] == 0.0
    assert (tmp_path / "one" / "report.md").read_text().startswith("# Campaign")


def test_a_missed_grasp_leaves_the_feedback_loop_without_box_induced_error(tmp_path):
    # GIVEN a world where the gripper always misses
    world = tmp_path / "missed.toml"
    world.write_text("[payload]\nmissed_grasp_probability = 1.0\n")
    doc = run_campaign(CampaignSettings(out_dir=tmp_path / "m", n=1, seed=2, modes=("cdob", "idob-scheduled", "idob"),
                                        world_path=world, workers=1, progress=False, figures=False))
    by = {f["mode"]: f for f in doc["flights"]}
    # THEN the conventional DOB flies exactly its no-box flight, the scheduled plan (flown for a
    # box that is not there) pulls the vehicle up by centimetres, the robust one cancels part of it
    assert by["cdob"]["box_induced_peak_m"] == 0.0
    assert by["idob-scheduled"]["box_induced_peak_m"] > 0.02
    assert by["idob"]["box_induced_peak_m"] < by["idob-scheduled"]["box_induced_peak_m"]
    # AND the paired ratio of a missed grasp compares the height-error peaks
    assert doc["paired"]["idob"]["n_missed"] == 1
    assert doc["paired"]["idob"]["ratio_median"] == pytest.approx(by["idob"]["peak_err_m"] / by["cdob"]["peak_err_m"])
    # AND the replay of that sample flies the same figures and writes the signals
    folder = replay_sample(tmp_path / "m", 0)
    again = {f["mode"]: f for f in json.loads((folder / "flights.json").read_text())["flights"]}
    assert again["idob"]["box_induced_peak_m"] == pytest.approx(by["idob"]["box_induced_peak_m"], abs=1e-12)
    assert (folder / "idob.csv").read_text().startswith("t_s,")


def test_summaries_and_thrust_noise():
    # GIVEN two samples of two modes
    fl = [{"mode": m, "sample": s, "crashed": False, "box_induced_peak_m": p, "thrust_noise_pct": 1.0}
          for m, s, p in (("cdob", 0, 0.04), ("idob", 0, 0.002), ("cdob", 1, 0.05), ("idob", 1, 0.1))]
    summary, paired = summarise(fl)
    # THEN ratios pair sample by sample against the feedback baseline
    assert paired["idob"]["ratio_median"] == pytest.approx((0.05 + 2.0) / 2)
    assert paired["idob"]["worse_fraction"] == 0.5
    assert summary["idob"]["box_induced_peak_m"]["max"] == 0.1
    # AND the thrust noise is the std over the 2 s before the grasp in % of the mean
    import numpy as np

    t = np.arange(0, 5, 0.01)
    th = 0.5 + 0.01 * np.sign(np.sin(2 * np.pi * 10 * t + 0.1))
    assert thrust_noise_pct(t, th, 4.0) == pytest.approx(2.0, rel=0.02)
    assert math.isnan(thrust_noise_pct(t, th, 0.0))
