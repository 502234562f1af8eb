"""What the LSTM adds: ``idob-lstm`` (plan from the LSTM's ``d_p``) against ``idob`` (plan from ``d_out``).

The paper's chain is CNN -> mass -> output-disturbance profile ``d_out`` -> LSTM -> input
disturbance ``d_p`` -> learning-filter synthesis -> feed-forward. ``idob`` synthesises its plan
against ``d_out`` directly (the default since this measurement found no difference); ``idob-lstm``
is the same robust flight with the plan from the LSTM's ``d_p``
(``companion.idob.plan_from_frames(disturbance="lstm")``). Two measurements:

* per weight class (the shipped checkpoints, 10 s carry, cdob's loop, look-ahead filter): how far
  the LSTM's ``d_p`` is from ``d_out`` (RMS and max, N), the certificates' predicted ratio
  ``||e|| / ||e_p||`` of both plans and the largest difference of their feed-forward ``d_f`` (N);
* a paired campaign (``lab.campaign``, default warehouse world, ``cdob,idob-lstm,idob``): the paired
  figures of both against cdob and ``idob-lstm`` against ``idob`` sample by sample (ratio,
  difference, Wilcoxon signed-rank p-value).

No goal is checked: the figures decide whether the LSTM stays in the default chain.

Usage::

    python -m bench.run lstm_contribution            # N = 200, seed 7, 2 workers
    python -m bench.run lstm_contribution --quick    # N = 20

Writes ``bench/results/lstm_contribution_detail.json`` and the campaign to
``bench/results/lstm_contribution_campaign/``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bench.common import Row

__all__ = ["CAMPAIGN_SEED", "run"]

NAME = "lstm_contribution"
HERE = Path(__file__).resolve().parent
#: Campaign seed (the README's robust-idob campaign uses 7 too) and sizes.
CAMPAIGN_SEED, N_FULL, N_QUICK, WORKERS = 7, 200, 20, 2


def per_class() -> list[dict]:
    """``d_p`` against ``d_out`` and the two plans, per weight class (see the module docstring)."""
    from companion.control.certificate import design_feedforward
    from companion.control.learning import flight_tracking_loop
    from companion.control.pipeline import config_for_mode
    from companion.idob import load_predictor, synthesis_params
    from lab.campaign import IMAGE_LOOP, IMAGE_MODES

    carry_s = 10.0
    predictor = load_predictor(None, carry_s)
    cfg = config_for_mode(IMAGE_LOOP)
    loop = flight_tracking_loop(cfg, actuator_time_constant_s=cfg.vehicle.motor_time_constant_s)
    params = synthesis_params(IMAGE_MODES["idob"], cfg)
    out = []
    for k, mass in zip(predictor.classes, predictor.class_mass_kg):
        d_out, d_p = (np.asarray(v, dtype=float) for v in predictor.disturbance(mass))
        plans = {name: design_feedforward(d, loop, params=params) for name, d in (("lstm", d_p), ("dout", d_out))}
        a, b = (np.asarray(plans[n].d_f_n) for n in ("lstm", "dout"))
        m = min(a.size, b.size)
        out.append({"class": int(k), "mass_kg": float(mass), "d_out_peak_n": float(np.max(np.abs(d_out))),
                    "d_p_minus_d_out_rms_n": float(np.sqrt(np.mean((d_p - d_out) ** 2))),
                    "d_p_minus_d_out_max_n": float(np.max(np.abs(d_p - d_out))),
                    "predicted_ratio_lstm": float(plans["lstm"].certificate.predicted_ratio),
                    "predicted_ratio_dout": float(plans["dout"].certificate.predicted_ratio),
                    "passed_lstm": bool(plans["lstm"].certificate.passed),
                    "passed_dout": bool(plans["dout"].certificate.passed),
                    "d_f_diff_max_n": float(np.max(np.abs(a[:m] - b[:m]))),
                    "d_f_peak_n": float(np.max(np.abs(a)))})
    return out


def run(quick: bool = False) -> list[Row]:
    """Entry point of ``bench.run``."""
    from lab.campaign import LSTM_PAIR, CampaignSettings, run_campaign

    classes = per_class()
    print(f"{'class':>5s} {'d_out peak N':>12s} {'d_p-d_out rms N':>15s} {'max N':>8s} {'ratio lstm':>10s} "
          f"{'ratio dout':>10s} {'d_f diff max N':>14s}")
    for c in classes:
        print(f"{c['class']:5d} {c['d_out_peak_n']:12.3f} {c['d_p_minus_d_out_rms_n']:15.4f} "
              f"{c['d_p_minus_d_out_max_n']:8.4f} {c['predicted_ratio_lstm']:10.4f} {c['predicted_ratio_dout']:10.4f} "
              f"{c['d_f_diff_max_n']:14.4f}", flush=True)
    n = N_QUICK if quick else N_FULL
    settings = CampaignSettings(out_dir=HERE / "results" / f"{NAME}_campaign", n=n, seed=CAMPAIGN_SEED,
                                modes=("cdob", *LSTM_PAIR), workers=WORKERS, progress=False, figures=False)
    doc = run_campaign(settings)
    h2h = doc["lstm_contribution"]
    rows = [Row(NAME, f"class {c['class']}: d_p - d_out RMS", c["d_p_minus_d_out_rms_n"], "N") for c in classes]
    rows += [Row(NAME, f"class {c['class']}: predicted ratio lstm / dout",
                 c["predicted_ratio_lstm"] / c["predicted_ratio_dout"], "x") for c in classes]
    print(f"\ncampaign N={n} seed {CAMPAIGN_SEED} (default world), paired against cdob in the same sample:")
    print(f"{'mode':10s} {'median mm':>9s} {'p90 mm':>7s} {'ratio med':>9s} {'ratio p90':>9s} {'worse':>6s} "
          f"{'>10 %':>6s} {'max ratio':>9s} {'missed max':>10s}")
    for mode in ("cdob", *LSTM_PAIR):
        s, p = doc["summary"][mode], doc["paired"][mode]
        b = s["box_induced_peak_m"]
        missed = p["missed_ratio_max"] if p["missed_ratio_max"] is not None else float("nan")
        print(f"{mode:10s} {1000 * b['median']:9.2f} {1000 * b['p90']:7.2f} {p['ratio_median']:9.3f} "
              f"{p['ratio_p90']:9.3f} {p['worse_fraction']:6.3f} {p['worse_by_10pct_fraction']:6.3f} "
              f"{p['ratio_max']:9.3f} {missed:10.3f}")
        rows += [Row(NAME, f"{mode}: box-induced peak median", 1000 * b["median"], "mm"),
                 Row(NAME, f"{mode}: box-induced peak p90", 1000 * b["p90"], "mm"),
                 Row(NAME, f"{mode}: paired ratio median", p["ratio_median"], "x"),
                 Row(NAME, f"{mode}: paired ratio p90", p["ratio_p90"], "x"),
                 Row(NAME, f"{mode}: worse than cdob", p["worse_fraction"], "fraction"),
                 Row(NAME, f"{mode}: crash rate", s["crash_rate"], "fraction")]
    print(f"\n{h2h['mode']} / {h2h['other']} sample by sample (n={h2h['n']}): ratio median {h2h['ratio_median']:.4f} "
          f"(p10 {h2h['ratio_p10']:.4f}, p90 {h2h['ratio_p90']:.4f}), difference median "
          f"{1000 * h2h['diff_median_m']:.3f} mm, mean {1000 * h2h['diff_mean_m']:.3f} mm, max |diff| "
          f"{1000 * h2h['max_abs_diff_m']:.3f} mm; lower in {h2h['lower_fraction']:.3f}, higher in "
          f"{h2h['higher_fraction']:.3f} of the samples (by > 1 %); Wilcoxon p = {h2h['p_value']}")
    rows += [Row(NAME, "idob-lstm / idob ratio median", h2h["ratio_median"], "x"),
             Row(NAME, "idob-lstm / idob ratio p10", h2h["ratio_p10"], "x"),
             Row(NAME, "idob-lstm / idob ratio p90", h2h["ratio_p90"], "x"),
             Row(NAME, "idob-lstm - idob median difference", 1000 * h2h["diff_median_m"], "mm"),
             Row(NAME, "idob-lstm - idob max |difference|", 1000 * h2h["max_abs_diff_m"], "mm"),
             Row(NAME, "idob-lstm - idob Wilcoxon p", h2h["p_value"] if h2h["p_value"] is not None else 1.0, "")]
    detail = {"quick": quick, "n": n, "seed": CAMPAIGN_SEED, "per_class": classes, "summary": doc["summary"],
              "paired": doc["paired"], "lstm_contribution": h2h}
    path = HERE / "results" / f"{NAME}_detail.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(detail, indent=2))
    return rows
