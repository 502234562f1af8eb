"""Replay of PX4's hover-thrust estimator on real PX4 logs against PX4's own estimate.

For every log in ``shared/logs/flights/`` the module runs on the logged inputs only (never the
log's own ``hover_thrust_estimate``) with the log's MPC_THR_HOVER / HTE_* parameters, one step
per EKF step as PX4 ran it: where ``vehicle_local_position`` was logged at 10 Hz (the real
flight controllers) ``az`` is rebuilt from the full-rate ``sensor_combined`` stream
(:mod:`companion.replay.hte_imu`), else the logged samples are used. Acceptance where PX4 says
``valid``: median |diff| <= 0.002 and 95th percentile <= 0.01, on every log.

Why the reconstruction: on the v1.15.1 FMU-V6C log (strong vibration, logged ``az`` swinging by
+-7 m/s^2 between samples) one step per 10 Hz logged sample misses the acceptance by far
(median 0.0074, p95 0.036); :func:`test_logged_rate_alone_misses_on_the_vibrating_log` keeps
that visible.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.replay.hte_feed import compare_with_px4, read_hte_feed, replay_hte_ulog, run_hte_feed
from companion.replay.logdata import ReplayError

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
FLIGHTS = SHARED / "logs" / "flights"
MEDIAN_MAX = 0.002
P95_MAX = 0.01
V1_15 = FLIGHTS / "px4-v1.15.1-fmuv6c-quadx-hover.ulg"
SITL = FLIGHTS / "px4-v1.17-sitl-quadx-takeoff.ulg"
GROUND_NO_SAMPLE_TIME = SHARED / "logs" / "px4-cubeorange-vtol-ground.ulg"


def _flight_logs() -> list:
    if not FLIGHTS.is_dir():
        return [pytest.param(None, marks=pytest.mark.skip(reason=f"{FLIGHTS} absent"))]
    logs = sorted(FLIGHTS.glob("*.ulg"))
    if not logs:
        return [pytest.param(None, marks=pytest.mark.skip(reason=f"no .ulg in {FLIGHTS}"))]
    return [pytest.param(p, id=p.name) for p in logs]


def _need(path: Path) -> None:
    if not path.is_file():
        pytest.skip(f"{path} absent")


@pytest.mark.parametrize("path", _flight_logs())
def test_matches_px4_hover_thrust_estimate(path):
    # GIVEN: a real PX4 flight log with PX4's own hover_thrust_estimate
    feed = read_hte_feed(path)
    assert feed.px4_valid.any(), "the log has no valid PX4 estimate to compare with"
    # WHEN: our module runs on the log's inputs at PX4's EKF rate (az source chosen automatically)
    replay = run_hte_feed(feed)
    cmp = compare_with_px4(feed, replay)
    # THEN: it follows PX4's estimate where PX4 says valid
    assert cmp["samples"] >= 20, cmp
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


def test_auto_rebuilds_az_where_local_position_was_logged_slowly():
    _need(V1_15)
    _need(SITL)
    # GIVEN: a real flight controller's log (local position at 10 Hz, sensor_combined at ~220 Hz)
    # and a SITL log (local position at the EKF rate)
    slow, fast = read_hte_feed(V1_15), read_hte_feed(SITL)
    # THEN: the first is replayed at the EKF rate on az rebuilt from the IMU, the second as logged
    assert slow.az_source == "imu" and "sensor_combined" in slow.az_source_note, slow.az_source_note
    assert slow.logged_local_position_rate_hz < 15.0 and slow.local_position_rate_hz > 90.0
    assert fast.az_source == "logged" and fast.local_position_rate_hz == pytest.approx(fast.logged_local_position_rate_hz)


def test_logged_rate_alone_misses_on_the_vibrating_log():
    _need(V1_15)
    # GIVEN: the v1.15.1 log WHEN replayed one step per logged 10 Hz local position only
    feed = read_hte_feed(V1_15, az_source="logged")
    cmp = compare_with_px4(feed, run_hte_feed(feed))
    # THEN: the acceptance is missed (why the IMU reconstruction exists)
    assert feed.az_source == "logged"
    assert cmp["median_abs_diff"] > MEDIAN_MAX or cmp["p95_abs_diff"] > P95_MAX, cmp


def test_imu_source_on_a_log_without_sample_times_is_refused():
    _need(GROUND_NO_SAMPLE_TIME)
    # GIVEN: a log whose vehicle_local_position has no timestamp_sample
    # WHEN: the IMU reconstruction is demanded THEN a clear error; "auto" falls back to the logged az
    with pytest.raises(ReplayError, match="cannot rebuild az from the IMU: .*timestamp_sample"):
        read_hte_feed(GROUND_NO_SAMPLE_TIME, az_source="imu")
    feed = read_hte_feed(GROUND_NO_SAMPLE_TIME)
    assert feed.az_source == "logged" and "not possible" in feed.az_source_note


def test_unknown_az_source_is_rejected():
    # GIVEN/WHEN: an unknown az source THEN a one-line ValueError before any file is read
    with pytest.raises(ValueError, match="az_source must be one of"):
        read_hte_feed("does-not-matter.ulg", az_source="vehicle_acceleration")


# --- the hardest stretches: the longest hover and the fastest thrust change ------------------

def _feeds_with_windows():
    from companion.replay.hte_windows import fastest_thrust_change, longest_hover

    out = []
    for param in _flight_logs():
        path = param.values[0]
        if path is None:
            return [param]
        feed = read_hte_feed(path)
        out.append((path, feed, longest_hover(feed), fastest_thrust_change(feed)))
    return out


@pytest.fixture(scope="module")
def windows():
    if not FLIGHTS.is_dir() or not sorted(FLIGHTS.glob("*.ulg")):
        pytest.skip(f"no .ulg in {FLIGHTS}")
    return _feeds_with_windows()


def _window_cmp(feed, window):
    return compare_with_px4(feed, run_hte_feed(feed), (window.t_start_s, window.t_end_s))


def test_longest_hover_of_the_shared_logs_matches_px4(windows):
    # GIVEN: the longest hover over all shared flight logs (where an estimate that accumulates an
    # error drifts away from PX4's flat one)
    hovers = [(w.duration_s, path, feed, w) for path, feed, w, _ in windows if w is not None]
    assert hovers, "no log hovers while PX4's estimate is valid"
    duration, path, feed, w = max(hovers, key=lambda h: h[0])
    assert duration >= 30.0, f"the longest hover is {duration:.1f} s ({path.name}): too short to show a drift"
    # WHEN: the port runs over the log and is compared inside that hover
    cmp = _window_cmp(feed, w)
    # THEN: the thresholds hold, at the start of the hover and at its end alike
    assert cmp["samples"] >= 5.0 * duration, cmp  # PX4's estimate is logged at ~10 Hz
    assert cmp["median_abs_diff"] <= MEDIAN_MAX and cmp["p95_abs_diff"] <= P95_MAX, (path.name, cmp)
    third = duration / 3.0
    for start in (w.t_start_s, w.t_end_s - third):
        part = compare_with_px4(feed, run_hte_feed(feed), (start, start + third))
        assert part["median_abs_diff"] <= MEDIAN_MAX, (path.name, start, part)


def test_fastest_thrust_change_of_the_shared_logs_matches_px4(windows):
    # GIVEN: the fastest vertical thrust change over all shared flight logs (where a thrust or an
    # acceleration out of step with what PX4 fused shows as a lag)
    path, feed, _, w = max(windows, key=lambda x: x[3].thrust_rate_1_s)
    assert w.thrust_rate_1_s >= 0.5, (path.name, w)
    # WHEN: the port runs over the log and is compared around that change
    cmp = _window_cmp(feed, w)
    # THEN: the thresholds hold there too
    assert cmp["samples"] >= 10, cmp
    assert cmp["median_abs_diff"] <= MEDIAN_MAX and cmp["p95_abs_diff"] <= P95_MAX, (path.name, cmp)


def test_every_log_matches_px4_in_its_hover_and_its_fastest_change(windows):
    # GIVEN: each shared log's longest hover (if it hovers) and fastest thrust change
    for path, feed, hover, change in windows:
        for w in (hover, change):
            if w is None:
                continue
            # WHEN: compared inside the window THEN the thresholds hold
            cmp = _window_cmp(feed, w)
            assert cmp["samples"] >= 10, (path.name, w.kind, cmp)
            assert cmp["median_abs_diff"] <= MEDIAN_MAX and cmp["p95_abs_diff"] <= P95_MAX, (path.name, w.kind, cmp)


def test_v117_hitl_log_is_replayed_at_the_ekf_rate():
    hitl = FLIGHTS / "px4-v1.17-hitl-cubeorange-hover.ulg"
    _need(hitl)
    # GIVEN: the v1.17 HITL log (250 Hz IMU, EKF2_PREDICT_US 10 ms: PX4's down-sampler alternates
    # 2- and 3-sample steps; local position logged at 10 Hz, no estimator_sensor_bias)
    feed = read_hte_feed(hitl)
    # THEN: az is rebuilt from the IMU at ~100 Hz, not taken from the 10 Hz log, as v1.17's EKF2
    # forms it (the mean over each EKF step's IMU samples, not the newest sample as up to v1.15)
    assert feed.az_source == "imu", feed.az_source_note
    assert "mean over the EKF step" in feed.az_source_note, feed.az_source_note
    assert 95.0 <= feed.mean_run_rate_hz <= 105.0, feed.mean_run_rate_hz
    # AND the thrust is the merged setpoint streams
    assert "vehicle_rates_setpoint" in feed.thrust_source


def test_the_replay_runs_pxs_steps_its_variance_matches():
    hitl = FLIGHTS / "px4-v1.17-hitl-cubeorange-hover.ulg"
    _need(hitl)
    _need(V1_15)
    # GIVEN: logs whose IMU stream is complete enough to rebuild every EKF step (v1.15.1, v1.17 HITL)
    for path in (V1_15, hitl):
        feed = read_hte_feed(path)
        # WHEN: replayed THEN the estimate's variance is PX4's logged one (same steps, same dt)
        ratio = compare_with_px4(feed, run_hte_feed(feed))["var_ratio_median"]
        assert ratio == pytest.approx(1.0, abs=0.05), (path.name, ratio)
    # AND on the 10 Hz logged samples alone (what the HITL log got before its steps were modelled)
    # the variance is ~10 times PX4's: the check can tell
    logged = read_hte_feed(hitl, az_source="logged")
    assert compare_with_px4(logged, run_hte_feed(logged))["var_ratio_median"] > 5.0


def test_the_thrust_fused_is_the_one_pxs_innovation_implies_during_a_fast_change():
    _need(SITL)
    from companion.replay.hte_feed import implied_thrust

    # GIVEN: the v1.17 SITL take-off (thrust falling ~0.5 / s; local position at the EKF rate, so
    # az is PX4's own and the innovation pins down the thrust PX4 fused)
    def p95_error(feed):
        rows, px4 = implied_thrust(feed)
        assert rows.size >= 20
        return float(np.percentile(np.abs(feed.thrust_up_norm[rows] - px4), 95))

    # WHEN: the thrust is read from the merged setpoint topics, and from vehicle_thrust_setpoint alone
    merged, alone = p95_error(read_hte_feed(SITL)), p95_error(read_hte_feed(SITL, thrust_merged=False))
    # THEN: merged, it is PX4's within 0.002 (an input error that size alone would spend the
    # estimate's median budget); the 50 Hz topic alone lags the change by more than that
    assert merged <= MEDIAN_MAX, merged
    assert alone > MEDIAN_MAX, alone
