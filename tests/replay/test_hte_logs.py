"""Replay of PX4's hover-thrust estimator on real PX4 logs against PX4's own estimate.

For every log in ``shared/logs/flights/`` the module runs on the logged inputs only (never the
log's own ``hover_thrust_estimate``), one step per logged ``vehicle_local_position`` sample,
with the log's MPC_THR_HOVER / HTE_* parameters. Acceptance where PX4 says ``valid``: median
|diff| <= 0.002 and 95th percentile <= 0.01.

Known exception, kept visible as a strict xfail: the v1.15.1 FMU-V6C log keeps
``vehicle_local_position`` at 10 Hz while PX4 ran the estimator at ~100 Hz on a vehicle with
strong vibration (logged ``az`` swings by +-7 m/s^2 between samples), so the replay fuses a
tenth of PX4's samples, each an aliased snapshot. Decimating the 125 Hz SITL log to 10 Hz
shows the same effect (see ``bench/bench_hte_logs.py``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.replay.hte_feed import compare_with_px4, read_hte_feed, replay_hte_ulog, run_hte_feed

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
FLIGHTS = SHARED / "logs" / "flights"
MEDIAN_MAX = 0.002
P95_MAX = 0.01

#: Logs that do not reach the acceptance at their logged rate, and why.
BELOW_RATE = {
    "px4-v1.15.1-fmuv6c-quadx-hover.ulg": "local position logged at 10 Hz vs PX4's ~100 Hz estimator rate, strong vibration",
}


def _flight_logs(*, mark_below_rate: bool = False) -> list:
    if not FLIGHTS.is_dir():
        return [pytest.param(None, marks=pytest.mark.skip(reason=f"{FLIGHTS} absent"))]
    logs = sorted(FLIGHTS.glob("*.ulg"))
    if not logs:
        return [pytest.param(None, marks=pytest.mark.skip(reason=f"no .ulg in {FLIGHTS}"))]
    return [pytest.param(p, id=p.name, marks=[pytest.mark.xfail(strict=True, reason=BELOW_RATE[p.name])]
                         if mark_below_rate and p.name in BELOW_RATE else []) for p in logs]


@pytest.mark.parametrize("path", _flight_logs(mark_below_rate=True))
def test_matches_px4_hover_thrust_estimate(path):
    # GIVEN: a real PX4 flight log with PX4's own hover_thrust_estimate
    feed = read_hte_feed(path)
    assert feed.px4_valid.any(), "the log has no valid PX4 estimate to compare with"
    # WHEN: our module runs on the logged inputs at the logged rate
    replay = run_hte_feed(feed)
    cmp = compare_with_px4(feed, replay)
    # THEN: it follows PX4's estimate where PX4 says valid
    assert cmp["samples"] >= 20
    assert cmp["median_abs_diff"] <= MEDIAN_MAX, cmp
    assert cmp["p95_abs_diff"] <= P95_MAX, cmp


@pytest.mark.parametrize("path", _flight_logs())
def test_replay_entry_is_complete(path):
    # GIVEN: a flight log WHEN replayed for replay.json THEN the entry has the trace and the comparison
    entry = replay_hte_ulog(path)
    n = len(entry["t_s"])
    assert n > 0 and len(entry["hover_thrust_norm"]) == n and len(entry["valid"]) == n
    assert entry["version"].startswith("v1.") and entry["thrust_source"]
    cmp = entry["px4_comparison"]
    assert cmp is not None and isinstance(cmp["px4_pinned_at_limit"], bool)
    assert np.all(np.isfinite(entry["hover_thrust_norm"]))


def test_ground_logs_never_fuse():
    # GIVEN: logs recorded on the ground (armed on the ground, or disarmed)
    ground = sorted((SHARED / "logs").glob("*.ulg")) if (SHARED / "logs").is_dir() else []
    if not ground:
        pytest.skip(f"no ground logs in {SHARED / 'logs'}")
    for path in ground:
        # WHEN: replayed THEN the estimator never leaves MPC_THR_HOVER and is never valid
        feed = read_hte_feed(path)
        replay = run_hte_feed(feed)
        assert not replay.valid.any() and not replay.fused.any(), path.name
        assert np.all(replay.hover_thrust_norm == pytest.approx(min(max(feed.mpc_thr_hover_norm, 0.1), 0.9))), path.name
