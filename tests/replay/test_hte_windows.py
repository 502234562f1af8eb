"""The longest hover and the fastest thrust change of a log (synthetic feeds)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from companion.replay.hte_windows import fastest_thrust_change, longest_hover


def _feed(vz, thrust, valid_from_s=0.0, rate_hz=100.0):
    t = np.arange(len(vz)) / rate_hz
    z = np.zeros_like(t)
    px4_t = t[::10]
    return SimpleNamespace(path="synthetic", t_s=t, vz_ned_m_s=np.asarray(vz, float), vx_m_s=z, vy_m_s=z,
                           thrust_up_norm=np.asarray(thrust, float), px4_t_s=px4_t,
                           px4_valid=px4_t >= valid_from_s, px4_hover_thrust_norm=np.full(px4_t.shape, 0.5))


def test_longest_hover_is_the_longest_calm_stretch_inside_pxs_valid_span():
    # GIVEN: 10 s calm, 2 s climbing, 20 s calm, PX4 valid from 1 s on
    vz = np.r_[np.zeros(1000), -np.ones(200), np.zeros(2000)]
    w = longest_hover(_feed(vz, np.full(vz.size, 0.5), valid_from_s=1.0))
    # THEN: the 20 s stretch is picked
    assert w.kind == "longest hover"
    assert w.t_start_s == pytest.approx(12.0) and w.duration_s == pytest.approx(19.9)  # to PX4's last sample


def test_no_hover_in_a_climb_out():
    # GIVEN: a log that climbs throughout WHEN asked for its hover THEN None
    assert longest_hover(_feed(-np.ones(1000), np.full(1000, 0.6))) is None


def test_fastest_thrust_change_is_centred_on_the_steepest_ramp():
    # GIVEN: thrust flat, a slow ramp at 3 s, a fast step-like ramp (1.0 / s) at 7 s
    t = np.arange(1000) / 100.0
    thr = 0.5 + 0.05 * np.clip(t - 3.0, 0, 1) + 0.3 * np.clip((t - 7.0) / 0.3, 0, 1)
    w = fastest_thrust_change(_feed(np.zeros(1000), thr))
    # THEN: the window sits around 7 s, 2 s wide, with the ramp's rate
    assert w.t_start_s < 7.0 < w.t_end_s and w.duration_s == pytest.approx(2.0, abs=0.02)
    assert w.thrust_rate_1_s == pytest.approx(1.0, rel=0.02)


def test_a_log_without_a_valid_px4_estimate_is_refused():
    # GIVEN: PX4's estimate never valid WHEN a window is asked for THEN a one-line error
    with pytest.raises(ValueError, match="never valid"):
        fastest_thrust_change(_feed(np.zeros(100), np.full(100, 0.5), valid_from_s=99.0))
