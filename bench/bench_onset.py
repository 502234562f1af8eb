"""Onset detector: detection delay per box class, and false alarms in hover without a box.

In-process flights (``lab.inprocess``, default sensor noise): the force residual
(:class:`companion.control.sync.ForceResidual`) of every step is recorded with no feed-forward
and fed to :class:`companion.control.sync.OnsetDetector` offline, exactly as the robust
feed-forward feeds it (calibration in the hover before the command, armed at the command).

* Detection delay: classes 0.1..0.5 kg (smoothstep over 1 s, no onset delay, so the true onset is
  the grasp command), seeds 1..3, at the default threshold and at the threshold the rule
  :func:`~companion.control.sync.threshold_for_false_alarm_rate` gives for 1 false alarm per
  10 minutes, and at the threshold the robust feed-forward flies (``RobustParams.sync``). The
  issue's 40 ms target is reported against them; it is not reachable on this shape (zero initial
  slope: the load is 0.5 % of the weight 40 ms after the onset).
* False alarms: a no-box hover cut into trials (2 s calibration, then armed for the detector's whole
  fit span), counted per 10 minutes of armed time; then the same with one vertical 1-cos gust
  (2 m/s, 1 s) per flight starting in the armed window (a conditional rate: per gust-hit window),
  and with one gust drawn from the default world (peak 0-1 m/s, 0.5-2 s) in the window.

Run: ``python -m bench.run onset`` (``--quick``: 2 minutes of hover instead of 10).
"""

from __future__ import annotations

from bench.common import Row

NAME = "onset"
TARGET_MS = 40.0
TARGET_FA_PER_10_MIN = 1.0


class _Recorder:
    """Zero feed-forward that records the force residual of every step."""

    def __init__(self, cfg) -> None:
        from companion.control.sync import ForceResidual

        self.fr = ForceResidual(cfg.vehicle.mass_kg, cfg.vehicle.motor_time_constant_s)
        self.r: list[float] = []

    def value(self, g, r):
        return 0.0

    def observe(self, t, out):
        v = self.fr.update(t, out.vz_m_s, out.u_applied_n) if out.valid else None
        self.r.append(float("nan") if v is None else v)


def _residual(cfg, stub=None, **kw):
    import numpy as np

    from lab.inprocess import simulate_payload_hover

    rec = _Recorder(cfg)
    simulate_payload_hover(cfg, stub, feedforward=rec, **kw)
    return np.asarray(rec.r)


def _trial(det_factory, r, k_cal0, k_arm, n_armed):
    """Calibrate on r[k_cal0:k_arm], arm, feed n_armed samples; the detection or None."""
    det = det_factory()
    for v in r[k_cal0:k_arm]:
        if v == v:
            det.update(v)
    det.arm()
    for v in r[k_arm:k_arm + n_armed]:
        if det.update(v) is not None:
            return det.detection
    return None


