"""The empty-gripper floor (lab.pickup_floor): cdob with the box against the same flight with nothing in the jaws."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lab.pickup_floor import fly_floor, floor_table, main

WORLD = """scenario = "pickup"
[payload]
box_class = 5
mass_offset_kg = 0.0
missed_grasp_probability = 0.0
[pickup]
link = "jaw"
jaw_stiffness_n_m = 5000.0
close_time_s = 0.4
shelf_height_error_m = 0.0
snag_probability = 0.0
delivery = "drop"
gripper_ack = "ardupilot"
[sensors]
noise_scale = 1.0
"""


def test_the_box_adds_to_the_error_and_the_empty_flight_reaches_its_release(tmp_path):
    # GIVEN a 0.5 kg box on a stiff jaw, dropped in hover, four seeded worlds
    path = tmp_path / "w.toml"
    path.write_text(WORLD)
    # WHEN cdob flies each with the box and with the jaws closing on nothing
    samples = fly_floor(path, 3, 4)
    # THEN every box run delivered and each empty run flew to its release (a post-release peak exists)
    assert len(samples) == 4
    assert all(np.isfinite(s.empty_release_peak_m) and np.isfinite(s.box_release_peak_m) for s in samples)
    # AND the 0.5 kg box (a third of the vehicle's weight) makes the pickup's error larger than the
    # empty flight's in the median world: the floor is below the box run
    table = floor_table(samples)
    assert table["pickup"]["n"] == 4 and table["drop_release"]["n"] == 4
    assert table["pickup"]["empty_median_mm"] < table["pickup"]["box_median_mm"]
    assert 0.0 < table["pickup"]["ratio_median"] < 1.0
    assert table["pickup_strap"] == {"n": 0}


def test_the_command_writes_its_table_and_rejects_bad_input(tmp_path, capsys):
    path = tmp_path / "w.toml"
    path.write_text(WORLD)
    out = tmp_path / "floor.json"
    # GIVEN two worlds WHEN the command runs THEN it prints the table and writes every sample
    assert main(["--world", str(path), "--seed", "1", "--n", "2", "--json", str(out), "--no-progress"]) == 0
    assert "| pickup |" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["n"] == 2 and len(doc["samples"]) == 2 and doc["table"]["pickup"]["n"] == 2
    # AND a missing world file or a bad count is one clear error line, exit code 2
    assert main(["--world", str(tmp_path / "none.toml"), "--n", "2", "--json", str(out), "--no-progress"]) == 2
    assert main(["--world", str(path), "--n", "0", "--json", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "n must be >= 1" in err
