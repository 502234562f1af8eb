"""The campaign report's breakdown of the paired ratios by world factor."""

from __future__ import annotations

import pytest

from lab.campaign_report import breakdown, write_report


def test_breakdown_groups_the_ratios_by_a_world_factor():
    # GIVEN five samples' paired ratios and their worlds (two predicted classes)
    world = {0: {"predicted_class": 5}, 1: {"predicted_class": 5}, 2: {"predicted_class": 1},
             3: {"predicted_class": 5}, 4: {"predicted_class": 1}}
    pairs = [(0, 0.5), (1, 0.7), (2, 1.0), (3, 1.2), (4, 1.0)]
    # WHEN they are broken down by the predicted class
    groups = dict(breakdown(pairs, world, "predicted_class"))
    # THEN each class has its own count, median, p90 and fraction worse than the baseline
    assert list(groups) == [1, 5]
    assert groups[1] == {"n": 2, "median": 1.0, "p90": 1.0, "worse": 0.0}
    assert groups[5]["n"] == 3 and groups[5]["median"] == pytest.approx(0.7)
    assert groups[5]["p90"] == pytest.approx(1.1) and groups[5]["worse"] == pytest.approx(1 / 3)


def test_the_report_carries_the_breakdown_of_each_image_mode(tmp_path):
    # GIVEN a minimal campaign document with one image-based mode
    worlds = [{"box_class": c, "predicted_class": c, "box_mass_kg": 0.1 * c, "onset_delay_s": 0.0,
               "release_delay_s": 0.0, "transient_s": 1.0, "shape": s, "missed_grasp": False, "mass_scale": 1.0,
               "thrust_scale": 1.0, "motor_time_constant_s": 0.03, "noise_scale": 1.0, "gust_peak_m_s": 0.0}
              for c, s in ((1, "linear"), (5, "strap"))]
    flights = [{"mode": m, "sample": i, "world": w, "box_induced_peak_m": 0.01} for i, w in enumerate(worlds)
               for m in ("cdob", "idob")]
    doc = {"settings": {"samples_done": 2, "n": 2, "interrupted": False, "seed": 0, "modes": ["cdob", "idob"],
                        "world_file": "warehouse", "engine": "local", "workers": 1},
           "flights": flights, "elapsed_s": 1.0, "flights_per_s": 4.0, "summary": {}, "paired": {}}
    # WHEN the report is written
    write_report(doc, tmp_path, ratios={"idob": [(0, 1.0), (1, 0.5)]}, image_modes=("idob",), figures=False)
    text = (tmp_path / "report.md").read_text()
    # THEN it breaks idob's ratios down by predicted class and by load shape
    assert "idob against the best feedback mode, by predicted class:" in text
    assert "| 5 | 1 | 0.5 | 0.5 | 0 |" in text
    assert "idob against the best feedback mode, by load shape:" in text
    assert "| strap | 1 | 0.5 | 0.5 | 0 |" in text
