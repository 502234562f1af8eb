"""Learning-filter synthesis plus certificate: wall time and the certificate's figures.

Configuration: the default pipeline (1.2 kg, default DOB, baseline z channel), the 0.5 kg box
profile (grasp at step 0, release at 10 s, 1100 samples), causal and look-ahead filters with
default settings. The time goal is on the median wall time of ``design_feedforward`` (nominal
system, LP synthesis, E by interconnection, slycot and grid H-infinity norms, simulation);
CPU time is reported beside it because the machines are shared.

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
    from companion.control.learning import SynthesisParams, box_disturbance, flight_tracking_loop

    repeats = 3 if quick else 7
    loop = flight_tracking_loop()
    d_p = box_disturbance(0.5)
    rows: list[Row] = []
    for kind in ("causal", "lookahead"):
        params = SynthesisParams(kind=kind)
        wall, cpu, plan = _measure(lambda: design_feedforward(d_p, loop, params=params), repeats)
        c = plan.certificate
        thr = c.thresholds
        rows += [
            Row(NAME, f"{kind}: synthesis + certificate, median wall", wall, "s", f"<= {TIME_GOAL_S}", wall <= TIME_GOAL_S),
            Row(NAME, f"{kind}: synthesis + certificate, median CPU", cpu, "s"),
            Row(NAME, f"{kind}: gamma = ||E||_inf", c.gamma, "", f"<= {thr.gamma_max}", c.gamma <= thr.gamma_max),
            Row(NAME, f"{kind}: in-band max |E|", c.in_band_max_abs_e, "", f"<= {thr.in_band_max_abs_e}",
                c.in_band_max_abs_e <= thr.in_band_max_abs_e),
            Row(NAME, f"{kind}: predicted ||e||/||e_p||", c.predicted_ratio, "", f"<= {thr.ratio_max}",
                c.predicted_ratio <= thr.ratio_max),
            Row(NAME, f"{kind}: |slycot - grid| gamma", abs((c.gamma_slycot or c.gamma_grid) - c.gamma_grid), "",
                "<= 0.001", c.gamma_slycot is not None and abs(c.gamma_slycot - c.gamma_grid) <= 1e-3),
        ]
    return rows


if __name__ == "__main__":
    from bench.run import main

    raise SystemExit(main([NAME]))
