"""PX4's hover-thrust estimator replayed on real PX4 logs against PX4's own estimate.

For every ``shared/logs/flights/*.ulg`` (the repository's sibling ``shared`` folder): the module
of :mod:`companion.control.hte` runs on the log's inputs (:mod:`companion.replay.hte_feed`,
``az_source="auto"``: one step per EKF step, with ``az`` rebuilt from ``sensor_combined`` where
the local position was logged at 10 Hz, else one step per logged sample) and is compared with
the log's ``hover_thrust_estimate.hover_thrust`` where PX4 says ``valid``: over the whole log,
over its longest hover and over its fastest thrust change (:mod:`companion.replay.hte_windows`).
The column ``var / PX4 var`` (median of our estimate's variance over PX4's logged one) checks
that the replay ran PX4's steps: a replay with the wrong number of steps or the wrong ``dt``
has another covariance (the 10 Hz logged rate alone gives ~10).
Goals per log and per window (the project's acceptance): median |diff| <= 0.002, 95th
percentile <= 0.01.

Diagnostics (information only, no goal): the thrust we fused against the one PX4's own logged
innovation implies (:func:`companion.replay.hte_feed.implied_thrust`), with the thrust topics
merged and with the one topic PX4 reads alone; and one row per log: for a log whose ``az`` was rebuilt,
the replay on the logged 10 Hz ``az`` alone (``az_source="logged"``); for a log kept at the EKF
rate, the replay on the log decimated to ~10 Hz. Both show how much the logged rate alone costs.

``--before DIR`` also replays every log with the code of another checkout ``DIR`` (run in a
subprocess with ``PYTHONPATH=DIR``) and prints both, for a before / after comparison.

Run: ``python -m bench.bench_hte_logs [--quick] [--before DIR]`` (table, JSON in
``bench/results/hte_logs.json`` and ``hte_logs_detail.json``) or ``python -m bench.run hte_logs``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from bench.common import Row, print_table, write_json

NAME = "hte_logs"
FLIGHTS = Path(__file__).resolve().parents[1].parent / "shared" / "logs" / "flights"
MEDIAN_MAX = 0.002
P95_MAX = 0.01
_LOG = logging.getLogger(__name__)

_PER_SAMPLE = ("t_s", "accel_z_ned_m_s2", "vx_m_s", "vy_m_s", "vz_ned_m_s", "dist_bottom_m", "thrust_up_norm")
#: Run in the ``--before`` checkout: its replay of every log, as JSON on stdout.
_BEFORE_SNIPPET = """
import json, sys
from companion.replay.hte_feed import read_hte_feed, run_hte_feed
out = {}
for path in sys.argv[1:]:
    r = run_hte_feed(read_hte_feed(path))
    out[path] = {"t_s": r.t_s.tolist(), "hover": r.hover_thrust_norm.tolist(), "valid": r.valid.tolist(),
                 "range": list(r.range_norm), "var": list(getattr(r, "hover_thrust_var", []))}
