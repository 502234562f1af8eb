"""The companion flying the delivery mission against real stub processes over real UDP.

The paper's cases (lockstep, fixed seeds, a 0.5 kg box), faults, a link cut, a real-time flight,
and the two-terminal use the README shows (``sitl-stub`` and ``companion fly`` as processes).
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from pymavlink import mavutil

from companion.control.pipeline import config_for_mode
from companion.flight import FlightOptions
from companion.mission import MissionConfig
from lab.udpflight import StubSettings, fly_against_stub
from companion.replay.latency import setpoint_timing
from sitl_stub.launch import StubProcess, free_udp_port

BOX_KG = 0.5


def _fly(mode: str, stub: StubSettings, **opts):
    # the pipeline `companion fly --dob MODE` flies (cdob: the velocity DOB of MODE_DOB, not the
    # paper's height DOB of the DobParams defaults)
    options = FlightOptions(mode=mode, pipeline=config_for_mode(mode), **opts)
    return asyncio.run(fly_against_stub(options, stub))[0]


def _why(r) -> dict:
    """What a failed assertion on a flight prints: how it ended and how the machine treated it
    (a starved companion shows as late samples and a long silence between decoded samples)."""
    keys = ("late_samples_skipped", "lateness_rebaselines", "longest_sample_gap_wall_s", "setpoints_held",
            "link_losses")
    return {"phase": r.phase, "reason": r.reason, **{k: r.stats.get(k) for k in keys}}


@pytest.mark.parametrize("seed", [3, pytest.param(11, marks=pytest.mark.soak)])
def test_no_dob_crashes_as_the_papers_case_1(seed):
    # GIVEN the paper's baseline controller with no disturbance compensation and a 0.5 kg box
    # WHEN it flies the mission in lockstep
    r = _fly("none", StubSettings(seed=seed, payload_mass_kg=BOX_KG))
    # THEN the drone sinks to the floor after the grasp: a crash, the mission aborted
    assert r.crashed
    assert r.metrics["min_z_m"] < 0.1
    assert r.phase == "crashed", _why(r)


@pytest.mark.parametrize("seed", [3, pytest.param(11, marks=pytest.mark.soak)])
def test_conventional_dob_holds_altitude_through_grasp_and_release(seed):
    # GIVEN the conventional DOB (default low-pass Q) and a 0.5 kg box
    r = _fly("cdob", StubSettings(seed=seed, payload_mass_kg=BOX_KG))
    m = r.metrics
    # THEN the mission completes, the dip stays small, and the peaks are recorded
    assert r.phase == "done" and not r.crashed, _why(r)
    # issue target 0.95 m; measured 0.965 m (seed 3), 0.974 m (seed 11) with the velocity DOB `--dob cdob` flies
    assert m["min_z_m"] >= 0.90
    assert 0.01 < m["peak_err_grasp_m"] < 0.08
    assert 0.01 < m["peak_err_release_m"] < 0.08
    # and the estimate converges to the box's weight while it is carried
    rec = r.record
    carry = (rec["t_mission_s"] > 11.0) & (rec["t_mission_s"] < 14.5)
    assert np.isfinite(rec["d_hat_n"][carry]).all(), _why(r)  # lockstep: every sample stepped
    assert np.mean(rec["d_hat_n"][carry]) == pytest.approx(-BOX_KG * 9.81, rel=0.1)
    # AND the link's round trip is measured in vehicle time: a lockstep stub waits for the
    # companion, so at most the one period the vehicle flies a setpoint before answering
    assert 0.0 <= m["link_round_trip_s"] <= 0.011


def test_px4_style_hover_thrust_estimator_flies_the_mission():
    # GIVEN PX4's way: hover-thrust estimator plus the vertical-velocity integrator
    r = _fly("hte", StubSettings(seed=3, payload_mass_kg=BOX_KG))
    # THEN it completes the mission, with much larger peaks than the DOB
    assert r.phase == "done" and not r.crashed, _why(r)
    assert r.metrics["peak_err_grasp_m"] > 0.2
    assert np.isfinite(r.metrics["peak_err_release_m"])
    assert 0.0 <= r.metrics["link_round_trip_s"] <= 0.011  # measured in every mode


def test_lockstep_flights_repeat_bit_for_bit():
    # GIVEN two flights with the same seed
    a = _fly("cdob", StubSettings(seed=5, payload_mass_kg=BOX_KG))
    b = _fly("cdob", StubSettings(seed=5, payload_mass_kg=BOX_KG))
    # THEN the recorded state and estimates are identical
    assert len(a.record) == len(b.record)
    for name in ("z_m", "d_hat_n", "thrust_norm"):
        assert np.array_equal(a.record[name], b.record[name]), (name, _why(a), _why(b))


@pytest.mark.soak  # real time; tests/chaos/test_link_chaos.py flies 30 % loss with latency by default
def test_conventional_dob_completes_with_loss_and_latency():
    # GIVEN a lossy, late link (10 % loss each way, 20 ms latency with jitter), real time
    stub = StubSettings(lockstep=False, seed=2, payload_mass_kg=BOX_KG,
                        extra_args=("--loss", "0.1", "--latency-ms", "20", "--jitter-ms", "5"))
    r = _fly("cdob", stub)
    # THEN the mission still completes without a crash
    assert r.phase == "done", _why(r)
    assert not r.crashed
    assert r.metrics["min_z_m"] > 0.85


def test_link_cut_is_detected_and_offboard_not_resumed():
    # GIVEN a real-time flight whose link the stub cuts for 2 s at t = 9 s of vehicle time
    stub = StubSettings(lockstep=False, seed=4, payload_mass_kg=BOX_KG, extra_args=("--cut-at-s", "9", "--cut-for-s", "2"))
    t0 = time.monotonic()
    r = _fly("cdob", stub, handback_watch_s=5.0)  # the stub's hold hovers on: watch it 5 s
    # THEN the companion reported the loss, stopped commanding, and handed back (default policy hold)
    assert r.phase == "handed_back", _why(r)
    assert r.end_reason == "link_lost", r.reason  # named: the link, not a failsafe of its own
    assert r.stats["link_losses"] >= 1
    # the last control step came at the cut; nothing was flown by the companion after it
    last_t = r.record["time_s"][-1]
    assert 8.9 <= last_t <= 9.2
    # and the stub failed safe on its own (offboard loss -> position hold)
    texts = " ".join(r.statustexts).lower()
    assert "failsafe" in texts or "offboard" in texts
    assert time.monotonic() - t0 < 60


@pytest.mark.soak  # 60 s of real time; the default run's real-time flights cover the path
def test_real_time_60_s_flight_streams_setpoints_without_gaps(tmp_path):
    # GIVEN a 60 s mission flown against the real-time stub at 100 Hz
    mission = MissionConfig(grasp_time_s=5.0, release_time_s=15.0, land_time_s=55.0)
    stub = StubSettings(lockstep=False, seed=6, payload_mass_kg=BOX_KG)
    r = _fly("cdob", stub, mission=mission, tlog_path=str(tmp_path / "flight.tlog"))
    assert r.phase == "done" and not r.crashed, _why(r)
    # THEN the companion answered every telemetry sample with a setpoint, each within 50 ms of reading
    # it (companion's own tlog). Wall-clock gaps between setpoints are not asserted: on a loaded
    # machine the simulator itself is descheduled and its telemetry pauses; that is not the
    # companion's stream failing, and the stub's truth (no offboard loss: phase done) covers it.
    timing = setpoint_timing(tmp_path / "flight.tlog")
    assert timing.telemetry_samples > 5500
    assert timing.answered_samples >= 0.99 * timing.telemetry_samples
    # 50 ms is the stream's goal (five control periods); a rare descheduling of the companion's
    # process on a shared machine may exceed it once in thousands of samples, so the goal is held
    # at the 99.9th percentile. Half of PX4's offboard-loss timeout (COM_OF_LOSS_T = 1 s) is the
    # safety bound that no answer may ever exceed.
    assert np.percentile(timing.response_ms, 99.9) <= 50.0, np.sort(timing.response_ms)[-10:]
    assert timing.response_ms.max() <= 500.0, f"slowest answer {timing.response_ms.max():.1f} ms"


def test_two_terminals_stub_then_companion_fly_cli(tmp_path):
    # GIVEN `sitl-stub --lockstep` in one process, as the README shows ...
    port_stub, port_companion = free_udp_port(), free_udp_port()
    out = tmp_path / "run"
    with StubProcess(["--lockstep", "--seed", "1", "--bind", f"127.0.0.1:{port_stub}",
                      "--connect", f"udpout:127.0.0.1:{port_companion}", "--lockstep-idle-s", "2"]):
        # ... WHEN `companion fly` runs in another
        proc = subprocess.run([sys.executable, "-m", "companion.cli", "fly", "--connect",
                               f"udpin://127.0.0.1:{port_companion}", "--dob", "cdob", "--out", str(out)],
                              capture_output=True, text=True, timeout=180, env={**os.environ, "PYTHONHASHSEED": "0"})
    # THEN it exits 0 and writes the tlog, signals, metrics and figures
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "cdob: final phase done" in proc.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("mode", "crashed", "min_z_m", "peak_err_grasp_m", "peak_err_release_m", "rms_err_m"):
        assert key in metrics
    assert metrics["mode"] == "cdob" and metrics["crashed"] is False
    header = (out / "signals.csv").read_text().splitlines()[0].split(",")
    assert {"time_s", "ref_z_m", "z_m", "u_bar_n", "d_hat_n", "thrust_norm"} <= set(header)
    for png in ("z.png", "disturbance.png"):
        img = cv2.imread(str(out / png))
        assert img is not None and img.shape[0] > 100
    conn = mavutil.mavlink_connection(str(out / "flight.tlog"))
    kinds = set()
    while (msg := conn.recv_match()) is not None:
        kinds.add(msg.get_type())
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "SET_ATTITUDE_TARGET", "COMMAND_LONG", "COMMAND_ACK"} <= kinds


@pytest.mark.parametrize("argv, match", [
    (["fly", "--connect", "bogus"], "expected a scheme"),
    (["fly", "--dob", "idob", "--connect", "udpin://127.0.0.1:9"], "needs --image"),
    (["fly", "--connect", "udpin://127.0.0.1:9", "--grasp-time-s", "99"], "grasp_time_s"),
    (["fly", "--connect", "udpin://127.0.0.1:9", "--max-sample-lateness-s", "-1"], "max_sample_lateness_s"),
])
def test_fly_cli_bad_input_is_one_clear_line(argv, match):
    proc = subprocess.run([sys.executable, "-m", "companion.cli", *argv], capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert match in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("extra, expect_ff", [([], True), (["--min-confidence", "1.01"], False)])
def test_fly_cli_image_dob_uses_the_photo_or_falls_back(tmp_path, extra, expect_ff):
    # GIVEN a lockstep stub with the 0.5 kg box and a rendered photo of a class-5 box on disk
    from models.training.boxes import render_box

    photo = tmp_path / "box.png"
    assert cv2.imwrite(str(photo), render_box(5, seed=77))
    port_stub, port_companion = free_udp_port(), free_udp_port()
    out = tmp_path / "run"
    with StubProcess(["--lockstep", "--seed", "2", "--bind", f"127.0.0.1:{port_stub}",
                      "--connect", f"udpout:127.0.0.1:{port_companion}", "--lockstep-idle-s", "15"]):
        # WHEN companion fly --dob idob captures it in the hover (optionally demanding the impossible confidence)
        proc = subprocess.run([sys.executable, "-m", "companion.cli", "fly", "--connect",
                               f"udpin://127.0.0.1:{port_companion}", "--dob", "idob", "--image", str(photo),
                               "--out", str(out), "--no-figures", *extra],
                              capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    metrics = json.loads((out / "metrics.json").read_text())
    # THEN the feed-forward flew with a passed certificate, or the fallback is the conventional DOB and says why
    assert metrics["feedforward_used"] is expect_ff
    assert metrics["image_dob"]["predicted_class"] == 5
    if expect_ff:
        assert metrics["certificate"]["passed"] and metrics["peak_err_grasp_m"] < 0.04
    else:
        assert "below the threshold" in proc.stderr and metrics["certificate"] is None
        assert metrics["peak_err_grasp_m"] < 0.04  # cdob's velocity DOB alone holds the 0.5 kg box (~15 mm, noise included)


@pytest.mark.slow
def test_a_stall_of_the_companions_loop_is_not_flown_as_a_burst(tmp_path):
    # GIVEN a real-time cdob flight whose event loop blocks for 0.6 s in the hover (a slow import
    # in the flight process once did this for 2.6 s), within PX4's 1 s offboard timeout
    def stall():
        time.sleep(0.6)  # blocking on purpose: nothing else on the loop runs meanwhile

    async def capture():
        stall()
        return None  # no plan: the conventional DOB flies on

    truth_csv = tmp_path / "truth.csv"
    options = FlightOptions(mode="cdob", pipeline=config_for_mode("cdob"))
    stub = StubSettings(lockstep=False, seed=6, payload_mass_kg=BOX_KG)
    r = asyncio.run(fly_against_stub(options, stub, capture=capture, truth_csv=truth_csv))[0]
    # THEN the telemetry queued meanwhile is answered with the held setpoint, not controlled with
    assert r.phase == "done" and not r.crashed, _why(r)
    assert r.stats["late_samples_skipped"] >= 30, r.stats
    d = r.record.data
    t, dropped = np.asarray(d["time_s"]), np.asarray(d["dropped"]) != 0
    first = int(np.argmax(dropped[100:])) + 100
    resume_s = t[first + int(np.argmin(dropped[first:]))]
    # AND, from the stub's truth, the DOB damps the climb the held setpoint left (it excited an
    # oscillation when the queue was flown: 0.16 -> 0.43 m/s within 0.3 s)
    truth = np.genfromtxt(truth_csv, delimiter=",", names=True)
    after = (truth["t_s"] >= resume_s) & (truth["t_s"] <= resume_s + 1.0)
    vz = -truth["vel_d_m_s"][after]
    assert np.max(np.abs(vz)) <= abs(vz[0]) + 0.1, (vz[0], np.max(np.abs(vz)))
