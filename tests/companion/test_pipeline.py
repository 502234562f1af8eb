"""Control pipeline: robustness to any input, float32 round trip, replay exactness, modes."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion import frames
from mavkit.config import ConfigError, from_mapping
from companion.control.baseline import BaselineParams, Reference
from companion.control.dob import ConventionalDob
from companion.control.pipeline import ControlPipeline, PipelineConfig, VehicleSample

REF = Reference((1.0, 1.0, 1.0), yaw_rad=math.pi / 2)
HOVER_Q = (1.0, 0.0, 0.0, 0.0)

any_float = st.one_of(
    st.floats(-50.0, 50.0),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e30, -1e30]),
)
sample_st = st.builds(
    lambda p, v, q: VehicleSample(p, v, q),
    st.tuples(any_float, any_float, any_float),
    st.tuples(any_float, any_float, any_float),
    st.one_of(
        st.tuples(any_float, any_float, any_float, any_float),
        st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
            lambda q: sum(c * c for c in q) > 0.01).map(lambda q: tuple(c / math.sqrt(sum(x * x for x in q)) for c in q)),
    ),
)


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def check_output(out, cfg: PipelineConfig) -> None:
    if out.valid:
        vals = (*out.q_ned_frd, out.thrust_norm, out.u1_n, out.d_hat_n, out.u_bar_n, out.thrust_n)
        assert all(math.isfinite(v) for v in vals)
        assert abs(math.sqrt(sum(c * c for c in out.q_ned_frd)) - 1.0) < 1e-6
        assert 0.0 <= cfg.thrust_limits.min_thrust_norm <= out.thrust_norm <= cfg.thrust_limits.max_thrust_norm <= 1.0
        roll, pitch, _ = frames.quat_to_euler(frames.q_ned_frd_to_enu_flu(out.q_ned_frd))
        assert math.hypot(float(roll), float(pitch)) <= cfg.baseline.max_tilt_rad + 1e-5
        assert out.thrust_norm == f32(out.thrust_norm) and all(c == f32(c) for c in out.q_ned_frd)
        assert out.reason == ""
    else:
        assert out.reason
        assert all(math.isnan(c) for c in out.q_ned_frd) and math.isnan(out.thrust_norm)


@settings(max_examples=60, deadline=None)
@given(st.lists(sample_st, min_size=1, max_size=25), st.sampled_from(["cdob", "hte", "none"]),
       st.lists(any_float, min_size=25, max_size=25))
def test_any_input_gives_a_safe_setpoint_or_none(samples, observer, ff):
    # GIVEN a pipeline and a stream of arbitrary (finite, absurd or non-finite) telemetry and feed-forward
    cfg = PipelineConfig(observer=observer)
    pipeline = ControlPipeline(cfg)
    for k, sample in enumerate(samples):
        # WHEN each is stepped THEN the output is either a safe setpoint or explicitly invalid
        out = pipeline.step(0.01 * (k + 1), sample, REF, ff[k])
        check_output(out, cfg)


@pytest.mark.parametrize(
    ("sample", "reason"),
    [
        (VehicleSample((0.0, 0.0, math.nan), (0.0, 0.0, 0.0), HOVER_Q), "non-finite"),
        (VehicleSample((0.0, 0.0, -1.0), (0.0, 0.0, 1e4), HOVER_Q), "velocity"),
        (VehicleSample((1e7, 0.0, -1.0), (0.0, 0.0, 0.0), HOVER_Q), "position"),
        (VehicleSample((0.0, 0.0, -1.0), (0.0, 0.0, 0.0), (0.5, 0.0, 0.0, 0.0)), "quaternion"),
        (VehicleSample((0.0, 0.0), (0.0, 0.0, 0.0), HOVER_Q), "malformed"),
    ],
)
def test_bad_samples_name_the_reason(sample, reason):
    # GIVEN a bad sample WHEN stepped THEN no setpoint and the reason says why
    out = ControlPipeline().step(1.0, sample, REF)
    assert not out.valid and reason in out.reason


def test_time_must_increase_and_state_is_kept_on_rejection():
    # GIVEN two pipelines fed the same good samples, one also fed a repeated time stamp
    s1 = VehicleSample((1.0, 1.0, -1.0), (0.0, 0.0, 0.0), HOVER_Q)
    s2 = VehicleSample((1.0, 1.0, -1.01), (0.0, 0.0, -0.1), HOVER_Q)
    a, b = ControlPipeline(), ControlPipeline()
    a.step(0.01, s1, REF)
    b.step(0.01, s1, REF)
    bad = a.step(0.01, s2, REF)
    # THEN the repeat is refused, and the next sample gives exactly what it would have without it
    assert not bad.valid and "time" in bad.reason
    assert a.step(0.02, s2, REF) == b.step(0.02, s2, REF)


def test_reference_not_finite_is_refused():
    out = ControlPipeline().step(0.01, VehicleSample((1.0, 1.0, -1.0), (0.0, 0.0, 0.0), HOVER_Q),
                                 Reference((1.0, math.nan, 1.0)))
    assert not out.valid and "reference" in out.reason


def test_level_hover_on_reference_sends_hover_setpoint():
    # GIVEN the vehicle still at the reference (1, 1, 1) ENU facing north
    out = ControlPipeline().step(0.01, VehicleSample((1.0, 1.0, -1.0), (0.0, 0.0, 0.0), HOVER_Q), REF)
    # THEN the setpoint is level facing north with the hover thrust, and the errors are zero
    assert out.valid and np.allclose(out.q_ned_frd, HOVER_Q, atol=1e-7)
    assert out.thrust_norm == pytest.approx(0.5, abs=1e-6)
    assert out.e_z_m == 0.0 and out.d_hat_n == pytest.approx(0.0, abs=1e-9)


def test_frame_direction_of_corrections():
    # GIVEN the vehicle 0.5 m south (NED x = 0.5 instead of 1) and 0.2 m low, facing north
    out = ControlPipeline().step(0.01, VehicleSample((0.5, 1.0, -0.8), (0.0, 0.0, 0.0), HOVER_Q), REF)
    roll, pitch, yaw = (float(a) for a in frames.quat_to_euler(out.q_ned_frd))
    # THEN PX4 sees nose down (negative FRD pitch accelerates north) and more than hover thrust
    assert pitch < 0.0 and abs(roll) < 1e-7 and abs(yaw) < 1e-7
    assert out.thrust_norm > 0.5 and out.e_z_m == pytest.approx(0.2, abs=1e-6)


def test_feedforward_moves_u1_by_exactly_d_f():
    # GIVEN two identical pipelines WHEN one gets d_f = -3 N THEN its u1 is 3 N higher, all else equal
    s = VehicleSample((1.0, 1.0, -1.0), (0.0, 0.0, 0.0), HOVER_Q)
    a = ControlPipeline().step(0.01, s, REF)
    b = ControlPipeline().step(0.01, s, REF, feedforward_n=-3.0)
    assert b.u1_n - a.u1_n == pytest.approx(3.0, abs=1e-12)
    assert b.d_f_n == -3.0 and b.u_bar_n == a.u_bar_n


def test_observer_held_out_on_the_ground():
    # GIVEN the vehicle resting on the floor (height 0) WHEN stepped THEN the DOB is not in the loop
    pipeline = ControlPipeline()
    for k in range(50):
        out = pipeline.step(0.01 * (k + 1), VehicleSample((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), HOVER_Q),
                            Reference((0.0, 0.0, 0.0), yaw_rad=math.pi / 2))
    assert out.valid and not out.observer_active and out.d_hat_n == 0.0


def recorded_flight(observer: str = "cdob"):
    from sitl_stub.sim import Simulator

    sim = Simulator(seed=7)
    sim.set_armed(True)
    sim.set_attitude_target(HOVER_Q, 0.5)
    sim.place((1.0, 1.0, -1.0))
    pipeline = ControlPipeline(PipelineConfig(observer=observer))
    samples, outs = [], []
    for k in range(400):
        if k == 100:
            sim.grab(0.3)
        s = VehicleSample.from_estimate(sim.measure())
        out = pipeline.step(sim.time_s, s, REF)
        samples.append((sim.time_s, s))
        outs.append(out)
        sim.set_attitude_target(out.q_ned_frd, out.thrust_norm)
        sim.step(0.01)
    return samples, outs


@pytest.mark.parametrize("observer", ["cdob", "hte"])
def test_replay_through_a_new_pipeline_is_exact(observer):
    # GIVEN a recorded closed-loop flight WHEN its samples are replayed through a fresh pipeline
    samples, outs = recorded_flight(observer)
    replay = ControlPipeline(PipelineConfig(observer=observer))
    again = [replay.step(t, s, REF) for t, s in samples]
    # THEN every output is identical
    assert again == outs


def test_dob_alone_reproduces_d_hat_from_logged_float32_signals():
    # GIVEN what a log holds: float32 heights and the setpoints sent (their vertical force)
    samples, outs = recorded_flight()
    assert all(o.z_m == -f32(s.pos_ned_m[2]) for (_, s), o in zip(samples, outs))
    dob = ConventionalDob()
    z0 = -f32(samples[0][1].pos_ned_m[2])
    dob.reset(z0, 0.0)
    u_prev = dob.steady_input_n(0.0)
    got = []
    for (_, s), out in zip(samples, outs):
        got.append(dob.update(-f32(s.pos_ned_m[2]), u_prev))
        u_prev = out.u_applied_n
    # THEN a standalone DOB reproduces the flight's d_hat within 1e-9 N
    assert np.max(np.abs(np.array(got) - np.array([o.d_hat_n for o in outs]))) <= 1e-9
    # AND the grab shows up as a negative estimate
    assert outs[-1].d_hat_n < -2.0


def test_hte_mode_raises_hover_thrust_with_a_payload():
    # GIVEN HTE mode with stiffer z gains and a 0.2 kg box
    from lab.inprocess import simulate_payload_hover

    cfg = PipelineConfig(observer="hte", baseline=BaselineParams(kp_z_1_s2=4.0, kd_z_1_s=3.0))
    res = simulate_payload_hover(cfg, seed=3, payload_mass_kg=0.2, duration_s=25.0, t_grasp_s=5.0, t_release_s=None)
    # THEN its equivalent estimate moves towards the box force (negative), slowly, and it stays airborne.
    # Before the grab the estimate must read "no box", i.e. stay well apart from the box force
    # (-1.96 N) and from the final bound below (-0.98 N). Tolerance from the noise: PX4's HTE
    # wanders on the calibrated sensor noise (position 4 mm, velocity 10 mm/s, vibration 5.2 m/s^2):
    # over 2-5 s its std is up to 0.16 N on this seed (0.28 N on seed 5 of seeds 1-8; 0.01 N on the
    # legacy noise) and it reads -0.38 N at 4 s here; 0.5 N (about 3 std of this seed, a quarter of
    # the box force) still tells "before" from the box, which the 0.3 N of the legacy noise did not
    # leave room for.
    assert res.d_hat_n[400] == pytest.approx(0.0, abs=0.5)
    assert res.d_hat_n[-1] < 0.5 * res.box_force_n[-1]
    assert not res.crashed and res.pos_m[:, 2].min() > 0.5


@pytest.mark.parametrize(("mapping", "match"), [({"observer": "kalman"}, "observer"),
                                                ({"dob": {"q_order": 0}}, "q_order"),
                                                ({"gains": {}}, "unknown key"),
                                                ({"robust": {"min_snrr": 5.0}}, "robust.min_snrr"),
                                                ({"robust": {"sync": {"threshold": 1.0}}}, "threshold")])
def test_bad_config_is_refused(mapping, match):
    with pytest.raises(ConfigError, match=match):
        from_mapping(PipelineConfig, mapping)


def test_robust_settings_come_from_the_pipeline_table_keeping_their_own_defaults():
    # GIVEN a [pipeline.robust] table that sets one gate and one detector key
    cfg = from_mapping(PipelineConfig, {"robust": {"min_snr": 6.0, "sync": {"threshold": 15.0}}})
    # THEN the robust feed-forward's settings carry them, and the detector's other keys keep the
    # robust feed-forward's defaults (not SyncParams' own: its amplitude bound stays)
    default = PipelineConfig().robust
    assert cfg.robust.min_snr == 6.0 != default.min_snr and cfg.robust.sync.threshold == 15.0
    assert cfg.robust.sync.max_scale == default.sync.max_scale is not None
    assert cfg.robust.stretch_evidence == default.stretch_evidence


def test_thrust_model_maps_and_clips():
    from companion.control.thrust import ThrustLimits, ThrustModel

    # GIVEN the default airframe's model (1.2 kg at hover 0.5)
    model = ThrustModel(1.2, 0.5, 9.81)
    # THEN its weight maps to the hover thrust and back, linearly through zero
    assert model.newtons_to_norm(1.2 * 9.81) == pytest.approx(0.5)
    assert model.norm_to_newtons(model.newtons_to_norm(7.3)) == pytest.approx(7.3)
    assert model.norm_to_newtons(0.0) == 0.0
    # AND commands outside the limits are clipped and reported; NaN becomes the minimum
    assert model.command(100.0).thrust_norm == 1.0 and model.command(100.0).saturated
    assert model.command(-5.0).thrust_norm == 0.05 and model.command(-5.0).saturated
    assert model.command(float("nan")).thrust_norm == 0.05 and model.command(float("nan")).saturated
    assert not model.command(11.772).saturated
    # AND another hover thrust (an estimate) rescales the map
    assert model.with_hover_thrust(0.6).newtons_to_norm(1.2 * 9.81) == pytest.approx(0.6)
    with pytest.raises(ValueError, match="hover_thrust_norm"):
        ThrustModel(1.2, 1.5)
    with pytest.raises(ValueError, match="min_thrust_norm"):
        ThrustLimits(0.5, 0.4)


@pytest.mark.parametrize("mode", ["cdob", "cdob-paper", "cdob-acc"])
def test_the_one_call_dob_step_equals_the_dob_stepped_between_the_kernels(mode):
    # GIVEN two pipelines of a DOB mode, one running the DOB inside the compiled step (as flown)
    # and one stepping the same compensator between the two kernel halves (as other compensators)
    from companion.control.pipeline import config_for_mode

    fused, split = ControlPipeline(config_for_mode(mode)), ControlPipeline(config_for_mode(mode))
    split._fused = False
    rng = np.random.default_rng(5)
    # WHEN both are fed the same stream: a climb through the observer's height (the switch into
    # the loop aligns the estimate), jitter, lost samples (bridged), a long gap (restart), a box
    t, z, vz = 0.0, 0.05, 0.0
    outs = []
    for k in range(600):
        t += 0.01 + rng.uniform(-0.002, 0.002) + (0.05 if k % 97 == 50 else 0.0) + (0.8 if k == 400 else 0.0)
        vz = 0.3 if k < 200 else 0.0
        z = min(z + 0.003, 1.0) + rng.normal(0.0, 0.002)
        accel = (0.0, 0.0, rng.normal(0.0, 0.3)) if mode == "cdob-acc" else None
        d_f = 1.5 if 300 <= k < 320 else 0.0
        for pipe in (fused, split):
            outs.append(pipe.step_floats(t, 1.0, 1.0, -z, 0.01, -0.02, -vz, *HOVER_Q, accel, REF, d_f))
    # THEN every output is the same, value for value, and so are the compensator's counters
    for a, b in zip(outs[0::2], outs[1::2]):
        assert a == b or (np.array_equal(np.array(a[2:21], dtype=float), np.array(b[2:21], dtype=float), equal_nan=True)
                          and a[:2] == b[:2])
    assert any(o.observer_active for o in outs) and not all(o.observer_active for o in outs)
    assert fused.compensator.bridged_ticks == split.compensator.bridged_ticks > 0
    assert fused.compensator.raw_estimate_n == split.compensator.raw_estimate_n


@settings(deadline=None, max_examples=60)
@given(st.tuples(*[st.floats(-3.0, 3.0)] * 6), st.floats(-0.4, 0.4), st.floats(-0.4, 0.4), st.floats(-3.2, 3.2),
       st.floats(-2.0, 2.0), st.floats(0.3, 0.7), st.booleans())
def test_the_compiled_step_equals_its_parts_run_in_python(pv, roll, pitch, yaw, correction, hover, active):
    # GIVEN a sample (NED position/velocity, attitude), a reference and a compensator's output
    from companion.control import step_kernel as sk
    from companion.control.baseline import PaperState
    from companion.control.compensators import LiftoffAssist
    from companion.control.pipeline import config_for_mode

    pipe = ControlPipeline(config_for_mode("cdob"))
    q = frames.euler_to_quat_float(roll, pitch, yaw)
    sample = tuple(f32(v) for v in (*pv, *q))
    ref = Reference((0.5, -0.2, 1.0), (0.1, 0.0, -0.1), (0.0, 0.2, 0.1), yaw_rad=1.0)
    r, o = sk.pack_reference(ref, np.zeros(sk.N_REF)), np.zeros(sk.N_OUT)
    # WHEN the compiled halves run
    sk.front_kernel(pipe._params, r, o, *sample)
    sk.back_kernel(pipe._params, r, o, correction, hover, 0.01, active, True, 0.7, 0.3)
    # THEN they give what the component classes give in Python, to the last bit (this also
    # catches a stale compiled cache of a component)
    pn, pe, pd, vn, ve, vd, qw, qx, qy, qz = sample
    norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    e = frames.quat_to_euler_float(*frames.q_sandwich_components(qw / norm, qx / norm, qy / norm, qz / norm))
    cmd = pipe.baseline.step(PaperState(frames.ned_to_enu_float(pn, pe, pd), frames.ned_to_enu_float(vn, ve, vd), *e),
                             ref)
    assert (o[sk.O_U_BAR], o[sk.O_PHI], o[sk.O_THETA]) == (cmd.u_bar_n, cmd.roll_sp_rad, cmd.pitch_sp_rad)
    assert tuple(o[sk.O_EX:sk.O_EVZ + 1]) == cmd.e_pos_m + cmd.e_vel_m_s
    lift = LiftoffAssist(pipe.liftoff.params, weight_n=pipe.liftoff.weight_n, force_n=0.7)
    assist = lift.update(0.01, on_ground=not active, enabled=True, height_below_ref_m=1.0 + pd, vz_m_s=-vd)
    u1 = cmd.u_bar_n - correction + assist - 0.3
    model = pipe.thrust_model.with_hover_thrust(hover)
    tc = model.command(u1 / (math.cos(cmd.roll_sp_rad) * math.cos(cmd.pitch_sp_rad)))
    s = frames.q_sandwich_components(*frames.euler_to_quat_float(cmd.roll_sp_rad, cmd.pitch_sp_rad, ref.yaw_rad))
    sn = math.sqrt(s[0] * s[0] + s[1] * s[1] + s[2] * s[2] + s[3] * s[3])
    sn = -sn if s[0] < 0.0 else sn
    assert (o[sk.O_ASSIST], o[sk.O_U1], o[sk.O_THRUST32]) == (assist, u1, f32(tc.thrust_norm))
    assert tuple(o[sk.O_SW:sk.O_SZ + 1]) == tuple(f32(c / sn) for c in s)
    assert o[sk.O_THRUST_N] == model.norm_to_newtons(f32(tc.thrust_norm))
