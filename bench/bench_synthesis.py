"""Learning-filter synthesis plus certificate: wall time and the certificate's figures.

Configuration: the default pipeline (1.2 kg, default DOB, baseline z channel), the 0.5 kg box
profile (grasp at step 0, release at 10 s, 1100 samples), causal and look-ahead filters with
default settings. The time goal is on the median wall time of ``design_feedforward`` (nominal
system, LP synthesis, E by interconnection, slycot and grid H-infinity norms, simulation) with
the per-process memo of solved programmes emptied before each call (a fresh planner's first
plan); CPU time is reported beside it because the machines are shared. Also the same call once
the programme is solved (what a capture pays after ``companion.idob.presynthesise``, which the
planner runs before take-off).

It then flies each plan offline on the stub's nonlinear dynamics (``lab.inprocess``,
sensor noise off so that the figure is the box-induced error) and compares the measured
``||e|| / ||e_p||`` (flights with and without ``d_f``, same seed) with the certificate's
prediction, for the default nominal model (the paper's double integrator) and for ``G_n``
with the airframe's 30 ms motor lag.

Run: ``python -m bench.run synthesis`` (``--quick`` for 3 repeats instead of 7).
"""

from __future__ import annotations

import statistics
import time

from bench.common import Row

NAME = "synthesis"
TIME_GOAL_S = 2.0


def _measure(fn, repeats: int) -> tuple[float, float, object]:
    fn()  # warm-up (imports, caches)
    wall, cpu = [], []
    out = None
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu), out


def run(quick: bool) -> list[Row]:
    from companion.control.certificate import design_feedforward
    from companion.control.learning import flight_tracking_loop
    from companion.control.profile import DisturbanceProfile

    from companion.control.pipeline import PipelineConfig
    from companion.idob import synthesis_params

    repeats = 3 if quick else 7
    cfg = PipelineConfig()
    # what a flight synthesises: the flight's own loop with the motor lag, the flight's filter settings
    loop = flight_tracking_loop(cfg, actuator_time_constant_s=cfg.vehicle.motor_time_constant_s)
    d_p = DisturbanceProfile().box_force_n(0.5, n_samples=1100)
    rows: list[Row] = []
    from companion.control import synthesis

    def fresh(params):
        synthesis._SOLVED.clear()  # as in a planner process that has solved nothing yet
        return design_feedforward(d_p, loop, params=params)

    for kind in ("causal", "lookahead"):
        params = synthesis_params(kind, cfg)
        wall, cpu, plan = _measure(lambda: fresh(params), repeats)
        solved_wall, _, _ = _measure(lambda: design_feedforward(d_p, loop, params=params), repeats)
        c = plan.certificate
        thr = c.thresholds
        rows += [
            Row(NAME, f"{kind}: synthesis + certificate, median wall", wall, "s", f"<= {TIME_GOAL_S}", wall <= TIME_GOAL_S),
            Row(NAME, f"{kind}: synthesis + certificate, median CPU", cpu, "s"),
            Row(NAME, f"{kind}: the same, programme solved before take-off, median wall", solved_wall, "s"),
            Row(NAME, f"{kind}: gamma = ||E||_inf", c.gamma, "", f"<= {thr.gamma_max}", c.gamma <= thr.gamma_max),
            Row(NAME, f"{kind}: in-band max |E|", c.in_band_max_abs_e, "", f"<= {thr.in_band_max_abs_e}",
                c.in_band_max_abs_e <= thr.in_band_max_abs_e),
            Row(NAME, f"{kind}: predicted ||e||/||e_p||", c.predicted_ratio, "", f"<= {thr.ratio_max}",
                c.predicted_ratio <= thr.ratio_max),
            Row(NAME, f"{kind}: |slycot - grid| gamma", abs((c.gamma_slycot or c.gamma_grid) - c.gamma_grid), "",
                "<= 0.001", c.gamma_slycot is not None and abs(c.gamma_slycot - c.gamma_grid) <= 1e-3),
        ]
    rows += _offline_rows(d_p)
    return rows


def _offline_rows(d_p) -> list[Row]:
    import dataclasses

    import numpy as np

    from companion.control.certificate import design_feedforward
    from companion.control.learning import flight_tracking_loop
    from companion.control.synthesis import SynthesisParams
    from lab.inprocess import simulate_payload_hover
    from sitl_stub.params import SensorNoise, StubParams

    stub = dataclasses.replace(StubParams(), sensors=SensorNoise.none())
    tau = stub.airframe.motor_time_constant_s
    fly = dict(duration_s=20.0, t_grasp_s=5.0, t_release_s=15.0, payload_mass_kg=0.5)
    base = simulate_payload_hover(None, stub, 0, **fly)
    cases = (
        ("causal, G_n double integrator", 0.0, SynthesisParams()),
        ("lookahead, G_n double integrator", 0.0, SynthesisParams(kind="lookahead")),
        ("lookahead, G_n with motor lag", tau, SynthesisParams(kind="lookahead")),
        ("causal 60 taps, G_n with motor lag", tau,
         SynthesisParams(taps=60, gamma_cap=1.24, band_slack=1.0, out_points=400)),
    )
    rows = []
    for label, lag, params in cases:
        plan = design_feedforward(d_p, flight_tracking_loop(actuator_time_constant_s=lag), params=params)
        run_ff = simulate_payload_hover(None, stub, 0, feedforward_grasp_n=plan.d_f_n,
                                        feedforward_lead_steps=-plan.first_step, **fly)
        window = slice(base.k_grasp + plan.first_step, None)
        measured = float(np.linalg.norm(run_ff.e_z_m[window]) / np.linalg.norm(base.e_z_m[window]))
        quotient = measured / plan.certificate.predicted_ratio
        rows += [
            Row(NAME, f"offline {label}: certificate passes", float(plan.certificate.passed), "bool"),
            Row(NAME, f"offline {label}: predicted ratio", plan.certificate.predicted_ratio, ""),
            Row(NAME, f"offline {label}: measured ratio", measured, "", "<= 0.05", measured <= 0.05),
            Row(NAME, f"offline {label}: measured / predicted", quotient, "x", "0.5..2", 0.5 <= quotient <= 2.0),
        ]
    return rows


if __name__ == "__main__":
    from bench.run import main

    raise SystemExit(main([NAME]))
