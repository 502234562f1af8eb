"""The compiled loop of in-process flights flies exactly the Python loop's flight."""

from __future__ import annotations

import dataclasses
import math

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


# ----------------------------------------------------------------------------- robust feed-forward
#: Warehouse samples (campaign seed 7) whose robust flights go down the layer's paths: a ramp
#: release after a measured carry, a missed grasp, a strap released as a cut, a release refitted,
#: a load too small to time. The test checks that the paths are still taken.
ROBUST_SAMPLES = (0, 1, 3, 5, 7)
#: Events (substrings) the picked samples must show between them, and the monitor's rejection,
#: which the warehouse world hardly ever gives: flown with the monitor at its most eager.
ROBUST_PATHS = ("carried load", ": step, onset", "release refit", "too small", "missed grasp")
EAGER_MONITOR = {"monitor_threshold": 0.5, "monitor_tolerance": 0.0}


@pytest.fixture(scope="module")
def robust_tasks(tmp_path_factory):
    """(world, plan) of the picked samples, perceived and planned as the campaign does."""
    from lab.campaign import CampaignSettings, _Perception

    settings = CampaignSettings(out_dir=tmp_path_factory.mktemp("robust"), n=1, seed=7, modes=("cdob", "idob"),
                                progress=False, figures=False)
    perception = _Perception(settings)
    dist = load_world(None)
    out = {}
    for i in ROBUST_SAMPLES:
        w = sample_world(dist, 7, i, t_grasp_s=3.5, t_release_s=13.5)
        out[i] = (w, perception.perceive(7, i, w)[1]["idob"])
    return out


def _fly_robust(w, plan, i, compiled, params=None):
    from companion.idob import robust_feedforward
    from lab.campaign import flight_seed

    cfg = config_for_mode("cdob")
    ff = robust_feedforward(plan.feedforward, cfg, params, kernels=plan.kernels)
    branches = [(0.0, None), (w.box_mass_kg, None), (w.box_mass_kg, ff)]
    out = simulate_payload_hovers(branches, cfg, stub_params_for(w), flight_seed(7, i), compiled=compiled,
                                  duration_s=16.0, t_grasp_s=3.5, t_release_s=13.5)
    return out, ff


def _assert_same_robust_flights(a, ff_a, b, ff_b):
    for ra, rb in zip(a, b):
        assert_same_flight(ra, rb)
    assert ff_a.summary() == ff_b.summary()
    np.testing.assert_array_equal(ff_a._flown, ff_b._flown)
    assert ff_a.residual.__dict__ == ff_b.residual.__dict__
    for da, db in ((ff_a.detector, ff_b.detector), *zip(ff_a._rel_detectors.values(), ff_b._rel_detectors.values())):
        assert (da._n_cal, da._mean, da._var, da._history) == (db._n_cal, db._mean, db._var, db._history)
        assert (da.armed, da.best, da.detection) == (db.armed, db.best, db.detection)
    assert ff_a._rel_res == ff_b._rel_res and (ff_a._settle_sum, ff_a._settle_n) == (ff_b._settle_sum, ff_b._settle_n)
    assert ff_a._res == ff_b._res and ff_a.harm == ff_b.harm


@pytest.fixture(scope="module")
def robust_flights(robust_tasks):
    """Each picked sample's group flown compiled and in Python: {sample: ((runs, ff), (runs, ff))}."""
    return {i: tuple(_fly_robust(w, plan, i, compiled) for compiled in (True, False))
            for i, (w, plan) in robust_tasks.items()}


@pytest.mark.parametrize("i", ROBUST_SAMPLES)
def test_robust_flights_fly_alike_compiled_or_not(robust_flights, i):
    # GIVEN a warehouse sample's no-box run, cdob box run and robust image-based run (one group)
    # WHEN the group is flown with and without the compiled loop
    (a, ff_a), (b, ff_b) = robust_flights[i]
    # THEN every run is the same flight and the feed-forward took the same decisions at the same
    # times, its evidence (records, detectors, residual, monitor) left alike
    _assert_same_robust_flights(a, ff_a, b, ff_b)


def test_the_picked_samples_still_take_the_robust_layers_paths(robust_flights):
    # GIVEN the picked samples' robust flights WHEN their events are read
    events = [e for (_, ff), _ in robust_flights.values() for _, e in ff.summary()["events"]]
    # THEN between them they take every path the comparison is meant to cover
    for path in ROBUST_PATHS:
        assert any(path in e for e in events), f"no picked sample takes the path {path!r} any more"


def test_a_monitor_that_drops_the_hypothesis_flies_alike_compiled_or_not(robust_tasks):
    # GIVEN the strap sample with the monitor at its most eager (it rejects hypotheses)
    import dataclasses as dc

    from companion.control.robust_settings import RobustParams

    w, plan = robust_tasks[3]
    params = dc.replace(RobustParams(), **EAGER_MONITOR)
    # WHEN flown compiled and in Python
    (a, ff_a), (b, ff_b) = (_fly_robust(w, plan, 3, compiled, params) for compiled in (True, False))
    # THEN the monitor acted, and both flights and their decisions are the same
    assert any("monitor" in e for _, e in ff_a.summary()["events"])
    _assert_same_robust_flights(a, ff_a, b, ff_b)


def test_a_release_window_that_ends_first_flies_alike_compiled_or_not(robust_tasks):
    # GIVEN the ramp-release sample with a release window too short to see the onset in
    import dataclasses as dc

    from companion.control.robust_settings import RobustParams

    w, plan = robust_tasks[0]
    params = dc.replace(RobustParams(), release_window_s=0.05)
    # WHEN flown compiled and in Python
    (a, ff_a), (b, ff_b) = (_fly_robust(w, plan, 0, compiled, params) for compiled in (True, False))
    # THEN the window ended without a detection, and both flights and their decisions are the same
    assert any("no release onset detected" in e for _, e in ff_a.summary()["events"])
    _assert_same_robust_flights(a, ff_a, b, ff_b)


