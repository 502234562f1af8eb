"""The stub's richer world: gripper delays, load shapes, the strap, missed grasps, gusts, noise scale."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavkit.config import ConfigError, from_mapping
from sitl_stub.params import AirframeParams, PayloadParams, SensorNoise, StubParams, WindParams
from sitl_stub.sim import Simulator


def _hover_sim(payload: PayloadParams, wind: WindParams | None = None, **air) -> Simulator:
    params = StubParams(airframe=AirframeParams(**air), payload=payload, sensors=SensorNoise.none(),
                        wind=wind or WindParams())
    sim = Simulator(params, 0)
    sim.set_armed(True)
    sim.set_attitude_target((1.0, 0.0, 0.0, 0.0), params.airframe.hover_thrust_norm)
    sim.place((0.0, 0.0, -50.0))
    return sim


def _force_trace(payload: PayloadParams, t_grab_s: float, t_release_s: float, duration_s: float) -> np.ndarray:
    sim = _hover_sim(payload)
    out = []
    for k in range(int(round(duration_s / 0.01))):
        t = k * 0.01
        if abs(t - t_grab_s) < 1e-9:
            sim.grab()
        if abs(t - t_release_s) < 1e-9:
            sim.release()
        out.append(sim.payload_force_n)
        sim.step(0.01)
    return np.array(out)


@pytest.mark.parametrize("shape", ["smoothstep", "linear", "exponential"])
def test_onset_and_release_delays_shift_the_load_force_by_exactly_the_delay(shape):
    # GIVEN the same box with and without a 0.23 s onset delay (and the same release delay)
    base = _force_trace(PayloadParams(shape=shape), 1.0, 4.0, 7.0)
    late = _force_trace(PayloadParams(shape=shape, onset_delay_s=0.23, release_delay_s=0.23), 1.0, 4.0, 7.0)
    # THEN the delayed force is the undelayed one exactly 23 steps later, zero before
    assert np.all(late[:123] == 0.0) and base[101] > 0.0
    np.testing.assert_allclose(late[123:700], base[100:677], rtol=0, atol=1e-9)
    # AND a release delay alone shifts the release only
    rel = _force_trace(PayloadParams(shape=shape, release_delay_s=0.17), 1.0, 4.0, 7.0)
    np.testing.assert_array_equal(rel[:400], base[:400])
    assert rel[416] >= base[399] - 1e-12 and rel[450] > base[450]  # the load holds on 0.17 s longer


def test_shapes_differ_and_reach_the_weight():
    # GIVEN each ramp shape over 1 s
    w = 0.5 * 9.81
    traces = {s: _force_trace(PayloadParams(shape=s), 0.0, 100.0, 2.0) for s in ("smoothstep", "linear", "exponential")}
    # THEN at half the transient: smoothstep 0.5, linear 0.5, exponential 1 - e^-1.5
    assert traces["smoothstep"][50] == pytest.approx(0.5 * w)
    assert traces["linear"][25] == pytest.approx(0.25 * w)
    assert traces["smoothstep"][25] == pytest.approx((3 * 0.25**2 - 2 * 0.25**3) * w)
    assert traces["exponential"][50] == pytest.approx((1.0 - math.exp(-1.5)) * w)
    # AND all carry (at least 95 % of) the weight after the transient
    for tr in traces.values():
        assert tr[150] >= 0.95 * w


@pytest.mark.parametrize("shape", ["smoothstep", "strap"])
def test_a_missed_grasp_reports_grabbing_but_leaves_the_force_at_zero(shape):
    # GIVEN a gripper that misses the box
    sim = _hover_sim(PayloadParams(shape=shape, missed_grasp=True))
    # WHEN it grabs THEN it reports attached, but no force ever acts
    sim.grab()
    assert sim.payload_attached
    forces = []
    for _ in range(300):
        sim.step(0.01)
        forces.append(sim.payload_force_n)
    assert max(abs(f) for f in forces) == 0.0


def test_the_strap_conserves_momentum_in_free_flight():
    # GIVEN a box hanging on the strap below a hovering vehicle, the shelf's support gone
    sim = _hover_sim(PayloadParams(shape="strap", transient_s=0.2, strap_damping_n_s_m=0.5), motor_time_constant_s=0.0)
    sim.grab()
    sim.step(0.5)
    hanging, _z, _vz = sim.box_state
    assert hanging and sim.payload_force_n > 0.0
    # WHEN the motors stop (free flight: only gravity and the strap act on vehicle and box;
    # no motor lag, so the rotors stop at the next physics step)
    sim.set_armed(False)
    sim.step(0.001)
    m, m_b, g = 1.2, 0.5, 9.81

    def momentum() -> float:
        x = sim.state_vector()
        rotors = float(np.sum(x[12:16]))
        return m * x[11] + m_b * sim.box_state[2], rotors

    p0, _ = momentum()
    t0 = sim.time_s
    tensions = []
    for _ in range(40):
        sim.step(0.001)
        tensions.append(sim.payload_force_n)
    p1, rotors = momentum()
    # THEN the strap's force pair changed nothing: total momentum grew by (m + m_b) g t only
    assert max(tensions) > 0.01  # and the strap was still working
    assert rotors == 0.0
    assert p1 - p0 == pytest.approx((m + m_b) * g * (sim.time_s - t0), rel=0, abs=1e-9)


def test_the_strap_bounces_around_the_box_weight():
    # GIVEN a box on the strap (lightly damped), thrust set for vehicle plus box
    sim = _hover_sim(PayloadParams(shape="strap", transient_s=0.5))
    sim.set_attitude_target((1.0, 0.0, 0.0, 0.0), 1.7 * 9.81 / (4 * 5.886))
    sim.grab()
    f = []
    for _ in range(300):
        sim.step(0.01)
        f.append(sim.payload_force_n)
    f = np.array(f)
    w = 0.5 * 9.81
    # THEN the tension overshoots the weight (a bounce) and settles at it
    assert f.max() > 1.05 * w
    assert np.mean(f[-50:]) == pytest.approx(w, rel=0.03)


def test_a_gust_is_a_one_minus_cosine_force_at_its_start_time():
    # GIVEN a 1 m/s downdraft of 2 s starting at 1 s, no airframe drag (coefficient 0.5 N s/m)
    sim = _hover_sim(PayloadParams(), WindParams(gust_peak_m_s=1.0, gust_duration_s=2.0, gust_start_s=1.0))
    got = {}
    for k in range(400):
        got[k] = sim.gust_force_n
        sim.step(0.01)
    # THEN zero before and after, the peak 0.5 N at its middle, half of it at a quarter
    assert got[50] == 0.0 and got[350] == 0.0
    assert got[200] == pytest.approx(0.5)
    assert got[150] == pytest.approx(0.25)
    # AND with an airframe drag the drag coefficient is used
    sim2 = _hover_sim(PayloadParams(), WindParams(gust_peak_m_s=1.0, gust_duration_s=2.0, gust_start_s=0.0),
                      linear_drag_n_s_per_m=0.3)
    sim2.step(1.0)
    assert sim2.gust_force_n == pytest.approx(0.3)


def test_noise_scale_multiplies_the_estimate_errors():
    # GIVEN the same seed with noise scale 1 and 2
    def errors(scale: float) -> np.ndarray:
        sim = Simulator(StubParams(sensors=SensorNoise(noise_scale=scale)), 3)
        sim.place((0.0, 0.0, -1.0))
        return np.array(sim.measure().pos_ned_m) - np.array([0.0, 0.0, -1.0])
    # THEN the errors double exactly
    assert errors(2.0) == pytest.approx(2.0 * errors(1.0))


@pytest.mark.parametrize("table, match", [
    ({"payload": {"shape": "bungee"}}, "bungee"),
    ({"payload": {"onset_delay_s": -0.1}}, "onset_delay_s"),
    ({"wind": {"gust_speed": 1.0}}, "gust_speed"),
    ({"sensors": {"noise_scale": -1.0}}, "noise_scale"),
])
def test_bad_world_parameters_are_rejected_by_name(table, match):
    # GIVEN a bad --params table THEN the error names the key
    with pytest.raises(ConfigError, match=match):
        from_mapping(StubParams, table)
