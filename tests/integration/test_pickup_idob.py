"""``companion fly --scenario pickup --dob idob`` against ``sitl-stub --scenario pickup`` over real UDP.

The photo is classified by the real CNN (a rendered class-5 box, 0.5 kg); the stub's truth CSV
(the shelf's support force on the box, the link, the box's height) judges whether the predicted
weight was taken over in the pull, before the lift started.
"""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from sitl_stub.launch import StubProcess, free_udp_port

BOX_KG = 0.5
CLOSE_S = 0.5  # the stub's default jaw closing time after the grab command


def _fly(tmp_path, dob: str, seed: int = 4, label=None, photo_seed: int = 77, nuisance: str = "default"):
    from models.training.boxes import render_box

    photo = tmp_path / "box.png"
    assert cv2.imwrite(str(photo), render_box(5, seed=photo_seed, label=label, nuisance=nuisance))
    world = tmp_path / "world.toml"
    # without sensor noise: the contact's wind-up (a per-flight spread of the noise) does not blur the pull
    world.write_text(f"scenario = \"pickup\"\n[payload]\nmass_kg = {BOX_KG}\n[pickup]\nclose_time_s = {CLOSE_S}\n"
                     "[sensors]\nnoise_scale = 0.0\n")
    config = tmp_path / "companion.toml"  # the campaigns' grab hold, for both modes
    config.write_text("[pickup]\ngrab_hold = \"measured\"\n")
    truth_csv = tmp_path / f"truth-{dob}.csv"
    port_stub, port_companion = free_udp_port(), free_udp_port()
    out = tmp_path / dob
    with StubProcess(["--lockstep", "--seed", str(seed), "--bind", f"127.0.0.1:{port_stub}",
                      "--connect", f"udpout:127.0.0.1:{port_companion}", "--lockstep-idle-s", "15",
                      "--params", str(world), "--scenario", "pickup", "--gripper-ack", "ardupilot",
                      "--truth-csv", str(truth_csv)]):
        extra = ["--image", str(photo)] if dob == "idob" else []
        proc = subprocess.run([sys.executable, "-m", "companion.cli", "fly", "--scenario", "pickup", "--connect",
                               f"udpin://127.0.0.1:{port_companion}", "--dob", dob, "--out", str(out),
                               "--config", str(config), "--no-figures", *extra], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    return metrics, np.genfromtxt(truth_csv, delimiter=",", names=True)


def _support_at_lift_start_n(metrics: dict, truth) -> float:
    """The shelf's force on the box (truth) when the companion's lift reference starts to climb."""
    linked = truth["linked"] > 0.5
    grab_stub_s = truth["t_s"][np.argmax(linked)] - CLOSE_S  # the jaws close CLOSE_S after the command
    lift_stub_s = grab_stub_s + metrics["lift_mission_s"] - metrics["grab_mission_s"]
    return float(np.interp(lift_stub_s, truth["t_s"], truth["support_n"]))


def test_idob_takes_the_predicted_weight_over_in_the_pull_and_delivers(tmp_path):
    # GIVEN the 0.5 kg box on its shelf, a jaw gripper, noise-free sensors and the box's photo on disk
    # WHEN idob and cdob each fly the pickup against a lockstep stub
    m_idob, truth_idob = _fly(tmp_path, "idob")
    m_cdob, truth_cdob = _fly(tmp_path, "cdob")
    weight_n = BOX_KG * 9.81
    # THEN both deliver the box onto the drop shelf, no crash (from the truth)
    for m, truth in ((m_idob, truth_idob), (m_cdob, truth_cdob)):
        assert m["outcome"] == "delivered", m.get("reason")
        assert not np.any(truth["crashed"])
        assert -truth["box_pos_d_m"][-1] == pytest.approx(0.7, abs=0.005)
    # AND idob flew its pull plan with the photo's prediction
    assert m_idob["image_dob"]["pull"]["predicted_box_mass_kg"] == pytest.approx(BOX_KG)
    assert m_idob["image_dob"]["pull"]["active"]
    # AND from the truth: when the lift starts, idob's pull has taken most of the weight off the shelf
    # (the support carries under 30 % of it), while cdob's shelf still carries most of it
    assert _support_at_lift_start_n(m_idob, truth_idob) < 0.3 * weight_n
    assert _support_at_lift_start_n(m_cdob, truth_cdob) > 0.7 * weight_n


def test_a_label_the_pull_refuses_withdraws_the_feed_forward_and_the_box_is_delivered(tmp_path):
    from models.training.box_label import BoxLabel

    # GIVEN the 0.5 kg box whose printed label declares 0.4 kg (the photo reads it; the CNN names
    # class 5, within one class: the label is flown) WHEN idob flies the pickup over MAVLink
    m, truth = _fly(tmp_path, "idob", label=BoxLabel(4242, 0.4), photo_seed=78, nuisance="none")
    # THEN the pull plan was made for the label's 0.4 kg, and the mission refused the label against
    # the load it measured with the box hanging (0.5 kg, more than 0.05 kg off)
    assert m["image_dob"]["weight_source"] == "label"
    assert m["image_dob"]["pull"]["predicted_box_mass_kg"] == pytest.approx(0.4)
    check = m["label_check"]
    assert check["outcome"] == "refused" and check["declared_mass_kg"] == pytest.approx(0.4)
    assert check["measured_mass_kg"] == pytest.approx(BOX_KG, abs=0.05)
    # AND the feed-forward was withdrawn, and the box was delivered onto the drop shelf, no crash (truth)
    assert m["image_dob"]["pull"]["withdrawn"]
    assert m["outcome"] == "delivered", m.get("reason")
    assert not np.any(truth["crashed"])
    assert -truth["box_pos_d_m"][-1] == pytest.approx(0.7, abs=0.005)