print(json.dumps(out))
"""


def _decimated(feed, step: int):
    k = np.arange(0, feed.t_s.shape[0], step)
    return dataclasses.replace(feed, **{f: getattr(feed, f)[k] for f in _PER_SAMPLE})


def _rows(label: str, cmp: dict, *, goals: bool) -> list[Row]:
    med, p95, mx = cmp["median_abs_diff"], cmp["p95_abs_diff"], cmp["max_abs_diff"]
    return [
        Row(NAME, f"{label}: valid samples", float(cmp["samples"]), "n"),
        Row(NAME, f"{label}: median |diff|", med, "norm", f"<= {MEDIAN_MAX}" if goals else "",
            (med <= MEDIAN_MAX) if goals else None),
        Row(NAME, f"{label}: p95 |diff|", p95, "norm", f"<= {P95_MAX}" if goals else "", (p95 <= P95_MAX) if goals else None),
        Row(NAME, f"{label}: max |diff|", mx, "norm"),
    ]


def _before_replays(root: Path, logs: list[Path]) -> dict:
    """The replays of ``logs`` by the code in checkout ``root`` (a subprocess on its PYTHONPATH)."""
    env = dict(os.environ, PYTHONPATH=str(root))
    done = subprocess.run([sys.executable, "-c", _BEFORE_SNIPPET, *map(str, logs)], env=env, capture_output=True,
                          text=True, check=True, cwd=str(root))
    return json.loads(done.stdout.strip().splitlines()[-1])


def _windows(feed) -> list:
    from companion.replay.hte_windows import fastest_thrust_change, longest_hover

    return [w for w in (longest_hover(feed), fastest_thrust_change(feed)) if w is not None]


def _thrust_vs_implied(feed) -> dict:
    """|vertical thrust we fused - the one PX4's logged innovation implies| (median, p95, n)."""
    from companion.replay.hte_feed import implied_thrust

    rows, px4 = implied_thrust(feed)
    d = np.abs(feed.thrust_up_norm[rows] - px4)
    d = d[np.isfinite(d)]
    if not d.size:
        return {"samples": 0, "median_abs_diff": None, "p95_abs_diff": None}
    return {"samples": int(d.size), "median_abs_diff": float(np.median(d)), "p95_abs_diff": float(np.percentile(d, 95))}


def _compare_all(feed, replay, windows) -> dict:
    from companion.replay.hte_feed import compare_with_px4

    out = {"overall": compare_with_px4(feed, replay)}
    for w in windows:
        cmp = compare_with_px4(feed, replay, (w.t_start_s, w.t_end_s))
        cmp.update(t_start_s=w.t_start_s, t_end_s=w.t_end_s, duration_s=w.duration_s, thrust_rate_1_s=w.thrust_rate_1_s)
        out[w.kind] = cmp
    return out


def measure(quick: bool = False, before: Path | None = None) -> tuple[list[Row], list[dict]]:
    """Rows for the table and one summary dict per log."""
    from companion.replay.hte_feed import HteReplay, compare_with_px4, read_hte_feed, run_hte_feed

    rows: list[Row] = []
    per_log: list[dict] = []
    logs = sorted(FLIGHTS.glob("*.ulg")) if FLIGHTS.is_dir() else []
    if not logs:
        _LOG.warning("no flight logs in %s: nothing measured", FLIGHTS)
    old = _before_replays(before, logs) if before is not None and logs else {}
    for path in logs:
        feed = read_hte_feed(path)
        windows = _windows(feed)
        parts = _compare_all(feed, run_hte_feed(feed), windows)
        short = path.stem
        for part, cmp in parts.items():
            rows += _rows(f"{short} ({feed.version}, az {feed.az_source}, {feed.mean_run_rate_hz:.0f} Hz) {part}",
                          cmp, goals=True)
        entry = {"log": path.name, "version": feed.version, "local_position_rate_hz": feed.mean_run_rate_hz,
                 "logged_local_position_rate_hz": feed.logged_local_position_rate_hz, "az_source": feed.az_source,
                 "az_source_note": feed.az_source_note, "thrust_source": feed.thrust_source, "replay": parts["overall"],
                 "windows": {k: v for k, v in parts.items() if k != "overall"}}
        if str(path) in old:
            o = old[str(path)]
            rep = HteReplay(np.asarray(o["t_s"]), np.asarray(o["hover"]), np.asarray(o["valid"], dtype=bool),
                            np.zeros(len(o["t_s"]), dtype=bool), tuple(o["range"]), np.asarray(o.get("var", [])))
            entry["before"] = _compare_all(feed, rep, windows)
        entry["thrust_vs_px4_implied"] = _thrust_vs_implied(feed)
        if not quick:
            single = read_hte_feed(path, thrust_merged=False)
            entry["thrust_vs_px4_implied_single_topic"] = _thrust_vs_implied(single)
            sc = compare_with_px4(single, run_hte_feed(single))
            rows += _rows(f"{short} thrust from one topic, not merged (diagnostic)", sc, goals=False)
            entry["single_thrust_topic"] = sc
            if feed.az_source == "imu":
                logged = read_hte_feed(path, az_source="logged")
                lc = compare_with_px4(logged, run_hte_feed(logged))
                rows += _rows(f"{short} logged az only, {logged.mean_run_rate_hz:.0f} Hz (diagnostic)", lc,
                              goals=False)
                entry["logged_az_only"] = lc
            else:
                step = max(1, int(round(feed.local_position_rate_hz / 10.0)))
                dec = _decimated(feed, step)
                d = compare_with_px4(dec, run_hte_feed(dec))
                rows += _rows(f"{short} decimated to 10 Hz (diagnostic)", d, goals=False)
                entry["decimated_10hz"] = d
        per_log.append(entry)
    return rows, per_log


