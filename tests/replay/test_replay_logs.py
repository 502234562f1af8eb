"""Replay of real PX4 logs, logs of other autopilots, and damaged or unknown files."""

from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np
import pytest
from replay_logbuild import ARDUPILOT, Hover, write_hover_tlog
from replay_ulogbuild import write_payload_hover_ulog

from companion.cli import main as companion_main
from companion.replay.logdata import make_series
from companion.replay.run import ReplayOptions, replay_log
from companion.replay.segments import SegmentParams, airborne_segments
from companion.replay.sources import open_log

LOGS = Path(__file__).resolve().parents[2].parent / "shared" / "logs"
PX4_LOGS = sorted(LOGS.glob("*.ulg"))


def _run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    rc = companion_main(["replay", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.mark.skipif(not PX4_LOGS, reason="shared PX4 logs not present")
@pytest.mark.parametrize("log_path", PX4_LOGS, ids=lambda p: p.name)
def test_real_px4_logs_parse_and_say_there_is_no_flight(tmp_path, capsys, log_path):
    # GIVEN a real PX4 flight-controller log recorded on the ground
    # WHEN it is replayed from the command line
    rc, out, err = _run_cli(capsys, str(log_path), "--out", str(tmp_path))
    # THEN it exits 0 and says it found no airborne segment, with what it did find
    assert rc == 0, err
    assert "airborne segments: 0" in out
    assert "no airborne segment" in out
    assert "vehicle_local_position" in out  # the inventory of topics
    report = json.loads((tmp_path / "replay.json").read_text())
    assert report["segments"] == []
    assert report["log"]["format"] == "ulog" and report["log"]["autopilot"] == "PX4"
    assert report["log"]["message_counts"]["vehicle_local_position"] > 100
    assert report["cannot_estimate"]
    assert (tmp_path / "hover_thrust.png").stat().st_size > 1000


@pytest.mark.skipif(not PX4_LOGS, reason="shared PX4 logs not present")
def test_land_detector_flicker_during_ground_run_up_is_not_a_flight():
    # GIVEN the CubeOrange log: armed on the ground, the land detector says "not landed" for ~1 s
    path = LOGS / "px4-cubeorange-vtol-ground.ulg"
    # WHEN replayed with the default minimum flight length, and with that minimum lowered
    strict = replay_log(path)
    loose = replay_log(path, ReplayOptions(segments=SegmentParams(min_duration_s=0.5)))
    # THEN the flicker is reported as rejected, and only a lowered minimum would accept it
    assert strict.segments == [] and len(strict.rejected) == 1
    assert "only 1.1" in strict.rejected[0].reason
    assert len(loose.segments) == 1
    assert loose.segments[0].duration_s == pytest.approx(1.15, abs=0.01)


def test_ardupilot_tlog_is_read_and_reports_what_it_could_estimate(tmp_path, capsys):
    # GIVEN an ArduPilot tlog: ArduPilot heartbeats, its own messages (AHRS, VFR_HUD), no land
    # detector and no companion setpoints, only the autopilot's ATTITUDE_TARGET
    log_path = write_hover_tlog(tmp_path / "arducopter.tlog",
                                Hover(autopilot=ARDUPILOT, with_companion=False, with_landed_state=False,
                                      hover_param=("MOT_THST_HOVER", 0.42)))
    # WHEN it is replayed
    rc, out, err = _run_cli(capsys, str(log_path), "--out", str(tmp_path / "out"))
    # THEN the autopilot is named, unneeded messages are only counted, and the estimate comes from
    # the thrust the autopilot published, over the armed span (said so)
    assert rc == 0, err
    assert "autopilot ArduPilot" in out
    assert "armed spans are treated as airborne" in out
    report = json.loads((tmp_path / "out" / "replay.json").read_text())
    assert report["log"]["message_counts"]["AHRS"] > 0 and report["log"]["message_counts"]["VFR_HUD"] > 0
    assert report["log"]["thrust_source"].startswith("ATTITUDE_TARGET")
    assert len(report["segments"]) == 1
    assert report["hover_thrust_estimate"]["estimator"] == "cdob"
    # AND the autopilot's own hover-thrust parameter (from the parameter download) seeds the model
    assert report["model"]["hover_thrust_param_norm"] == pytest.approx(0.42, abs=1e-6)
    assert np.median(report["estimators"]["hte"]["hover_thrust_norm"]) == pytest.approx(0.5, abs=0.01)
    assert np.median(report["hover_thrust_estimate"]["value"]) == pytest.approx(0.5, abs=0.01)


def test_px4_tlog_with_companion_setpoints_has_control_steps_and_gripper_events(tmp_path):
    # GIVEN a PX4 tlog with the companion's setpoints and a (retried) DO_GRIPPER grab
    log_path = write_hover_tlog(tmp_path / "px4.tlog", Hover())
    # WHEN it is read
    log, signals = open_log(log_path)
    # THEN setpoints pair with telemetry, the retry counts once, segments follow the land detector
    assert signals is None and log.format == "tlog" and log.autopilot == "PX4"
    assert len(log.steps) == log.message_counts["SET_ATTITUDE_TARGET"]
    assert log.events == [(5.0, "grab")]
    result = replay_log(log_path)
    assert [(round(s.t_start_s, 2), round(s.t_end_s, 2)) for s in result.segments] == [(1.99, 10.99)]


def _bad(tmp_path: Path, kind: str) -> Path:
    rng = random.Random(7)
    good = write_hover_tlog(tmp_path / "good.tlog", Hover(duration_s=6.0, land_s=5.0)).read_bytes()
    ulog = (LOGS / "px4-sitl-ground-groundtruth.ulg").read_bytes() if PX4_LOGS else b""
    path = tmp_path / f"{kind}.bin"
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_text("time,z\n0,1\n1,2\n" * 50)
    elif kind == "random":
        path.write_bytes(bytes(rng.randrange(256) for _ in range(5000)))
    elif kind == "tlog_truncated":
        path.write_bytes(good[: len(good) // 2 + 5])
    elif kind == "tlog_corrupted":
        data = bytearray(good)
        for i in range(100, len(data), 733):
            data[i] ^= 0xA5
        path.write_bytes(bytes(data))
    elif kind == "tlog_garbage_head":
        path.write_bytes(bytes(rng.randrange(256) for _ in range(300)) + good)
    elif kind == "ulog_truncated":
        path.write_bytes(ulog[: len(ulog) // 3])
    elif kind == "ulog_corrupted":
        data = bytearray(ulog)
        for i in range(2000, len(data), 997):
            data[i] ^= 0x5A
        path.write_bytes(bytes(data))
    elif kind == "ulog_header_only":
        path.write_bytes(ulog[:10])
    elif kind == "ulog_header_then_zeros":  # the full 16-byte header, then nothing pyulog can read
        path.write_bytes(ulog[:16] + b"\0" * 20000)
    elif kind == "ulog_header_then_nothing":
        path.write_bytes(ulog[:16])
    elif kind == "folder_without_tlog":
        path = tmp_path / "not_a_flight"
        path.mkdir()
        (path / "signals.csv").write_text("time_s\n")
    elif kind == "missing":
        path = tmp_path / "nope.tlog"
    return path


@pytest.mark.parametrize("kind, rc_expected, text", [
    ("empty", 1, "the file is empty"),
    ("text", 1, "unknown log format"),
    ("random", 1, "unknown log format"),
    ("ulog_header_only", 1, "not a readable ULog"),
    ("ulog_header_then_zeros", 1, "a ULog header but no data messages after it; the rest is damaged"),
    ("ulog_header_then_nothing", 1, "a ULog header but no data messages after it (not a readable flight log)"),
    ("folder_without_tlog", 1, "holding flight.tlog"),
    ("missing", 1, "no such file"),
    ("tlog_truncated", 0, "truncated record"),
    ("tlog_corrupted", 0, "damaged record"),
    ("tlog_garbage_head", 0, "damaged data at the start"),
    ("ulog_truncated", 0, "cut short"),
    ("ulog_corrupted", 0, "damage"),
])
def test_bad_input_gives_a_clear_error_or_a_partial_result_with_a_warning(tmp_path, capsys, kind, rc_expected, text):
    if kind.startswith("ulog") and not PX4_LOGS:
        pytest.skip("shared PX4 logs not present")
    # GIVEN an empty, unknown, truncated or corrupted log
    path = _bad(tmp_path, kind)
    # WHEN it is replayed from the command line
    rc, out, err = _run_cli(capsys, str(path), "--out", str(tmp_path / "out"))
    # THEN: a one-line error and exit 1, or a partial result with a warning; never a traceback
    assert rc == rc_expected
    assert "Traceback" not in out + err
    if rc_expected:
        assert err.startswith("error: ") and err.count("\n") == 1 and text in err
    else:
        assert text in out and "warning:" in out
        assert (tmp_path / "out" / "replay.json").is_file()


def test_damaged_tlog_keeps_the_data_around_the_damage(tmp_path):
    # GIVEN a tlog with a few flipped bytes
    path = _bad(tmp_path, "tlog_corrupted")
    good = open_log(tmp_path / "good.tlog")[0]
    # WHEN it is read
    log = open_log(path)[0]
    # THEN most of the telemetry survives and what was lost is counted
    assert 0.8 * len(good.z_ned_m) < len(log.z_ned_m) < len(good.z_ned_m)
    assert any("damaged" in w for w in log.warnings)


@pytest.mark.parametrize("argv, text", [
    (["--estimators", "kalman"], "unknown estimator"),
    (["--mass-kg", "-1"], "positive"),
    (["--hover-thrust", "1.5"], "hover_thrust_norm"),
    (["--smooth-hz", "50"], "smooth_hz"),
])
def test_bad_options_are_refused_with_exit_2(tmp_path, capsys, argv, text):
    # GIVEN a readable log and a bad option
    log_path = write_hover_tlog(tmp_path / "px4.tlog", Hover(duration_s=4.0, land_s=3.5))
    # WHEN replayed (argparse exits on a malformed value; the options check returns)
    try:
        rc = companion_main(["replay", str(log_path), "--out", str(tmp_path / "o"), *argv])
    except SystemExit as exc:
        rc = exc.code
    # THEN exit 2 with the reason, and nothing written
    assert rc == 2
    assert text in capsys.readouterr().err
    assert not (tmp_path / "o" / "replay.json").exists()


@pytest.mark.parametrize("armed, in_air, expected", [
    # armed 1..10 s, in the air 2..9 s: one segment
    (([0, 1, 10], [0, 1, 0]), ([0, 2, 9], [0, 1, 0]), [(2.0, 9.0)]),
    # two hops, the second too short
    (([0, 1], [0, 1]), ([0, 2, 5, 6, 7.5], [0, 1, 0, 1, 0]), [(2.0, 5.0)]),
    # in the air while disarmed (a land-detector glitch) is not a flight
    (([0], [0]), ([0, 2, 9], [0, 1, 0]), []),
    # still flying at the end of the log: the segment ends with the log
    (([0, 1], [0, 1]), ([0, 3], [0, 1]), [(3.0, 12.0)]),
])
def test_airborne_segments(armed, in_air, expected):
    # GIVEN armed and land-detector changes WHEN segments are found THEN spans >= 2 s armed and in air
    segs, rejected, _ = airborne_segments(make_series(*armed), make_series(*in_air), 12.0)
    assert [(s.t_start_s, s.t_end_s) for s in segs] == expected
    assert all(r.reason for r in rejected)


@pytest.mark.parametrize("thrust_topic", ["vehicle_thrust_setpoint", "actuator_controls_0"])
def test_px4_ulog_flight_is_replayed_and_compared_with_px4s_own_estimate(tmp_path, thrust_topic):
    # GIVEN a PX4 ULog (new or old thrust topic) of a hover whose hover thrust steps 0.45 -> 0.6 at
    # 10 s, with PX4's own hover_thrust_estimate following slowly (time constant 5 s)
    path = write_payload_hover_ulog(tmp_path / "flight.ulg", thrust_topic=thrust_topic)
    # WHEN it is replayed
    result = replay_log(path)
    # THEN one segment on the ULog clock, the thrust topic named, MPC_THR_HOVER used
    assert [(s.t_start_s, s.t_end_s) for s in result.segments] == [(2.0, 23.0)]
    assert result.log.thrust_source.startswith(thrust_topic)
    assert result.hover_thrust_norm_param == pytest.approx(0.45, abs=1e-6)
    # AND the DOB's hover thrust settles on the new value within 2 s of the (instant) step, while
    # the comparison with PX4's estimate is reported (PX4's lags, so the differences are large early on)
    t, value = result.joined("cdob").t_s, result.primary("cdob")
    settled = (t >= 12.0) & (t <= 22.0)
    assert np.max(np.abs(value[settled] - 0.6)) <= 0.006
    before = (t >= 3.0) & (t <= 8.0)  # the zero-phase smoothing sees the step ~1 s ahead
    assert np.max(np.abs(value[before] - 0.45)) <= 0.0045
    cmp = result.px4_comparison["cdob"]
    assert cmp["samples"] > 150
    assert 0.0 < cmp["median_abs_diff"] < cmp["max_abs_diff"] < 0.2
    assert result.px4_comparison["hte"]["samples"] == cmp["samples"]


def test_tlog_without_position_says_what_is_missing(tmp_path, capsys):
    # GIVEN a tlog of a flight whose LOCAL_POSITION_NED messages were not recorded
    full = write_hover_tlog(tmp_path / "full.tlog", Hover(duration_s=5.0, land_s=4.5))
    log = open_log(full)[0]
    assert len(log.z_ned_m) > 0
    from companion.replay.tlog import frame_records

    data = full.read_bytes()
    kept = b"".join(data[pos:end] for pos, end, msgid, _, _ in frame_records(data, []) if msgid != 32)
    path = tmp_path / "no_position.tlog"
    path.write_bytes(kept)
    # WHEN it is replayed
    rc, out, err = _run_cli(capsys, str(path), "--out", str(tmp_path / "out"))
    # THEN it finds the flight but states that no height was logged, and exits 0
    assert rc == 0, err
    assert "airborne segments: 1" in out
    assert "cannot estimate: no local-position height" in out
    assert json.loads((tmp_path / "out" / "replay.json").read_text())["hover_thrust_estimate"]["value"] == []


def test_nan_samples_in_a_ulog_are_dropped_not_fatal(tmp_path):
    # GIVEN a PX4 ULog whose height and thrust carry NaN samples (an estimator reset, a logger gap)
    from replay_ulogbuild import UlogWriter

    w = UlogWriter(tmp_path / "nan.ulg")
    for k in range(1500):
        t = 0.01 * k
        if k % 50 == 0:
            w.add(t, "vehicle_status", 2, 14)
            w.add(t, "vehicle_land_detected", 0 if t >= 1.0 else 1, 0)
        bad = k % 97 == 0
        w.add(t, "vehicle_local_position", float("nan") if bad else -1.0, 0.0, 0.0, 1)
        w.add(t + 0.001, "vehicle_thrust_setpoint", 0.0, 0.0, float("nan") if k % 89 == 0 else -0.5)
    path = w.write()
    # WHEN it is replayed THEN the NaN samples are skipped and the estimate is the hover thrust
    result = replay_log(path)
    assert len(result.segments) == 1
    assert np.all(np.isfinite(result.primary("cdob")))
    assert np.median(result.primary("cdob")) == pytest.approx(0.5, abs=0.005)


@pytest.mark.parametrize("seed", range(12))
def test_randomly_damaged_tlogs_never_raise_anything_but_a_replay_error(tmp_path, seed):
    from companion.replay.logdata import ReplayError

    # GIVEN a tlog with random bytes overwritten, inserted or cut (seeded)
    rng = random.Random(seed)
    data = bytearray(write_hover_tlog(tmp_path / "good.tlog", Hover(duration_s=4.0, land_s=3.5)).read_bytes())
    for _ in range(rng.randrange(1, 40)):
        i = rng.randrange(len(data))
        action = rng.choice(("flip", "insert", "delete"))
        if action == "flip":
            data[i] ^= 1 << rng.randrange(8)
        elif action == "insert":
            data[i:i] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 30)))
        else:
            del data[i:i + rng.randrange(1, 30)]
    path = tmp_path / "damaged.tlog"
    path.write_bytes(bytes(data[: rng.randrange(len(data) // 2, len(data) + 1)]))
    # WHEN it is replayed THEN a result (with warnings) or a ReplayError, nothing else
    try:
        result = replay_log(path)
    except ReplayError as exc:
        assert str(exc)
        return
    # (damage inside a message replay does not decode cannot be seen, so no warning is promised)
    for name in result.traces:
        assert np.all(np.isfinite(result.primary(name)))


@pytest.mark.parametrize("seed", range(8))
def test_randomly_damaged_ulogs_never_raise_anything_but_a_replay_error(tmp_path, seed):
    from companion.replay.logdata import ReplayError

    # GIVEN a PX4 ULog flight with random bytes overwritten (seeded), possibly cut short
    rng = random.Random(100 + seed)
    data = bytearray(write_payload_hover_ulog(tmp_path / "good.ulg").read_bytes())
    for _ in range(rng.randrange(1, 25)):
        data[rng.randrange(len(data))] = rng.randrange(256)
    path = tmp_path / "damaged.ulg"
    path.write_bytes(bytes(data[: rng.randrange(len(data) // 3, len(data) + 1)]))
    # WHEN it is replayed THEN a result or a ReplayError, nothing else
    try:
        result = replay_log(path)
    except ReplayError as exc:
        assert str(exc)
        return
    for name in result.traces:
        assert np.all(np.isfinite(result.primary(name)))