def run(quick: bool) -> list[Row]:
    import dataclasses
    import statistics

    from companion.control.pipeline import PipelineConfig
    from companion.control.robust import RobustParams
    from companion.control.profile import DisturbanceProfile
    from companion.control.sync import OnsetDetector, SyncParams, threshold_for_false_alarm_rate
    from sitl_stub.params import StubParams, WindParams

    cfg = PipelineConfig()
    ts = cfg.sample_time_s
    base = SyncParams()
    thr_rule = threshold_for_false_alarm_rate(TARGET_FA_PER_10_MIN, base, ts)
    flown = RobustParams().sync  # what the robust feed-forward arms
    settings = {"default": base, "rule": dataclasses.replace(base, threshold=thr_rule),
                f"flown by idob ({flown.threshold:g})": flown}
    n_armed = int(round((base.fit_s + base.lookback_s + base.window_s) / ts))
    rows = [Row(NAME, f"threshold from the rule ({TARGET_FA_PER_10_MIN:g} FA / 10 min)", thr_rule, "chi2"),
            Row(NAME, "threshold default", base.threshold, "chi2")]
    profile = DisturbanceProfile()
    k_cmd = 500
    for mass in (0.1, 0.2, 0.3, 0.4, 0.5):
        prof = profile.box_force_n(mass, ts_s=ts, t_carry_s=10.0)[:1000]
        rs = [_residual(cfg, seed=s, payload_mass_kg=mass, t_release_s=None, duration_s=9.0) for s in (1, 2, 3)]
        for tag, sp in settings.items():
            delays = []
            for r in rs:
                d = _trial(lambda: OnsetDetector(prof, ts, sp), r, 1, k_cmd, n_armed)
                delays.append(float("inf") if d is None else 1000.0 * (d.detected_step + 1) * ts)
            med = statistics.median(delays)
            rows.append(Row(NAME, f"{mass:.1f} kg, threshold {tag}: detection delay (median of 3 seeds)", med, "ms",
                            f"<= {TARGET_MS:g}", med <= TARGET_MS))
    # false alarms in a no-box hover (the 0.5 kg template: the one a 0.5 kg plan arms)
    prof = profile.box_force_n(0.5, ts_s=ts, t_carry_s=10.0)[:1000]
    minutes = 2.0 if quick else 10.0
    hover_s = minutes * 60.0 * 1.0
    trial = int(round(2.0 / ts)) + n_armed
    n_trials = int(hover_s / (n_armed * ts))
    r = _residual(cfg, seed=7, t_grasp_s=None, t_release_s=None, duration_s=n_trials * trial * ts + 1.0)
    for tag, sp in settings.items():
        fa = sum(_trial(lambda: OnsetDetector(prof, ts, sp), r, i * trial + 1, i * trial + 200, n_armed) is not None
                 for i in range(n_trials))
        armed_min = n_trials * n_armed * ts / 60.0
        rate = fa * 10.0 / armed_min
        rows.append(Row(NAME, f"no box, threshold {tag}: false alarms per 10 min armed ({armed_min:.1f} min)", rate,
                        "1/10min", f"<= {TARGET_FA_PER_10_MIN:g}", rate <= TARGET_FA_PER_10_MIN))
    # gusts: one per flight, in the armed window
    n_gust = 4 if quick else 10
    stub = StubParams()
    gust_r = []
    for s in range(n_gust):
        wind = WindParams(gust_peak_m_s=2.0, gust_duration_s=1.0, gust_start_s=5.2)
        gust_r.append(_residual(cfg, dataclasses.replace(stub, wind=wind), seed=11 + s, t_grasp_s=None,
                                t_release_s=None, duration_s=9.0))
    # the default world's gusts (peak 0-1 m/s, 0.5-2 s, seeded draws), each starting in the armed window
    import random

    rng = random.Random(5)
    t_arm = k_cmd * ts
    window_s = n_armed * ts
    n_wh = 10 if quick else 40
    wh_r = []
    for s in range(n_wh):
        wind = WindParams(gust_peak_m_s=rng.uniform(0.0, 1.0), gust_duration_s=rng.uniform(0.5, 2.0),
                          gust_start_s=t_arm + rng.uniform(-0.5, window_s))
        wh_r.append(_residual(cfg, dataclasses.replace(stub, wind=wind), seed=31 + s, t_grasp_s=None,
                              t_release_s=None, duration_s=t_arm + window_s + 1.0))
    for tag, sp in settings.items():
        fa = sum(_trial(lambda: OnsetDetector(prof, ts, sp), g, 1, k_cmd, n_armed) is not None for g in gust_r)
        rows.append(Row(NAME, f"no box, 2 m/s 1 s gust in the window, threshold {tag}: windows with a false alarm",
                        fa / n_gust, "fraction"))
        fa = sum(_trial(lambda: OnsetDetector(prof, ts, sp), g, 1, k_cmd, n_armed) is not None for g in wh_r)
        rows.append(Row(NAME, f"no box, a default-world gust (0-1 m/s, 0.5-2 s) in the window, threshold {tag}: "
                        "windows with a false alarm", fa / n_wh, "fraction"))
    return rows
