"""Compensator strategies: timing-true DOB under lost and jittered samples, dropped samples, lift-off."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.control.baseline import Reference
from companion.control.compensators import DobCompensator, FixedRateClock, LiftoffAssistParams, StepInput
from companion.control.dob import DobParams
from companion.control.pipeline import ControlPipeline, PipelineConfig, VehicleSample, config_for_mode

M_KG, G = 1.2, 9.81
BOX_N = -4.905
HOVER_Q = (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))
REF = Reference((1.0, 1.0, 1.0), yaw_rad=0.0)


def _box_force(t: float) -> float:
    """A box's weight building up smoothly over 1 s from t = 1 s."""
    u = min(max(t - 1.0, 0.0), 1.0)
    return BOX_N * u * u * (3.0 - 2.0 * u)


def _trajectory(times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Height, velocity and acceleration of m z'' = d(t) (force held at m g), fine Euler grid."""
    fine = np.arange(0.0, times[-1] + 0.0002, 0.0001)
    acc = np.array([_box_force(t) for t in fine]) / M_KG
    vel = np.concatenate([[0.0], np.cumsum(acc[:-1]) * 0.0001])
    pos = 1.0 + np.concatenate([[0.0], np.cumsum(vel[:-1]) * 0.0001])
    return np.interp(times, fine, pos), np.interp(times, fine, vel), np.interp(times, fine, acc)


def _run(plant_input: str, times: np.ndarray) -> np.ndarray:
    comp = DobCompensator(DobParams(plant_input=plant_input, q_bandwidth_hz=2.0), mass_kg=M_KG)
    z, vz, az = _trajectory(times)
    out = np.empty(times.size)
    prev = math.nan
    for k, t in enumerate(times):
        dt = 0.01 if k == 0 else t - prev
        out[k] = comp.update(StepInput(t, dt, z[k], vz[k], az[k], 0.0, M_KG * G, 0.5, 0.0, 0.0, True, k == 0)).d_hat_n
        prev = t
    return out


@pytest.mark.parametrize("plant_input", ["height", "velocity", "acceleration"])
def test_dob_with_30_percent_loss_and_jitter_tracks_the_uniform_estimate(plant_input):
    # GIVEN a box's weight building up over 1 s, sampled uniformly at 100 Hz, and the same flight
    # with 30 % of the samples lost and +-3 ms of timestamp jitter on the rest
    rng = np.random.default_rng(7)
    uniform = np.arange(0.0, 4.0, 0.01)
    keep = rng.random(uniform.size) >= 0.3
    keep[0] = True
    lossy = uniform[keep] + rng.uniform(-0.003, 0.003, keep.sum()) * (np.arange(keep.sum()) > 0)
    lossy = np.maximum.accumulate(lossy + 1e-9 * np.arange(lossy.size))
    # WHEN the DOB compensator runs on both
    ref = _run(plant_input, uniform)
    got = _run(plant_input, lossy)
    # THEN at every lossy sample the estimate is within 5 % of the box weight of the uniform one
    ref_at = np.interp(lossy, uniform, ref)
    assert np.max(np.abs(got - ref_at)) <= 0.05 * abs(BOX_N)
    # AND both settle on the box weight
    assert abs(got[-1] - BOX_N) <= 0.02 * abs(BOX_N)


def test_fixed_rate_clock_counts_ticks_without_drift_and_reanchors_after_long_gaps():
    # GIVEN a 10 ms clock that bridges up to 0.5 s
    clock = FixedRateClock(0.01, 0.5)
    clock.reset(0.0)
    # WHEN samples come early, late and after a lost one THEN the tick counts follow vehicle time
    assert [clock.advance(t) for t in (0.004, 0.013, 0.021, 0.04, 0.05)] == [0, 1, 1, 2, 1]
    # AND a 2 s gap re-anchors (-1) instead of bridging 200 ticks
    assert clock.advance(2.05) == -1 and clock.advance(2.06) == 1


def _sample(z_up: float, vz_up: float = 0.0) -> VehicleSample:
    return VehicleSample((1.0, 1.0, -z_up), (0.0, 0.0, -vz_up), HOVER_Q)


@pytest.mark.parametrize("plant_input", ["height", "velocity"])
def test_restart_after_a_long_gap_is_bumpless_while_the_vehicle_climbs(plant_input):
    # GIVEN a DOB on a vehicle climbing steadily at 0.16 m/s with no disturbance (force m g)
    comp = DobCompensator(DobParams(plant_input=plant_input, q_bandwidth_hz=2.0), mass_kg=M_KG)
    vz = 0.16

    def step(t, first=False):
        inp = StepInput(t, 0.01, 1.0 + vz * t, vz, 0.0, 0.0, M_KG * G, 0.5, 0.0, 0.0, True, first)
        return comp.update(inp).d_hat_n

    before = [step(0.01 * k, k == 0) for k in range(300)]
    # WHEN the samples stop for 0.7 s (beyond the 0.5 s bridged: the filters restart) and resume
    after = [step(3.7 + 0.01 * k) for k in range(100)]
    # THEN the estimate stays where it was (the restart at the measured climb rate has no step;
    # restarting the velocity input at 0 put a 3 N kick into a real-time flight)
    assert abs(before[-1]) < 0.05
    assert max(abs(d) for d in after) < 0.05, max(after, key=abs)


def test_reordered_duplicate_jumped_and_implausible_samples_are_dropped_and_counted():
    # GIVEN a pipeline flying a steady hover at 100 Hz
    pipe = ControlPipeline(config_for_mode("cdob"))
    for k in range(10):
        assert pipe.step(0.01 * (k + 1), _sample(1.0), REF).valid
    t = 0.10
    # WHEN a duplicate, a reordered, a time-jumped and a physically impossible sample arrive
    outs = [pipe.step(t, _sample(1.0), REF), pipe.step(t - 0.03, _sample(1.0), REF),
            pipe.step(t + 5.0, _sample(1.0), REF), pipe.step(t + 0.01, _sample(3.0), REF)]
    # THEN each is dropped (not a controller failure) and counted by kind
    assert all(not o.valid and o.dropped for o in outs)
    st = pipe.sample_stats
    assert (st.duplicate, st.reordered, st.time_jump, st.implausible) == (1, 1, 1, 1)
    # AND the next good sample is flown
    assert pipe.step(t + 0.02, _sample(1.0), REF).valid
    assert st.accepted == 11


def test_a_stream_that_jumped_in_time_is_accepted_again_after_consistent_samples():
    # GIVEN a hover, then the vehicle clock jumps 10 s ahead and stays there
    pipe = ControlPipeline(config_for_mode("cdob"))
    for k in range(5):
        pipe.step(0.01 * (k + 1), _sample(1.0), REF)
    outs = [pipe.step(10.0 + 0.01 * k, _sample(1.0), REF) for k in range(5)]
    # THEN the first resync_samples - 1 are dropped, then the stream is flown again
    n = pipe.config.safety.resync_samples
    assert [o.valid for o in outs] == [False] * (n - 1) + [True] * (5 - n + 1)
    assert pipe.sample_stats.resyncs == 1


def test_persistent_drops_become_invalid_outputs():
    # GIVEN a pipeline whose stream keeps repeating one stale time stamp
    cfg = dataclasses.replace(PipelineConfig(), safety=dataclasses.replace(PipelineConfig().safety, max_consecutive_dropped=3))
    pipe = ControlPipeline(cfg)
    pipe.step(1.0, _sample(1.0), REF)
    outs = [pipe.step(1.0, _sample(1.0), REF) for _ in range(5)]
    # THEN after max_consecutive_dropped they no longer count as mere drops (the mission may end)
    assert [o.dropped for o in outs] == [True, True, True, False, False]


@pytest.mark.parametrize("mode", ["cdob", "cdob-paper", "indi", "hte"])
def test_a_vehicle_20_percent_heavier_than_its_model_lifts_off(mode):
    from lab.inprocess import simulate_payload_hover
    from sitl_stub.params import StubParams

    # GIVEN a stub airframe 20 % heavier than the companion's model (same motors)
    stub = StubParams()
    heavy = dataclasses.replace(stub, airframe=dataclasses.replace(stub.airframe, mass_kg=1.2 * stub.airframe.mass_kg))
    # WHEN it takes off from the floor to 1 m with the lift-off assist
    r = simulate_payload_hover(config_for_mode(mode), heavy, 1, duration_s=8.0, t_grasp_s=None, t_release_s=None,
                               takeoff_s=3.0)
    # THEN it leaves the ground and holds the reference within 10 cm at the end
    assert not r.crashed
    assert abs(r.pos_m[-1, 2] - 1.0) <= 0.10


def test_without_the_assist_the_heavier_vehicle_stays_on_the_floor():
    from lab.inprocess import simulate_payload_hover
    from sitl_stub.params import StubParams

    # GIVEN the same heavier airframe and the lift-off assist disabled
    stub = StubParams()
    heavy = dataclasses.replace(stub, airframe=dataclasses.replace(stub.airframe, mass_kg=1.2 * stub.airframe.mass_kg))
    r = simulate_payload_hover(config_for_mode("cdob", liftoff=LiftoffAssistParams(ramp_n_s=0.0)), heavy, 1, duration_s=8.0,
                               t_grasp_s=None, t_release_s=None, takeoff_s=3.0)
    # THEN it never climbs above the compensator's hand-over height (the assist is what lifts it)
    assert np.max(r.pos_m[:, 2]) < 0.2


def test_config_for_mode_rejects_unknown_modes_and_fields():
    # GIVEN / WHEN / THEN unknown modes and fields give one-line errors
    with pytest.raises(ValueError, match="mode must be one of"):
        config_for_mode("cdob2")
    with pytest.raises(ValueError, match="unknown PipelineConfig fields"):
        config_for_mode("cdob", bogus=1)
