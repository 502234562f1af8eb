"""``companion synthesize``: synthesise the learning filter for a configuration and print its certificate.

The nominal tracking system is built from the flight's own blocks (the pipeline's DOB ``Q``
and ``D``, the baseline's z channel ``C``, the ZOH double integrator ``G_n``), driven by the
predicted input disturbance ``d_p``: either a box profile of a weight class (the stub's
grasp/release shape, grasp at step 0, release after ``--release-after-s``) or a CSV file.

Exit status: 0 when the certificate passes, 1 when it fails or on a runtime error
(``error: ...`` on stderr), 2 on a usage error.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

__all__ = ["register", "run", "read_dp_csv", "format_certificate"]

_LOG = logging.getLogger(__name__)

BOX_CLASSES = (1, 2, 3, 4, 5)
DEFAULT_BOX_CLASS = 5          # 0.5 kg, the stub's default box


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "synthesize", help="synthesise the learning filter and print its certificate",
        description=(
            "Run the nominal tracking system on the predicted input disturbance d_p, synthesise the "
            "learning filter L (causal FIR or look-ahead FIR, by linear programming) and print the "
            "certificate of the error system E: stability, H-infinity norm (slycot and a dense grid), "
            "|E| over the band holding 99.9 % of e_p's energy, the predicted ||e||/||e_p||, E(-1). "
            "Exit 0 if it passes, 1 if not."),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--mass-kg", type=float, default=None,
                   help="nominal vehicle mass of G_n, C and the DOB, kg (None: the pipeline's, 1.2)")
    p.add_argument("--actuator-tau-s", type=float, default=None,
                   help="motor time constant modelled in G_n (default: the flight's, [pipeline.vehicle] "
                        "motor_time_constant_s = 0.03; 0: the paper's double integrator)")
    p.add_argument("--config", type=Path, default=None, metavar="TOML",
                   help="the flight's configuration file; its [pipeline] table sets C, Q and D (default: "
                        "the image-based DOB's loop, cdob's velocity DOB; [pipeline.dob] keys override it)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--box-class", type=int, choices=BOX_CLASSES, default=None, metavar="K",
                     help=f"box weight class 1..5, mass 0.1 K kg (None: class {DEFAULT_BOX_CLASS} unless --dp-csv)")
    src.add_argument("--dp-csv", type=Path, default=None, metavar="FILE",
                     help="d_p in newtons, z up (box negative), one row per control step, row 0 at the grasp "
                          "command; one column, or two (time_s, d_p_n) with uniform spacing Ts; header optional")
    p.add_argument("--release-after-s", type=float, default=10.0, help="box profile: release time after the grasp")
    p.add_argument("--duration-s", type=float, default=11.0, help="box profile: length of d_p, at most 600 s")
    p.add_argument("--transient-s", type=float, default=1.0, help="box profile: grasp/release ramp length")
    p.add_argument("--filter", choices=("causal", "lookahead"), default="lookahead",
                   help="learning-filter kind (default lookahead, as companion fly and the demo fly it)")
    p.add_argument("--taps", type=int, default=None,
                   help="FIR taps (default: the flight's, companion.idob.synthesis_params: 60 for the causal "
                        "filter with the motor lag, else 40)")
    p.add_argument("--lookahead-steps", type=int, default=None,
                   help="look-ahead in samples for --filter lookahead (None: taps // 2)")
    p.add_argument("--json", action="store_true", help="print the certificate as JSON")
    p.add_argument("--out", type=Path, default=None, metavar="FILE",
                   help="also write the whole feed-forward plan (d_f, d_p, e_p, e, filter, certificate) as JSON")
    p.set_defaults(func=run)


def read_dp_csv(path: Path, ts_s: float):
    """``d_p`` (N) from a CSV file (see ``--dp-csv``).

    Raises
    ------
    ValueError
        On a missing or unreadable file, non-numeric rows, or a time column whose spacing is not ``ts_s``.
    """
    import numpy as np

    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror or exc}") from None
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        fields = [f.strip() for f in line.replace(";", ",").split(",")]
        try:
            values = [float(f) for f in fields]
        except ValueError:
            if not rows and number == 1:
                continue          # header
            raise ValueError(f"{path}:{number}: not a number in {line!r}") from None
        if rows and len(values) != len(rows[0]):
            raise ValueError(f"{path}:{number}: expected {len(rows[0])} columns, got {len(values)}")
        rows.append(values)
    if not rows:
        raise ValueError(f"{path}: no data rows")
    data = np.asarray(rows, dtype=float)
    if data.shape[1] not in (1, 2):
        raise ValueError(f"{path}: expected 1 column (d_p_n) or 2 (time_s, d_p_n), got {data.shape[1]}")
    if not np.all(np.isfinite(data)):
        raise ValueError(f"{path}: non-finite values")
    if data.shape[1] == 2:
        steps = np.diff(data[:, 0])
        if steps.size and not np.allclose(steps, ts_s, rtol=0.0, atol=1e-6):
            raise ValueError(f"{path}: time column must be spaced by Ts = {ts_s} s")
        return data[:, 1]
    return data[:, 0]


def format_certificate(cert, header: list[str]) -> str:
    """Human-readable table of a :class:`~companion.control.certificate.Certificate`."""
    thr = cert.thresholds

    def yes(ok: bool) -> str:
        return "yes" if ok else "NO"

    gamma_src = "slycot" if cert.gamma_slycot is not None else "grid"
    rows = [
        ("E stable: max |eig(A_E)|", f"{cert.max_abs_eig:.6f}", "< 1", yes(cert.stable)),
        (f"gamma = ||E||_inf ({gamma_src})", f"{cert.gamma:.5f}", f"<= {thr.gamma_max}", yes(cert.gamma <= thr.gamma_max)),
        ("  by dense grid", f"{cert.gamma_grid:.5f}", "agree 1e-3", ""),
        ("  peak frequency", f"{cert.gamma_peak_hz:.3f} Hz", "", ""),
        (f"in-band max |E| ({cert.band_low_hz:.3f}-{cert.band_high_hz:.3f} Hz)", f"{cert.in_band_max_abs_e:.4g}",
         f"<= {thr.in_band_max_abs_e}", yes(cert.in_band_max_abs_e <= thr.in_band_max_abs_e)),
        ("predicted ||e|| / ||e_p||", f"{cert.predicted_ratio:.4g}", f"<= {thr.ratio_max}",
         yes(cert.predicted_ratio <= thr.ratio_max)),
        ("  ||e_p||, ||e|| (m)", f"{cert.e_p_norm_m:.4g}, {cert.e_norm_m:.3g}", "", ""),
        ("E(-1)", f"{cert.e_at_minus_one:.6f}",
         "= 1 for any L" if abs(cert.e_at_minus_one - 1.0) < 1e-6 else "no zero at -1", ""),
        ("synthesis + certificate", f"{cert.synthesis_time_s:.2f} s", "", ""),
    ]
    widths = [max(len(r[i]) for r in rows + [("check", "value", "threshold", "ok")]) for i in range(4)]
    lines = list(header)
    for r in [("check", "value", "threshold", "ok"), *rows]:
        lines.append("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())
    lines.insert(len(header) + 1, "  ".join("-" * w for w in widths))
    lines.append(f"gamma method: {cert.gamma_method}")
    lines.append("result: " + ("PASS" if cert.passed else "FAIL: " + "; ".join(cert.failures)))
    lines.append(f"note: {cert.note}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from mavkit.config import ConfigError, from_mapping, read_toml, replace_checked, to_mapping
    from companion.idob import synthesis_params
    from companion.control.certificate import design_feedforward
    from companion.control.learning import flight_tracking_loop
    from companion.control.synthesis import SynthesisParams
    from companion.control.profile import DisturbanceProfile
    from companion.control.pipeline import MODE_DOB, PipelineConfig

    try:
        # the flight's loop: the image-based DOB flies cdob's DOB (MODE_DOB), under the TOML's own [pipeline.dob] keys
        table = read_toml(args.config).get("pipeline", {}) if args.config else {}
        if not isinstance(table, dict):
            raise ConfigError(f"{args.config}: [pipeline] is not a table")
        table = dict(table)
        if not isinstance(table.get("dob", {}), dict):
            raise ConfigError(f"{args.config}: [pipeline.dob] is not a table")
        table["dob"] = {**to_mapping(MODE_DOB["idob"]), **table.get("dob", {})}
        cfg = from_mapping(PipelineConfig, table)
        if args.mass_kg is not None:
            if not (math.isfinite(args.mass_kg) and args.mass_kg > 0):
                raise ConfigError(f"--mass-kg must be a positive number, got {args.mass_kg}")
            cfg = replace_checked(cfg, vehicle=replace_checked(cfg.vehicle, mass_kg=args.mass_kg))
        if args.actuator_tau_s is not None:
            if not (math.isfinite(args.actuator_tau_s) and 0.0 <= args.actuator_tau_s <= 1.0):
                raise ConfigError(f"--actuator-tau-s must be in [0, 1] s, got {args.actuator_tau_s}")
            cfg = replace_checked(cfg, vehicle=replace_checked(cfg.vehicle, motor_time_constant_s=args.actuator_tau_s))
        tau_s = cfg.vehicle.motor_time_constant_s
        params_map = to_mapping(synthesis_params(args.filter, cfg))  # the flight's configuration
        if args.taps is not None:
            params_map["taps"] = args.taps
        if args.lookahead_steps is not None:
            params_map["lookahead_steps"] = args.lookahead_steps
        params = from_mapping(SynthesisParams, params_map)
        ts = cfg.sample_time_s
        if args.dp_csv is not None:
            d_p = read_dp_csv(args.dp_csv, ts)
            source = f"d_p from {args.dp_csv} ({d_p.size} samples)"
        else:
            if not 0.0 < args.duration_s <= 600.0:
                raise ConfigError(f"--duration-s must be in (0, 600] s, got {args.duration_s}")
            k = args.box_class if args.box_class is not None else DEFAULT_BOX_CLASS
            box_kg = 0.1 * k
            if not (math.isfinite(args.release_after_s) and args.release_after_s > 0):
                raise ConfigError(f"--release-after-s must be a positive number of seconds, got {args.release_after_s}")
            profile = DisturbanceProfile(transient_s=args.transient_s)
            d_p = profile.box_force_n(box_kg, ts_s=ts, t_carry_s=args.release_after_s,
                                      n_samples=int(round(args.duration_s / ts)),
                                      gravity_m_s2=cfg.vehicle.gravity_m_s2)
            source = (f"box class {k} ({box_kg:.1f} kg): grasp at step 0, release after {args.release_after_s:g} s, "
                      f"ramps {args.transient_s:g} s, {d_p.size} samples")
        loop = flight_tracking_loop(cfg, actuator_time_constant_s=tau_s)
        plan = design_feedforward(d_p, loop, params=params)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    cert = plan.certificate
    if args.out is not None:
        try:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(plan.to_dict(), indent=2))
        except OSError as exc:
            print(f"error: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
            return 1
    if args.json:
        print(cert.to_json())
    else:
        dob = cfg.dob
        header = [
            f"learning-filter certificate: {cert.filter_kind} FIR, {cert.taps} taps, look-ahead "
            f"{cert.lookahead_steps} samples, Ts = {cert.ts_s} s, E of order {cert.e_states}",
            f"vehicle {cfg.vehicle.mass_kg} kg, G_n motor lag {tau_s:g} s; "
            f"C = m [{cfg.baseline.kp_z_1_s2}, {cfg.baseline.kd_z_1_s}] on [e_z, e_vz]; "
            f"DOB {dob.q_kind} Q ({dob.q_bandwidth_hz} Hz), D from {dob.plant_input}; {source}",
        ]
        if args.out is not None:
            header.append(f"plan written to {args.out}")
        print(format_certificate(cert, header))
    return 0 if cert.passed else 1
