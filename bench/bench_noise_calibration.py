"""Sensor-noise calibration: the spread of z, vz and az about their trend on real PX4 hovers and on the stub.

What the companion receives is PX4's estimate (LOCAL_POSITION_NED: z, vz) and the IMU
(HIGHRES_IMU: body specific force, which the stub publishes as NED acceleration), so the same
figures are taken on both:

* **hover windows** (logs): samples that are airborne (``vehicle_land_detected.landed`` false,
  more than ``EDGE_S`` after take-off and before touch-down), whose centred ``STEADY_S`` moving
  mean of |vz| is below ``VZ_MAX_M_S`` and whose thrust's centred ``STEADY_S`` moving standard
  deviation is below ``THRUST_STD_MAX`` of the airborne median thrust; runs of at least
  ``MIN_WINDOW_S``;
* **residual**: the signal minus its centred ``TREND_S`` moving average (the trend is the real,
  slow motion), computed on the whole series and kept inside the windows;
* **figures** per quantity: the residual's standard deviation, its lag-1 autocorrelation at the
  rate the signal is sampled (z, vz: the logged ``vehicle_local_position`` rate; az: EKF2's rate,
  rebuilt from the full-rate ``sensor_combined`` by :mod:`companion.replay.hte_imu`) and the
  equivalent Gauss-Markov correlation time ``-dt / ln(rho1)``.

On the stub: a no-box offline hover (:func:`lab.inprocess.simulate_payload_hover`) recording
what the pipeline measured, decimated to each log's rates, the whole flight after ``EDGE_S`` as
the window. ``fit`` chooses sigma and tau of a bare Gauss-Markov process whose figures (same
detrending, same rate) match a target.

Run ``python -m bench.bench_noise_calibration`` (prints the tables, writes
``bench/results/noise_calibration.json``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

import numpy as np

NAME = "noise_calibration"
TREND_S, STEADY_S, EDGE_S, MIN_WINDOW_S = 1.0, 2.0, 3.0, 4.0
VZ_MAX_M_S, THRUST_STD_MAX = 0.1, 0.02
LOG_DIR = Path(__file__).resolve().parents[2] / "shared" / "logs" / "flights"
QUANTITIES = ("z", "vz", "az")
UNITS = {"z": "m", "vz": "m/s", "az": "m/s^2"}


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average over ``n`` samples (odd), shrinking at the ends."""
    n = max(1, int(n) | 1)
    c = np.concatenate([[0.0], np.cumsum(x)])
    i = np.arange(x.size)
    lo = np.clip(i - n // 2, 0, x.size)
    hi = np.clip(i + n // 2 + 1, 0, x.size)
    return (c[hi] - c[lo]) / (hi - lo)


def moving_std(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving standard deviation over ``n`` samples."""
    m = moving_average(x, n)
    return np.sqrt(np.maximum(moving_average(x * x, n) - m * m, 0.0))


def runs(mask: np.ndarray, min_len: int) -> list[tuple[int, int]]:
    """``[start, stop)`` index runs of True at least ``min_len`` long."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2]) if b - a >= min_len]


def residual_figures(x: np.ndarray, rate_hz: float, windows: list[tuple[int, int]]) -> dict:
    """Std, lag-1 autocorrelation and equivalent tau of ``x`` minus its ``TREND_S`` moving average."""
    r = x - moving_average(x, int(round(TREND_S * rate_hz)))
    parts = [r[a:b] for a, b in windows]
    pooled = np.concatenate(parts)
    num = sum(float(np.dot(p[1:] - p.mean(), p[:-1] - p.mean())) for p in parts)
    den = sum(float(np.dot(p - p.mean(), p - p.mean())) for p in parts)
    rho = num / den if den > 0 else float("nan")
    tau = -1.0 / (rate_hz * math.log(rho)) if 0.0 < rho < 1.0 else 0.0
    return {"std": float(np.std(pooled)), "rho1": rho, "tau_s": tau, "rate_hz": rate_hz,
            "samples": int(pooled.size), "seconds": float(pooled.size / rate_hz)}


def _uniform(t: np.ndarray, x: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    tu = np.arange(t[0], t[-1], 1.0 / rate_hz)
    return tu, np.interp(tu, t, x)


def _windows(t: np.ndarray, rate_hz: float, airborne: np.ndarray, vz: np.ndarray, thrust: np.ndarray) -> list:
    n = int(round(STEADY_S * rate_hz))
    med = float(np.nanmedian(thrust[airborne])) if airborne.any() else float("nan")
    thr = np.nan_to_num(thrust, nan=0.0)
    ok = (airborne & (np.abs(moving_average(vz, n)) < VZ_MAX_M_S)
          & (moving_std(thr, n) < THRUST_STD_MAX * med))
    return runs(ok, int(round(MIN_WINDOW_S * rate_hz)))


def measure_log(path: Path) -> dict:
    """Figures of one ULog (see the module docstring)."""
    from pyulog import ULog

    from companion.replay.hte_feed import read_hte_feed

    feed = read_hte_feed(path, az_source="auto")
    lp = [d for d in ULog(str(path), ["vehicle_local_position"]).data_list if d.multi_id == 0][0].data
    t_lp = lp["timestamp"] * 1e-6
    lp_hz = float(1.0 / np.median(np.diff(t_lp)))
    ekf_hz = feed.local_position_rate_hz
    landed_at = feed.landed[np.clip(np.searchsorted(feed.landed_t_s, feed.t_s, side="right") - 1, 0, None)]
    air = ~landed_at.astype(bool)
    if air.any():
        t_air = feed.t_s[air]
        air &= (feed.t_s > t_air[0] + EDGE_S) & (feed.t_s < t_air[-1] - EDGE_S)
    out = {"log": path.name, "az_source": feed.az_source, "az_note": feed.az_source_note}
    for name, t_src, x, rate in (("z", t_lp, lp["z"], lp_hz), ("vz", t_lp, lp["vz"], lp_hz),
                                 ("az", feed.t_s, feed.accel_z_ned_m_s2, ekf_hz)):
        tu, xu = _uniform(t_src, np.asarray(x, dtype=float), rate)
        air_u = np.interp(tu, feed.t_s, air.astype(float)) > 0.999
        vz_u = np.interp(tu, feed.t_s, feed.vz_ned_m_s)
        th_u = np.interp(tu, feed.t_s, np.nan_to_num(feed.thrust_up_norm, nan=0.0))
        win = _windows(tu, rate, air_u, vz_u, th_u)
        if not win:
            out[name] = None
            continue
        out[name] = residual_figures(xu, rate, win)
        out[name]["windows_s"] = [(round(float(tu[a] - feed.t_s[0]), 1), round(float(tu[b - 1] - feed.t_s[0]), 1))
                                  for a, b in win]
    return out


class _Recorder:
    """A zero feed-forward that records what the pipeline measured (z, vz, az; z up)."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, float, float, float]] = []

    def value(self, steps_since_grasp, steps_since_release) -> float:  # noqa: ARG002 - the Feedforward interface
        return 0.0

    def observe(self, time_s: float, output) -> None:
        self.rows.append((time_s, output.z_m, output.vz_m_s, output.az_m_s2))


def measure_stub(rates_hz: dict[str, float], *, noise=None, seed: int = 1, duration_s: float = 40.0,
                 mode: str = "cdob-paper") -> dict:
    """The same figures on a no-box stub hover, each quantity decimated to ``rates_hz[name]``."""
    from companion.control.pipeline import config_for_mode
    from lab.inprocess import simulate_payload_hover
    from sitl_stub.params import StubParams

    params = StubParams() if noise is None else dataclasses.replace(StubParams(), sensors=noise)
    rec = _Recorder()
    simulate_payload_hover(config_for_mode(mode), params, seed, duration_s=duration_s, t_grasp_s=None,
                           t_release_s=None, feedforward=rec)
    arr = np.array(rec.rows, dtype=float)
    t = arr[:, 0]
    ctrl_hz = float(1.0 / np.median(np.diff(t)))
    out = {"control_rate_hz": ctrl_hz}
    for col, name in ((1, "z"), (2, "vz"), (3, "az")):
        step = max(1, int(round(ctrl_hz / rates_hz[name])))
        x = arr[::step, col]
        rate = ctrl_hz / step
        start = int(math.ceil(EDGE_S * rate))
        out[name] = residual_figures(x, rate, [(start, x.size)])
    return out


def gauss_markov(sigma: float, tau_s: float, rate_hz: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """A stationary first-order Gauss-Markov sequence sampled at ``rate_hz`` (as the stub draws it)."""
    a = math.exp(-1.0 / (rate_hz * tau_s))
    w = rng.standard_normal(n) * sigma * math.sqrt(1.0 - a * a)
    x = np.empty(n)
    x[0] = sigma * rng.standard_normal()
    for i in range(1, n):
        x[i] = a * x[i - 1] + w[i]
    return x


def fit(target: dict, *, seconds: float = 2000.0, seed: int = 0) -> tuple[float, float]:
    """(sigma, tau_s) of a Gauss-Markov process whose residual figures at ``target['rate_hz']``
    match ``target`` (lag-1 autocorrelation by bisection on log tau, then sigma by the std ratio)."""
    rate = target["rate_hz"]
    n = int(seconds * rate)

    def figures(tau_s: float) -> dict:
        x = gauss_markov(1.0, tau_s, rate, n, np.random.default_rng(seed))
        return residual_figures(x, rate, [(0, n)])

    lo, hi = math.log(1e-4), math.log(100.0)
    if figures(math.exp(lo))["rho1"] >= target["rho1"]:
        hi = lo
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if figures(math.exp(mid))["rho1"] < target["rho1"]:
            lo = mid
        else:
            hi = mid
    tau = math.exp(0.5 * (lo + hi))
    return target["std"] / figures(tau)["std"], tau


def main(argv: list[str] | None = None) -> int:
    """Print the tables and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", nargs="*", type=Path, default=sorted(LOG_DIR.glob("*.ulg")))
    ap.add_argument("--reference", default="fmuv6c", help="substring of the log the stub is compared with")
    ap.add_argument("--fit", action="store_true", help="also fit Gauss-Markov sigma/tau to each log's figures")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=f"bench/results/{NAME}.json")
    args = ap.parse_args(argv)
    if not args.logs:
        print(f"no logs found in {LOG_DIR}")
        return 1
    logs = [measure_log(p) for p in args.logs]
    print(f"{'log':40s} {'qty':3s} {'std':>9s} {'rho1':>6s} {'tau_s':>7s} {'rate':>6s} {'secs':>5s}")
    for lg in logs:
        for q in QUANTITIES:
            f = lg[q]
            if f is None:
                print(f"{lg['log']:40s} {q:3s}  no steady hover window")
                continue
            print(f"{lg['log']:40s} {q:3s} {f['std']:9.4f} {f['rho1']:6.3f} {f['tau_s']:7.3f} {f['rate_hz']:6.1f} "
                  f"{f['seconds']:5.1f}  {UNITS[q]}  windows {f['windows_s']}")
            if args.fit:
                f["fit_sigma"], f["fit_tau_s"] = fit(f)
                print(f"{'':40s}     Gauss-Markov fit: sigma {f['fit_sigma']:.4g} {UNITS[q]}, tau {f['fit_tau_s']:.4g} s")
    ref = next((lg for lg in logs if args.reference in lg["log"] and all(lg[q] for q in QUANTITIES)), None)
    result = {"logs": logs}
    if ref is not None:
        stub = measure_stub({q: ref[q]["rate_hz"] for q in QUANTITIES}, seed=args.seed)
        result["stub"], result["reference"] = stub, ref["log"]
        print(f"\nstub default noise, no-box hover (control {stub['control_rate_hz']:.0f} Hz), vs {ref['log']}:")
        for q in QUANTITIES:
            s, r = stub[q], ref[q]
            print(f"  {q:3s} std {s['std']:9.4f} (log {r['std']:9.4f}) {UNITS[q]:6s}  rho1 {s['rho1']:6.3f} "
                  f"(log {r['rho1']:6.3f}) at {s['rate_hz']:.1f} Hz")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
