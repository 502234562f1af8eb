"""Replay of real flights against the stub process: the live d_hat reproduced, the box seen."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from replay_flight import fly_recorded

from companion.replay.run import replay_log
from sitl_stub.launch import StubProcess, free_udp_port
from sitl_stub.params import StubParams

BOX_KG = 0.5
SEED = 5


def _fly_and_replay(base, mode: str):
    """One `companion fly --dob MODE` delivery against the lockstep stub, then `companion replay` of it."""
    bind, peer = free_udp_port(), free_udp_port()
    stub_args = ["--lockstep", "--bind", f"127.0.0.1:{bind}", "--connect", f"udpout:127.0.0.1:{peer}",
                 "--seed", str(SEED), "--payload-mass-kg", str(BOX_KG)]
    with StubProcess(stub_args):
        fly = subprocess.run([sys.executable, "-m", "companion.cli", "fly", "--connect", f"udpin://127.0.0.1:{peer}",
                              "--dob", mode, "--out", str(base / "fly"), "--no-figures", "--timeout-s", "120"],
                             capture_output=True, text=True, timeout=180)
    assert fly.returncode == 0, fly.stderr
    rep = subprocess.run([sys.executable, "-m", "companion.cli", "replay", str(base / "fly"), "--out", str(base / "replay")],
                         capture_output=True, text=True, timeout=120)
    assert rep.returncode == 0, rep.stderr
    return base, json.loads((base / "replay" / "replay.json").read_text()), rep.stdout


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """A `companion fly --dob cdob` delivery and its replay."""
    return _fly_and_replay(tmp_path_factory.mktemp("flight_cdob"), "cdob")


def test_replay_reproduces_the_live_d_hat_of_companion_fly(flown):
    # GIVEN a flight recorded by `companion fly --dob cdob` (flight.tlog + signals.csv)
    _, report, stdout = flown
    live = report["live_comparison"]
    # WHEN it is replayed THEN every live control step is replayed and d_hat matches to 1e-9 N
    assert live is not None and live["estimator"] == "cdob"
    assert live["replayed_steps"] == live["live_steps"] > 1000
    assert live["samples"] == live["live_steps"]
    assert live["max_time_offset_s"] == 0.0
    assert live["max_abs_diff_n"] <= 1e-9
    assert "replayed d_hat (cdob) vs live signals.csv" in stdout


@pytest.mark.soak  # a second flight and replay; the cdob one (default) covers the path
def test_replay_reproduces_the_live_estimate_of_an_hte_flight(tmp_path):
    # GIVEN a flight recorded by `companion fly --dob hte` (PX4's hover-thrust estimator in the loop)
    from companion.report import COLUMNS

    if "hover_thrust_norm" not in COLUMNS:
        pytest.skip("signals.csv does not record the hover thrust the live loop used")
    _, report, _ = _fly_and_replay(tmp_path, "hte")
    live = report["live_comparison"]
    # WHEN it is replayed THEN the HTE fed as the live loop fed it gives the live hover thrust
    assert live is not None and live["estimator"] == "hte"
    assert live["replayed_steps"] == live["live_steps"] == live["samples"] > 300
    assert live["max_abs_diff_n"] <= 1e-9


def test_replayed_hover_thrust_follows_the_box(flown):
    # GIVEN the same flight: the box grabbed, then released, its weight ramping over transient_s
    _, report, _ = flown
    stub = StubParams()
    air = stub.airframe
    true_empty = air.hover_thrust_norm
    true_box = (air.mass_kg + BOX_KG) * air.gravity_m_s2 / air.max_total_thrust_n
    events = {e["kind"]: e["t_s"] for e in report["log"]["events"]}
    t_grab, t_release = events["grab"], events["release"]
    est = report["hover_thrust_estimate"]
    t, value = np.array(est["t_s"]), np.array(est["value"])
    # WHEN the replayed estimate (DOB as hover thrust, zero-phase smoothed) is read after the transient
    # (the requirement: from ~0.5 s after the box's ramp; before the grab, 1-2 s ahead of it, where
    # a zero-phase smoother's own pre-response to the grasp must not eat the 1 % either)
    settled = (t >= t_grab + stub.payload.transient_s + 0.5) & (t <= t_release - 1.0)
    before = (t >= t_grab - 2.0) & (t <= t_grab - 1.0)
    # THEN from 0.5 s after the end of the grasp transient it is within 1 % of the true hover thrust
    assert est["estimator"] == "cdob" and "zero-phase" in est["method"]
    assert settled.sum() > 300
    assert np.max(np.abs(value[settled] - true_box)) <= 0.01 * true_box
    assert np.max(np.abs(value[before] - true_empty)) <= 0.01 * true_empty


def test_causal_estimates_are_honestly_slower_or_noisier(flown):
    # GIVEN the same flight
    _, report, _ = flown
    air = StubParams().airframe
    true_box = (air.mass_kg + BOX_KG) * air.gravity_m_s2 / air.max_total_thrust_n
    events = {e["kind"]: e["t_s"] for e in report["log"]["events"]}
    t_grab = events["grab"]
    hte = report["estimators"]["hte"]
    t_h, v_h = np.array(hte["t_s"]), np.array(hte["hover_thrust_norm"])
    cdob = report["estimators"]["cdob"]
    t_c, v_c = np.array(cdob["t_s"]), np.array(cdob["hover_thrust_norm"])
    # WHEN the causal estimates are read 2 s after the grab
    at = t_grab + 2.0
    # THEN PX4's HTE is still far from the loaded hover thrust (it needs 10-20 s), and the causal
    # DOB moved most of the way but carries the noise the smoothing removes
    assert abs(np.interp(at, t_h, v_h) - true_box) > 0.05 * true_box
    window = (t_c >= at) & (t_c <= at + 3.0)
    assert abs(np.mean(v_c[window]) - true_box) < 0.02 * true_box
    assert np.std(v_c[window]) > np.std(np.array(cdob["hover_thrust_norm_smoothed"])[window])


def test_replay_is_bit_exact_for_a_loop_flown_over_pymavlink(tmp_path):
    # GIVEN a flight flown by ControlPipeline over pymavlink against the lockstep stub, with the
    # live d_hat kept per step and every packet recorded
    flown = fly_recorded(tmp_path, seed=3, duration_s=4.0, grasp_s=2.5)
    # WHEN its tlog is replayed
    result = replay_log(flown.tlog)
    (trace,) = result.traces["cdob"]
    steps = [s for s in result.log.steps if s.thrust_norm > 0]
    # THEN the control steps are the live ones and the replayed d_hat is the live d_hat exactly
    assert [s.t_s for s in steps] == pytest.approx(flown.time_s, abs=0)
    live = dict(zip(flown.time_s, flown.d_hat_n))
    replayed = dict(zip(trace.t_s.tolist(), trace.d_hat_n.tolist()))
    common = sorted(set(live) & set(replayed))
    assert len(common) > 300
    assert max(abs(live[t] - replayed[t]) for t in common) == 0.0
