"""World distribution files: sampling is deterministic and in range; bad files fail clearly."""

from __future__ import annotations

import pytest

from lab.world import WorldError, load_world, sample_world, stub_params_for


def test_the_default_world_is_the_documented_warehouse():
    # GIVEN the shipped world WHEN read THEN it holds the documented ranges
    w = load_world()
    assert w["payload"]["box_class"] == [1, 5]
    assert w["payload"]["shape"] == ["smoothstep", "linear", "exponential", "strap"]
    assert w["payload"]["missed_grasp_probability"] == 0.05
    assert w["airframe"]["thrust_scale"] == [0.92, 1.08]
    assert w["wind"]["gust_duration_s"] == [0.5, 2.0]


def test_sampling_is_deterministic_and_in_range():
    # GIVEN the default world
    dist = load_world()
    # WHEN 300 samples are drawn twice (the second time in reverse order)
    a = [sample_world(dist, 7, i) for i in range(300)]
    b = [sample_world(dist, 7, i) for i in reversed(range(300))][::-1]
    # THEN they are identical, differ between samples and seeds, and stay in their ranges
    assert a == b
    assert sample_world(dist, 8, 0) != a[0] and a[1] != a[0]
    for w in a:
        assert w.box_class in range(1, 6)
        assert 0.1 * w.box_class - 0.05 - 1e-12 <= w.box_mass_kg <= 0.1 * w.box_class + 0.05 + 1e-12
        assert 0.0 <= w.onset_delay_s <= 0.4 and 0.0 <= w.release_delay_s <= 0.3 and 0.5 <= w.transient_s <= 1.5
        assert 0.95 <= w.mass_scale <= 1.05 and 0.92 <= w.thrust_scale <= 1.08
        assert 0.02 <= w.motor_time_constant_s <= 0.045 and 0.5 <= w.noise_scale <= 2.0
        assert 0.0 <= w.gust_peak_m_s <= 1.0 and 0.5 <= w.gust_duration_s <= 2.0
        assert 5.0 <= w.gust_start_s <= 15.0 - w.gust_duration_s + 1e-9  # within the carry
    # AND every class, every shape and some missed grasps (5 %) occur
    assert {w.box_class for w in a} == {1, 2, 3, 4, 5}
    assert {w.shape for w in a} == {"smoothstep", "linear", "exponential", "strap"}
    assert 3 <= sum(w.missed_grasp for w in a) <= 30


def test_a_degenerate_range_changes_one_factor_and_keeps_every_other_draw():
    # GIVEN the default world and the same world with the onset delay pinned by a degenerate range
    dist = load_world()
    pinned = {**dist, "payload": {**dist["payload"], "onset_delay_s": [0.0, 0.0]}}
    fixed = {**dist, "payload": {**dist["payload"], "onset_delay_s": 0.0}}
    for i in range(20):
        a, b = sample_world(dist, 7, i).to_dict(), sample_world(pinned, 7, i).to_dict()
        # THEN only the onset delay differs (a paired counterfactual) ...
        assert b["onset_delay_s"] == 0.0
        assert {k: v for k, v in a.items() if k != "onset_delay_s"} == {k: v for k, v in b.items() if k != "onset_delay_s"}
    # ... while a plain fixed number consumes no draw and shifts the keys after it
    assert any(sample_world(fixed, 7, i).transient_s != sample_world(dist, 7, i).transient_s for i in range(20))


def test_a_world_becomes_the_stubs_truth():
    # GIVEN a drawn world WHEN turned into stub parameters THEN each factor lands where it acts
    w = sample_world(load_world(), 3, 5)
    p = stub_params_for(w)
    assert p.airframe.mass_kg == pytest.approx(1.2 * w.mass_scale)
    assert p.airframe.max_thrust_per_rotor_n == pytest.approx(5.886 * w.thrust_scale)
    assert p.airframe.motor_time_constant_s == w.motor_time_constant_s
    assert (p.payload.mass_kg, p.payload.shape, p.payload.onset_delay_s) == (w.box_mass_kg, w.shape, w.onset_delay_s)
    assert p.payload.missed_grasp == w.missed_grasp and p.sensors.noise_scale == w.noise_scale
    assert (p.wind.gust_peak_m_s, p.wind.gust_start_s) == (w.gust_peak_m_s, w.gust_start_s)


