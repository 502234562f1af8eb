"""The compiled loop of in-process flights flies exactly the Python loop's flight."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.control.pipeline import config_for_mode
from lab.inprocess import OfflineResult, _Flight, simulate_payload_hover, simulate_payload_hovers
from lab.world import load_world, sample_world, stub_params_for
from sitl_stub.params import SensorNoise, StubParams


def assert_same_flight(a: OfflineResult, b: OfflineResult) -> None:
    for f in dataclasses.fields(OfflineResult):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray):
            np.testing.assert_array_equal(va, vb, err_msg=f.name)
        else:
            assert va == vb, f.name


def _world(i: int) -> StubParams:
    return stub_params_for(sample_world(load_world(None), 3, i, t_grasp_s=2.0, t_release_s=6.0))


CASES = {
    "cdob, default stub": dict(mode="cdob"),
    "cdob-paper (height DOB)": dict(mode="cdob-paper"),
    "cdob-acc, no noise": dict(mode="cdob-acc", stub=StubParams(sensors=SensorNoise.none())),
    "feed-forward sequences, late load": dict(mode="cdob", feedforward_grasp_n=np.linspace(0.0, -3.0, 120),
                                              feedforward_release_n=np.linspace(-3.0, 0.0, 80),
                                              feedforward_lead_steps=10, load_delay_s=0.2),
    **{f"warehouse world {i}": dict(mode="cdob", stub=_world(i)) for i in range(4)},
}


@pytest.mark.parametrize("case", list(CASES))
def test_compiled_stretches_fly_the_python_loops_flight_value_for_value(case):
    # GIVEN a flight setting (worlds drawn from the shipped warehouse distribution: strap, gusts,
    # missed grasps, airframe mismatch among them)
    kw = dict(CASES[case])
    mode, stub = kw.pop("mode"), kw.pop("stub", None)
    fly = dict(duration_s=8.0, t_grasp_s=2.0, t_release_s=6.0, payload_mass_kg=0.4, **kw)
    # WHEN it is flown with and without the compiled loop
    a = simulate_payload_hover(config_for_mode(mode), stub, 7, compiled=True, **fly)
    b = simulate_payload_hover(config_for_mode(mode), stub, 7, compiled=False, **fly)
    # THEN every recorded signal is the same, to the last bit
    assert_same_flight(a, b)
    assert np.all(a.valid) and not a.crashed


def test_branches_fly_alike_compiled_or_not():
    # GIVEN a no-box run and two box runs sharing their start (the campaign's sample)
    branches = [(0.0, None), (0.5, None), (0.3, None)]
    # WHEN flown together with and without the compiled loop
    fly = dict(duration_s=6.0, t_grasp_s=2.0, t_release_s=4.5)
    a = simulate_payload_hovers(branches, config_for_mode("cdob"), _world(1), 5, **fly)
    b = simulate_payload_hovers(branches, config_for_mode("cdob"), _world(1), 5, compiled=False, **fly)
    # THEN each branch is the same flight
    for ra, rb in zip(a, b):
        assert_same_flight(ra, rb)


@pytest.mark.parametrize("mode, settings, compiled", [
    ("cdob", {}, True),
    ("cdob-paper", {}, True),
    ("hte", {}, False),
    ("none", {}, False),
    ("cdob", {"takeoff_s": 2.0}, False),
    ("cdob", {"link_delay_steps": (1, 1)}, False),
])
def test_the_compiled_loop_is_used_only_where_it_flies_the_same_steps(mode, settings, compiled):
    # GIVEN a flight WHEN it is set up THEN it uses the compiled loop only for a cdob pipeline with
    # no take-off profile and no link model
    flight = _Flight(config_for_mode(mode), None, 1, duration_s=1.0, **settings)
    assert flight.compiled is compiled


def test_the_pipelines_counters_and_memory_agree_after_a_compiled_stretch():
    # GIVEN two flights, one compiled WHEN both fly 300 steps
    a = _Flight(config_for_mode("cdob"), None, 2, duration_s=4.0)
    b = _Flight(config_for_mode("cdob"), None, 2, duration_s=4.0, compiled=False)
    for f in (a, b):
        f.advance(300, None, [], shared=False)
    # THEN the pipeline and the simulator are left in the same state (a Python step continues alike)
    pa, pb = a.pipeline, b.pipeline
    assert pa.sample_stats == pb.sample_stats and pa.sample_stats.accepted == 300
    assert list(pa._u_history) == list(pb._u_history)
    assert (pa._prev_thrust_norm, pa._prev_u_applied_n, pa.liftoff.force_n) == (
        pb._prev_thrust_norm, pb._prev_u_applied_n, pb.liftoff.force_n)
    np.testing.assert_array_equal(pa._screen_state, pb._screen_state)
    assert a.sim.time_s == b.sim.time_s and a.sim.attitude_target == b.sim.attitude_target
    np.testing.assert_array_equal(a.sim.measure_array(), b.sim.measure_array())
    assert a.sim._noise._last_time_s == b.sim._noise._last_time_s
