"""The companion's own prior about the box's load (shape and timing)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.control.profile import DisturbanceProfile
from mavkit.config import ConfigError, from_mapping

G = 9.81


@pytest.mark.parametrize("mass_kg", [0.0, 0.1, 0.5])
def test_default_profile_shape_and_values(mass_kg: float) -> None:
    # GIVEN the default prior and mission (carry 10 s, 1 s smoothstep, 100 Hz)
    d = DisturbanceProfile().box_force_n(mass_kg)
    # THEN 1100 samples: 0 at the grasp command, the full weight while carried, ~0 after the release
    assert d.shape == (1100,)
    assert d[0] == 0.0
    assert d[100] == pytest.approx(-mass_kg * G)
    assert d[999] == pytest.approx(-mass_kg * G)
    assert abs(d[-1]) <= 1e-3 * max(mass_kg, 1e-9) * G + 1e-12
    assert np.all(d <= 0.0)
    assert np.all(np.diff(d[:100]) <= 0) and np.all(np.diff(d[1000:]) >= 0)


@pytest.mark.parametrize("shape", ["smoothstep", "linear", "exponential"])
def test_every_shape_ramps_from_zero_to_one_over_the_transient(shape: str) -> None:
    # GIVEN a prior of that shape with a 0.5 s transient
    prior = DisturbanceProfile(shape=shape, transient_s=0.5)
    t = np.linspace(-0.2, 0.8, 1001)
    f = prior.fraction(t)
    # THEN 0 before the onset, 1 from the end of the transient, monotone in between
    assert np.all(f[t <= 0] == 0.0)
    assert np.allclose(f[t >= 0.5], 1.0)
    assert np.all(np.diff(f) >= -1e-12)
    # AND the smoothstep is at half its ramp at half the transient
    if shape == "smoothstep":
        assert prior.fraction(0.25) == pytest.approx(0.5)


def test_onset_and_release_delays_shift_the_profile_by_whole_samples() -> None:
    # GIVEN a prior expecting the load 0.2 s after the grasp command and 0.1 s after the release
    base = DisturbanceProfile().box_force_n(0.3, n_samples=1300)
    late = DisturbanceProfile(onset_delay_s=0.2, release_delay_s=0.1).box_force_n(0.3, n_samples=1300)
    # THEN the rise is the default one 20 samples later, the fall 10 samples later
    assert np.allclose(late[20:520], base[:500])
    assert np.all(late[:21] == 0.0)
    assert np.allclose(late[1010:1200], base[1000:1190])


@pytest.mark.parametrize("mapping, match", [
    ({"transient_s": 0.0}, "transient_s"),
    ({"onset_delay_s": -0.1}, "onset_delay_s"),
    ({"shape": "strap"}, "shape"),
    ({"bogus": 1}, "unknown key"),
])
def test_bad_profile_settings_are_refused_with_the_field_named(mapping, match) -> None:
    with pytest.raises(ConfigError, match=match):
        from_mapping(DisturbanceProfile, mapping)


def test_box_force_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="mass_kg"):
        DisturbanceProfile().box_force_n(-0.1)
    with pytest.raises(ValueError, match="t_carry_s"):
        DisturbanceProfile().box_force_n(0.1, t_carry_s=0.0)