def test_fixed_values_and_integer_ranges(tmp_path):
    # GIVEN a file with a fixed class, a fixed shape list and no other keys
    f = tmp_path / "w.toml"
    f.write_text('[payload]\nbox_class = 3\nshape = ["strap"]\n[wind]\ngust_peak_m_s = 0.5\n')
    w = sample_world(load_world(f), 0, 0)
    # THEN the fixed ones are used and the rest is the matched world
    assert (w.box_class, w.shape, w.gust_peak_m_s) == (3, "strap", 0.5)
    assert (w.onset_delay_s, w.transient_s, w.mass_scale, w.missed_grasp) == (0.0, 1.0, 1.0, False)


@pytest.mark.parametrize("text, match", [
    ("[payload]\nbox_mass = 1\n", r"w\.toml: unknown key payload\.box_mass"),
    ("[cargo]\nx = 1\n", r"w\.toml: unknown table \[cargo\]"),
    ("[payload]\nshape = [\"bungee\"]\n", "bungee"),
    ("[payload]\nonset_delay_s = [0.4, 0.1]\n", "lo > hi"),
    ("[payload]\nbox_class = [1, 9]\n", "outside"),
    ("[payload]\ntransient_s = [0.5, 1.0, 2.0]\n", "two numbers"),
    ("[payload\n", "invalid TOML"),
])
def test_bad_world_files_get_clear_errors(tmp_path, text, match):
    # GIVEN a bad world file THEN loading it names the file and the problem
    f = tmp_path / "w.toml"
    f.write_text(text)
    with pytest.raises(WorldError, match=match):
        load_world(f)


def test_a_missing_world_file_is_named(tmp_path):
    with pytest.raises(WorldError, match="nope.toml: cannot read"):
        load_world(tmp_path / "nope.toml")


def test_the_matched_world_is_the_companions_model():
    # GIVEN the shipped matched world, named WHEN sampled
    from companion.control.settings import VehicleModel
    from sitl_stub.params import StubParams

    dist = load_world("matched")
    worlds = [sample_world(dist, 3, i, t_grasp_s=3.5, t_release_s=13.5) for i in range(30)]
    # THEN only the class varies; the load is the class's, on the command, over the assumed 1 s
    # smoothstep; the airframe is the companion's model and nothing else disturbs
    assert {w.box_class for w in worlds} == {1, 2, 3, 4, 5}
    model, stub = VehicleModel(), StubParams()
    for w in worlds:
        assert (w.onset_delay_s, w.release_delay_s, w.transient_s, w.shape) == (0.0, 0.0, 1.0, "smoothstep")
        assert not w.missed_grasp and w.gust_peak_m_s == 0.0 and w.noise_scale == 1.0
        assert (w.mass_scale, w.thrust_scale) == (1.0, 1.0)
        assert w.motor_time_constant_s == model.motor_time_constant_s == stub.airframe.motor_time_constant_s
        assert w.box_mass_kg == pytest.approx(0.1 * w.box_class)


def test_a_shipped_world_is_named_and_a_file_of_that_name_wins(tmp_path, monkeypatch):
    # GIVEN a folder holding a file called "matched" WHEN "matched" is loaded from there THEN the file wins
    (tmp_path / "matched").write_text("[payload]\nbox_class = 2\n")
    monkeypatch.chdir(tmp_path)
    assert load_world("matched")["payload"] == {"box_class": 2}
    # AND elsewhere an unknown name fails naming the shipped worlds
    with pytest.raises(WorldError, match="shipped world is named by one of: warehouse, matched"):
        load_world("harbour")