def run(quick: bool) -> list[Row]:
    """The bench entry point of :mod:`bench.run`."""
    return measure(quick)[0]


def _fmt(c: dict | None) -> tuple[str, str, str]:
    if not c or not c.get("samples"):
        return "-", "-", "-"
    return f"{c['median_abs_diff']:.4f}", f"{c['p95_abs_diff']:.4f}", f"{c['max_abs_diff']:.4f}"


def _table(per_log: list[dict]) -> str:
    with_before = any("before" in e for e in per_log)
    header = ["log", "version", "az source", "lpos logged / run Hz", "part", "span s", "thrust rate /s", "n valid",
              "median |diff|", "p95 |diff|", "max |diff|", "var / PX4 var", "pass"]
    if with_before:
        header[8:8] = ["before median", "before p95", "before max"]
    body = []
    for e in per_log:
        parts = {"overall": e["replay"], **e["windows"]}
        for part, c in parts.items():
            ok = c["median_abs_diff"] <= MEDIAN_MAX and c["p95_abs_diff"] <= P95_MAX
            span = f"{c['duration_s']:.1f}" if "duration_s" in c else "all"
            rate = f"{c['thrust_rate_1_s']:.2f}" if "thrust_rate_1_s" in c else ""
            line = [e["log"], e["version"], e["az_source"],
                    f"{e['logged_local_position_rate_hz']:.0f} / {e['local_position_rate_hz']:.0f}", part, span, rate,
                    str(c["samples"]), *_fmt(c),
                    f"{c['var_ratio_median']:.3f}" if c.get("var_ratio_median") is not None else "-", "yes" if ok else "NO"]
            if with_before:
                line[8:8] = list(_fmt(e.get("before", {}).get(part)))
            body.append(tuple(line))
    widths = [max(len(x) for x in col) for col in zip(header, *body)]
    lines = ["  ".join(x.ljust(w) for x, w in zip(line, widths)) for line in [tuple(header), *body]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def main() -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args = sys.argv[1:]
    before = Path(args[args.index("--before") + 1]).resolve() if "--before" in args else None
    rows, per_log = measure(quick="--quick" in args, before=before)
    print(_table(per_log))
    for e in per_log:
        print(f"  {e['log']}: {e['az_source_note']}; thrust: {e['thrust_source']}")
    print()
    print("thrust fused vs the thrust PX4's logged innovation implies (|diff|, normalised): merged topics "
          "(the port) / the one topic PX4 reads alone")
    for e in per_log:
        m, one = e["thrust_vs_px4_implied"], e.get("thrust_vs_px4_implied_single_topic")
        line = f"  {e['log']}: n {m['samples']}, median {m['median_abs_diff']:.2e}, p95 {m['p95_abs_diff']:.2e}"
        if one:
            line += f" / median {one['median_abs_diff']:.2e}, p95 {one['p95_abs_diff']:.2e}"
        print(line)
    print()
    print_table(rows)
    out = Path(__file__).resolve().parent / "results" / f"{NAME}.json"
    write_json(rows, out)
    out.with_name(f"{NAME}_detail.json").write_text(json.dumps(per_log, indent=1))
    return 0 if all(r.ok is not False for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
