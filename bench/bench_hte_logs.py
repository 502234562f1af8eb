"""PX4's hover-thrust estimator replayed on real PX4 logs against PX4's own estimate.

For every ``shared/logs/flights/*.ulg`` (the repository's sibling ``shared`` folder): the module
of :mod:`companion.control.hte` runs on the log's inputs (:mod:`companion.replay.hte_feed`,
``az_source="auto"``: one step per EKF step, with ``az`` rebuilt from ``sensor_combined`` where
the local position was logged at 10 Hz, else one step per logged sample) and is compared with
the log's ``hover_thrust_estimate.hover_thrust`` where PX4 says ``valid``. Goals per log (the
project's acceptance): median |diff| <= 0.002, 95th percentile <= 0.01.

One diagnostic row per log is information only (no goal): for a log whose ``az`` was rebuilt,
the replay on the logged 10 Hz ``az`` alone (``az_source="logged"``); for a log kept at the EKF
rate, the replay on the log decimated to ~10 Hz. Both show how much the logged rate alone costs.

Run: ``python -m bench.bench_hte_logs`` (table, JSON in ``bench/results/hte_logs.json``) or
``python -m bench.run hte_logs``.
"""

from __future__ import annotations

import dataclasses
import logging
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


def measure(quick: bool = False) -> tuple[list[Row], list[dict]]:
    """Rows for the table and one summary dict per log."""
    from companion.replay.hte_feed import compare_with_px4, read_hte_feed, run_hte_feed

    rows: list[Row] = []
    per_log: list[dict] = []
    logs = sorted(FLIGHTS.glob("*.ulg")) if FLIGHTS.is_dir() else []
    if not logs:
        _LOG.warning("no flight logs in %s: nothing measured", FLIGHTS)
    for path in logs:
        feed = read_hte_feed(path)
        cmp = compare_with_px4(feed, run_hte_feed(feed))
        short = path.stem
        rows += _rows(f"{short} ({feed.version}, az {feed.az_source}, {feed.local_position_rate_hz:.0f} Hz)", cmp,
                      goals=True)
        entry = {"log": path.name, "version": feed.version, "local_position_rate_hz": feed.local_position_rate_hz,
                 "logged_local_position_rate_hz": feed.logged_local_position_rate_hz, "az_source": feed.az_source,
                 "az_source_note": feed.az_source_note, "thrust_source": feed.thrust_source, "replay": cmp}
        if not quick:
            if feed.az_source == "imu":
                logged = read_hte_feed(path, az_source="logged")
                lc = compare_with_px4(logged, run_hte_feed(logged))
                rows += _rows(f"{short} logged az only, {logged.local_position_rate_hz:.0f} Hz (diagnostic)", lc,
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


def _table(per_log: list[dict]) -> str:
    header = ("log", "version", "az source", "lpos logged / run Hz", "n valid", "median |diff|", "p95 |diff|",
              "max |diff|", "pass")
    body = []
    for e in per_log:
        c = e["replay"]
        ok = c["median_abs_diff"] <= MEDIAN_MAX and c["p95_abs_diff"] <= P95_MAX
        body.append((e["log"], e["version"], e["az_source"],
                     f"{e['logged_local_position_rate_hz']:.0f} / {e['local_position_rate_hz']:.0f}", str(c["samples"]),
                     f"{c['median_abs_diff']:.4f}", f"{c['p95_abs_diff']:.4f}", f"{c['max_abs_diff']:.4f}",
                     "yes" if ok else "NO"))
    widths = [max(len(x) for x in col) for col in zip(header, *body)]
    lines = ["  ".join(x.ljust(w) for x, w in zip(line, widths)) for line in [header, *body]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def main() -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    rows, per_log = measure(quick="--quick" in sys.argv[1:])
    print(_table(per_log))
    for e in per_log:
        print(f"  {e['log']}: {e['az_source_note']}")
    print()
    print_table(rows)
    out = Path(__file__).resolve().parent / "results" / f"{NAME}.json"
    write_json(rows, out)
    detail = out.with_name(f"{NAME}_detail.json")
    import json

    detail.write_text(json.dumps(per_log, indent=1))
    return 0 if all(r.ok is not False for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
