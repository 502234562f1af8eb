"""The pickup mission flown by the companion against real stub processes over real UDP.

Outcomes are judged from the stub's truth (``--truth-csv``: the box's height, its lift-off and
touchdown), not from the companion's view alone.
"""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from companion.control.pipeline import config_for_mode
from companion.flight import FlightOptions
from companion.pickup import PickupConfig
from lab.udpflight import StubSettings, fly_against_stub


def _fly(tmp_path, *, ack: str = "px4", lockstep: bool = True, world: str = "", seed: int = 5,
         pickup: PickupConfig | None = None, mode: str = "cdob"):
    params = tmp_path / "world.toml"
    params.write_text(world)
    truth_csv = tmp_path / "truth.csv"
    options = FlightOptions(mode=mode, pipeline=config_for_mode(mode), scenario="pickup",
                            pickup=pickup or PickupConfig())
    stub = StubSettings(lockstep=lockstep, seed=seed, params_toml=str(params),
                        extra_args=("--scenario", "pickup", "--gripper-ack", ack))
    r = asyncio.run(fly_against_stub(options, stub, truth_csv=truth_csv))[0]
    return r, np.genfromtxt(truth_csv, delimiter=",", names=True)


def _why(r) -> dict:
    return {"phase": r.phase, "reason": r.reason, "outcome": r.metrics.get("outcome"), "events": r.events[-8:]}


@pytest.mark.parametrize("ack", ["px4", "ardupilot"])
def test_cdob_delivers_the_box_onto_the_drop_shelf_in_lockstep(tmp_path, ack):
    # GIVEN the pickup world (box on a 0.7 m shelf, stiff jaw) and the gripper acking PX4's or ArduPilot's way
    r, truth = _fly(tmp_path, ack=ack)
    m = r.metrics
    # THEN the companion delivers (exit 0) ...
    assert m["outcome"] == "delivered" and r.exit_code == 0, _why(r)
    assert not r.crashed and m["touchdown_detected"] == "touchdown (thrust)"
    # ... and the truth agrees: the box left the pick shelf after the grab, touched down on the drop
    # shelf (0.7 m) gently, and rests there at the drop point at the end
    lift_off = truth["lift_off_s"][-1]
    assert math.isfinite(lift_off)
    assert truth["box_touchdown_surface_m"][-1] == pytest.approx(0.7)
    assert 0.0 < truth["box_touchdown_speed_m_s"][-1] < 0.5
    assert -truth["box_pos_d_m"][-1] == pytest.approx(0.7, abs=0.002)
    assert truth["linked"][-1] == 0
    # and the pickup's metrics are there
    for key in ("pickup_duration_s", "total_peak_pickup_m", "total_peak_place_m", "saturated_s"):
        assert math.isfinite(m[key]), key
    assert m["lift_speed_m_s"] == 0.5 and m["scenario"] == "pickup"


def test_a_box_wedged_beyond_the_thrust_is_released_as_a_snag(tmp_path):
    # GIVEN a box held by a 30 N snag (more than the airframe's 11.7 N of spare thrust)
    r, truth = _fly(tmp_path, world="[pickup]\nsnag_force_n = 30.0\n")
    # THEN the lift stalls, the companion releases, climbs away and lands: outcome snag, no crash
    assert r.metrics["outcome"] == "snag", _why(r)
    assert r.phase == "done" and not r.crashed
    assert r.exit_code == 1
    # and the box never left its shelf
    assert np.isnan(truth["lift_off_s"][-1])
    assert -truth["box_pos_d_m"][-1] == pytest.approx(0.7, abs=0.005)


def test_a_missed_grasp_is_seen_in_the_thrust(tmp_path):
    # GIVEN jaws that close on nothing
    r, truth = _fly(tmp_path, world="[pickup]\nmissed_grasp = true\n", ack="ardupilot")
    # THEN the settled lift carries no load: outcome missed, the drone lands without the box
    assert r.metrics["outcome"] == "missed", _why(r)
    assert r.phase == "done" and not r.crashed
    assert np.all(truth["linked"] == 0)


def test_a_box_predicted_too_heavy_is_refused_before_the_pull(tmp_path):
    # GIVEN the companion expecting a 1.5 kg box (hover thrust 1.1 with the 1.2 kg vehicle)
    r, truth = _fly(tmp_path, pickup=PickupConfig(expected_box_mass_kg=1.5))
    # THEN it never grabs: refused, landed, no crash, the box untouched
    assert r.metrics["outcome"] == "refused", _why(r)
    assert r.phase == "done" and not r.crashed and not r.metrics["grasped"]
    assert np.all(truth["linked"] == 0)


@pytest.mark.soak  # over 20 s; the lockstep pickup flights cover the path in the default run
def test_cdob_delivers_in_real_time_judged_from_the_truth(tmp_path):
    # GIVEN a real-time stub (PX4 acks) WHEN cdob flies the pickup (about 30 s of wall time)
    r, truth = _fly(tmp_path, lockstep=False, seed=7)
    # THEN from the truth: the box lifted off, touched down on the drop shelf gently and rests there
    assert math.isfinite(truth["lift_off_s"][-1]), _why(r)
    assert truth["box_touchdown_surface_m"][-1] == pytest.approx(0.7)
    assert 0.0 < truth["box_touchdown_speed_m_s"][-1] < 0.5
    assert -truth["box_pos_d_m"][-1] == pytest.approx(0.7, abs=0.002)
    assert not np.any(truth["crashed"])
    assert r.metrics["outcome"] == "delivered", _why(r)


def test_a_load_cell_reading_above_the_airframe_s_capacity_is_a_snag(tmp_path):
    # GIVEN a load-sensing airframe (WINCH_STATUS at 20 Hz) and a box wedged by a 30 N snag
    r, truth = _fly(tmp_path, world="[pickup]\nsnag_force_n = 30.0\n[load_cell]\nenabled = true\n")
    # THEN the companion reads the line's tension over MAVLink: the pull's load (box + snag, above the
    # 0.96 kg the 1.2 kg airframe carries with a 10 % thrust margin) stops it before the lift stalls
    assert r.metrics["outcome"] == "snag", _why(r)
    assert any("snag: load cell" in text for _, text in r.events), _why(r)
    assert r.phase == "done" and not r.crashed
    assert np.isnan(truth["lift_off_s"][-1])
