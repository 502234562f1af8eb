"""The DOB over a delayed link (in-process): pairing samples with what the vehicle flew.

The requirement is the link acceptance's: the true height never below 0.8 m after take-off (hover
at 1.0 m, 0.5 kg box) and no crash. Judged from the simulator's truth.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.control.pipeline import ControlPipeline, config_for_mode
from lab.inprocess import simulate_payload_hover

MIN_HEIGHT_M = 0.8
BOX_KG = 0.5


def _fly(seed: int, delay=(0, 0), jitter=(0, 0), **cfg):
    r = simulate_payload_hover(config_for_mode("cdob", **cfg), seed=seed, duration_s=22.0, payload_mass_kg=BOX_KG,
                               link_delay_steps=delay, link_jitter_steps=jitter)
    return float(r.pos_m[300:, 2].min()), r.crashed, r


def test_80_ms_round_trip_sinks_the_unpaired_dob_and_the_paired_one_holds():
    # GIVEN a fixed 40 ms each way (80 ms round trip, vehicle time)
    # WHEN the DOB pairs samples with the previous command THEN the vehicle goes down
    low, crashed, _ = _fly(1, delay=(4, 4))
    assert crashed or low < MIN_HEIGHT_M
    # WHEN it is told the round trip THEN it holds the box above the floor
    low, crashed, _ = _fly(1, delay=(4, 4), link_delay_s=0.08)
    assert not crashed and low > MIN_HEIGHT_M


@pytest.mark.parametrize("seed", [1, pytest.param(2, marks=pytest.mark.soak), pytest.param(3, marks=pytest.mark.soak)])
def test_80_ms_jitter_each_way_with_reordering_holds(seed):
    # GIVEN 0-80 ms of uniform jitter each way (packets reordered), mean round trip 80 ms
    # WHEN the DOB is told the mean round trip THEN no crash and the floor holds
    low, crashed, _ = _fly(seed, jitter=(8, 8), link_delay_s=0.08)
    assert not crashed and low > MIN_HEIGHT_M


def test_round_trips_inside_the_free_band_fly_exactly_as_before():
    # GIVEN a link round trip within link_delay_free_s (pairing rounds to whole periods)
    cfg = config_for_mode("cdob")
    inside = cfg.link_delay_free_s + 0.4 * cfg.sample_time_s
    _, _, before = _fly(4, delay=(1, 1))
    _, _, told = _fly(4, delay=(1, 1), link_delay_s=inside)
    # THEN pairing is unchanged: the flights are identical to the last bit
    assert np.array_equal(before.d_hat_n, told.d_hat_n, equal_nan=True)
    assert np.array_equal(before.pos_m, told.pos_m)


def test_set_link_delay_ignores_nonsense_and_caps():
    p = ControlPipeline(config_for_mode("cdob"))
    p.set_link_delay(0.1)
    assert p.link_delay_s == pytest.approx(0.1)
    for bad in (math.nan, -0.01, math.inf):
        p.set_link_delay(bad)
        assert p.link_delay_s == pytest.approx(0.1)
    p.set_link_delay(7.0)
    assert p.link_delay_s == pytest.approx(0.5)


@pytest.mark.parametrize("kw", [{"link_delay_steps": (-1, 0)}, {"link_jitter_steps": (0, 1.5)},
                                {"link_delay_steps": (1, 2, 3)}])
def test_bad_link_models_are_refused(kw):
    with pytest.raises(ValueError, match="link_delay_steps and link_jitter_steps"):
        simulate_payload_hover(config_for_mode("cdob"), duration_s=1.0, **kw)


def test_jitter_reorders_and_the_pipeline_drops_the_stale_samples():
    # GIVEN heavy jitter WHEN flown THEN some steps saw only stale samples (held) yet no crash
    low, crashed, r = _fly(5, jitter=(6, 6), link_delay_s=0.06)
    assert not crashed and low > MIN_HEIGHT_M
    assert (~r.valid).sum() > 0