def test_a_robust_feedforward_is_quiet_only_where_it_decides_nothing(robust_tasks):
    # GIVEN a fresh robust feed-forward of a sample's plan (grasp command at step 350, release at 1350)
    from companion.control import robust_quiet
    from companion.idob import robust_feedforward

    w, plan = robust_tasks[0]
    ff = robust_feedforward(plan.feedforward, config_for_mode("cdob"), kernels=plan.kernels)
    # WHEN its phases are asked THEN the hover before the grasp is quiet, the commands and the grasp
    # (not yet scaled) are not, and a stretch's packed state is an array only where quiet
    assert robust_quiet.is_quiet(ff, 100, 350, 1350)
    assert not robust_quiet.is_quiet(ff, 350, 350, 1350) and not robust_quiet.is_quiet(ff, 1350, 350, 1350)
    assert not robust_quiet.is_quiet(ff, 400, 350, 1350)
    assert robust_quiet.pack(ff, 400, 350, 1350) is None
    assert not robust_quiet.is_quiet(object(), 100, 350, 1350)
    q = robust_quiet.pack(ff, 100, 350, 1350)
    assert q.shape == (robust_quiet.N_Q,) and q[robust_quiet.Q_PHASE] == robust_quiet.PRE
    # and a stretch that flew nothing leaves the object as it was
    before = (ff._t, ff._g, dict(ff.residual.__dict__), ff.detector._n_cal)
    robust_quiet.absorb(ff, q, *robust_quiet.buffers(ff, 0)[:4], stepped=False)
    assert (ff._t, ff._g, ff.residual.__dict__, ff.detector._n_cal)[1:] == before[1:]


@pytest.mark.parametrize("ticks0, m, n_phys, dt_s, last_time_s", [
    (0, 1, 10, 0.001, 0.0), (3500, 1600, 10, 0.001, 3.499), (12345, 700, 4, 0.0025, 30.86), (7, 50, 1, 0.004, -1.0)])
def test_stretch_intervals_are_the_sample_times_differences(ticks0, m, n_phys, dt_s, last_time_s):
    from lab.compiled_loop import _intervals

    # GIVEN the sample times of m periods of n_phys physics steps, as the noise model takes them
    t = (ticks0 + np.arange(1, m + 1) * n_phys) * dt_s
    # WHEN the compiled stretch computes their intervals and the distinct ones
    dts, which, distinct = _intervals(ticks0, m, n_phys, dt_s, last_time_s)
    # THEN the intervals are the differences, bit for bit, each indexes its value, and the distinct
    # values are those of np.unique (each once)
    np.testing.assert_array_equal(dts, np.diff(t, prepend=last_time_s))
    np.testing.assert_array_equal(distinct[which], dts)
    np.testing.assert_array_equal(np.sort(distinct), np.unique(dts))


def test_the_compiled_cut_monitor_is_the_objects_and_hands_a_rejection_back(robust_tasks):
    # GIVEN the strap sample flown in Python, and the feed-forward as it was before a step of the
    # release taken for a cut that the monitor judges (a copy kept, with that step's output)
    import copy

    from companion.control import robust_quiet as rq
    from companion.control.robust import RobustFeedforward

    w, plan = robust_tasks[3]
    seen = []
    orig = RobustFeedforward.observe

    def observe(self, time_s, output):
        span = self.stretch * self.transient_steps + self._step(self.p.settle_s)
        judged = (self.release_detected and not self.release_pending and self.release_kind == "step" and self.present
                  and self._r is not None and len(self._rel_res) > max(self.release_onset, 0) + 3
                  and self._r <= self.release_onset + span and getattr(output, "valid", False))
        before = copy.deepcopy(self) if judged and len(seen) < 3 else None
        orig(self, time_s, output)
        if before is not None:
            seen.append((before, time_s, output, self.harm, list(self._rel_res)))

    RobustFeedforward.observe = observe
    try:
        _fly_robust(w, plan, 3, compiled=False)
    finally:
        RobustFeedforward.observe = orig
    assert len(seen) == 3
    for before, t, out, harm, rel_after in seen:
        ff = copy.deepcopy(before)
        r = ff._r + 1
        g = r + 1000
        # WHEN the compiled step observes the same output on the packed state
        q = rq.pack(ff, 350 + g, 350, 1350)
        assert q is not None and q[rq.Q_PHASE] == rq.POST
        cal, rel, res_buf, hist, tpl, energy = rq.buffers(ff, 1)
        quiet = rq.quiet_observe(q, g, r, t, out.vz_m_s, out.u_applied_n, out.observer_active, cal, rel, res_buf,
                                 ff._load_arr, hist, tpl, energy)
        rq.absorb(ff, q, cal, rel, res_buf, hist, stepped=True)
        # THEN it is quiet, its statistic is the object's, bit for bit, and so is the record
        assert quiet and math.isfinite(harm) and ff.harm == harm and ff._rel_res == rel_after
        # and a monitor that would reject it leaves the step, and the packed state, to the object
        ff = copy.deepcopy(before)
        q = rq.pack(ff, 350 + g, 350, 1350)
        q[rq.Q_THRESHOLD] = harm - 1.0
        kept = q.copy()
        cal, rel, res_buf, hist, tpl, energy = rq.buffers(ff, 1)
        assert not rq.quiet_observe(q, g, r, t, out.vz_m_s, out.u_applied_n, out.observer_active, cal, rel, res_buf,
                                    ff._load_arr, hist, tpl, energy)
        np.testing.assert_array_equal(q, kept)
