"""``sitl-stub`` and ``companion fly`` as two real processes: the README's idob example, and ending well.

Every outcome is judged from the stub's truth CSV (what the simulated vehicle really did) and
the files the companion wrote, never from wall-clock timings of the flight itself.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sitl_stub.launch import StubProcess, free_udp_port

REPO = Path(__file__).resolve().parents[2]
PHOTO = REPO / "docs" / "demo" / "box.png"
OUTPUTS = ("flight.tlog", "signals.csv", "metrics.json", "events.json")


def _truth(path: Path) -> dict[str, np.ndarray]:
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    return {k: np.array([float(r[k]) for r in rows]) for k in ("t_s", "pos_d_m", "payload_force_n")}


def _companion(port: int, out: Path, *extra: str, figures: bool = False) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "companion.cli", "fly", "--connect", f"udpin://127.0.0.1:{port}",
                             *extra, "--out", str(out), *([] if figures else ["--no-figures"])],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _stub_args(port_companion: int, truth: Path, *extra: str) -> list[str]:
    return ["--seed", "1", "--bind", f"127.0.0.1:{free_udp_port()}", "--connect", f"udpout:127.0.0.1:{port_companion}",
            "--truth-csv", str(truth), *extra]


@pytest.mark.parametrize("clock", [["--lockstep"], pytest.param([], marks=pytest.mark.soak)],
                         ids=["lockstep", "realtime"])
def test_readme_two_terminal_idob_example_grasps_with_the_feedforward(tmp_path, clock):
    # GIVEN `sitl-stub [--lockstep] --seed 1` (the README's terminal 1; its default 0.5 kg box)
    port = free_udp_port()
    truth = tmp_path / "truth.csv"
    out = tmp_path / "idob"
    with StubProcess([*clock, *_stub_args(port, truth)]):
        # WHEN terminal 2 runs the README's `companion fly --dob idob --image docs/demo/box.png --out ...`
        proc = _companion(port, out, "--dob", "idob", "--image", str(PHOTO))
        stdout, stderr = proc.communicate(timeout=240)
    # THEN it exits 0 having delivered the box with the certified feed-forward
    assert proc.returncode == 0, stdout[-1500:] + stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["final_phase"] == "done" and m["grasped"] is True and m["delivered"] is True
    assert m["feedforward_used"] is True, m["plan"]
    assert m["image_dob"]["predicted_class"] == 5 and m["certificate"]["passed"]
    # THEN the stub's truth: the box hung from the gripper for the carry, and the vehicle never fell
    t = _truth(truth)
    carrying = np.abs(t["payload_force_n"]) > 0.9 * 0.5 * 9.81
    assert 9.0 < carrying.sum() * np.median(np.diff(t["t_s"])) < 11.0  # grasp to release: 10 s
    airborne = t["t_s"] < t["t_s"][carrying][-1]
    assert -t["pos_d_m"][airborne & carrying].min() > 0.9
    # THEN the image-based DOB beat the conventional DOB's ~6 cm dip at the grasp
    assert m["peak_err_grasp_m"] < 0.04


def _wait_airborne(truth: Path, alt_m: float, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if truth.exists():
            lines = truth.read_text().splitlines()[1:]
            if any(-float(line.split(",")[3]) > alt_m for line in lines[-20:] if line.count(",") >= 11):
                return
        time.sleep(0.1)
    raise AssertionError(f"the vehicle never climbed above {alt_m} m")


def _wait_carrying(truth: Path, timeout_s: float = 120.0, settled_s: float = 2.0) -> None:
    """Until the truth shows the box carried for ``settled_s`` (the truth CSV is flushed every
    0.2 s: without the wait a signal would land inside the grasp's transient)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if truth.exists():
            rows = [line.split(",") for line in truth.read_text().splitlines()[1:] if line.count(",") >= 11]
            carried = [float(r[0]) for r in rows if abs(float(r[10])) > 1.0]
            if carried and carried[-1] - carried[0] >= settled_s:
                return
        time.sleep(0.1)
    raise AssertionError("the vehicle never carried the box")


@pytest.mark.parametrize("sig, code", [pytest.param(signal.SIGINT, 130, marks=pytest.mark.soak), (signal.SIGTERM, 143)],
                         ids=["SIGINT", "SIGTERM"])
def test_signal_requests_hold_writes_every_output_and_exits_128_plus_signal(tmp_path, sig, code):
    # GIVEN a real-time flight carrying the box
    port = free_udp_port()
    truth = tmp_path / "truth.csv"
    out = tmp_path / "run"
    with StubProcess(_stub_args(port, truth)):
        proc = _companion(port, out, "--dob", "cdob", figures=True)
        _wait_carrying(truth)
        # WHEN the companion gets the signal
        proc.send_signal(sig)
        _stdout, stderr = proc.communicate(timeout=60)
        time.sleep(2.0)  # the stub flies on by itself (its hold) for 2 s
    # THEN it exits 128 + signal with every output written, the figures too, and the interruption recorded
    assert proc.returncode == code, stderr[-3000:]
    for name in (*OUTPUTS, "z.png", "disturbance.png"):
        assert (out / name).stat().st_size > 0, name
    m = json.loads((out / "metrics.json").read_text())
    assert m["interrupted_by"] == signal.Signals(sig).name and m["delivered"] is False
    # THEN (truth) the vehicle is left hovering in hold, not falling: still above 0.7 m at the end
    t = _truth(truth)
    assert -t["pos_d_m"][-50:].max() > 0.7
    assert "Traceback" not in stderr


def test_a_stopped_companion_process_is_reported_as_its_own_stall_not_a_lost_link(tmp_path):
    # GIVEN a real-time flight in its hover before the grasp (no box: the autopilot's failsafe hold
    # then holds the vehicle up by itself)
    port = free_udp_port()
    truth = tmp_path / "truth.csv"
    out = tmp_path / "run"
    with StubProcess(_stub_args(port, truth)):
        proc = _companion(port, out, "--dob", "cdob")
        _wait_airborne(truth, 0.9)
        # WHEN the companion's own process is stopped for 1.5 s (SIGSTOP, then SIGCONT): longer than
        # the autopilot's 1 s offboard-loss time, so the autopilot fails safe meanwhile
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(1.5)
        os.kill(proc.pid, signal.SIGCONT)
        # (the autopilot's failsafe holds the vehicle in the air; the companion, having handed
        # back, watches it and keeps metrics.json current until the operator ends it)
        deadline = time.monotonic() + 60.0
        while proc.poll() is None and time.monotonic() < deadline and not _watching(out):
            time.sleep(0.2)
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        _stdout, stderr = proc.communicate(timeout=60)
    # THEN the flight ended with the cause named as the companion's own stall (its own clock), not
    # a lost link, and the vehicle did not fall (truth)
    assert proc.returncode in (1, 130), stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["reason"] == "companion_stall", (m["reason"], m["reason_detail"])
    assert m["after_handback"]["watched"]
    assert m["longest_own_stall_s"] >= 1.0
    assert json.loads((out / "events.json").read_text())["reason"] == "companion_stall"
    assert not m["crashed"] and "Traceback" not in stderr


def _watching(out: Path) -> bool:
    """metrics.json says the handed-back vehicle is being watched (it is written atomically)."""
    try:
        return bool((json.loads((out / "metrics.json").read_text()).get("after_handback") or {}).get("watched"))
    except (OSError, ValueError):
        return False


def test_killed_autopilot_ends_the_flight_non_zero_with_every_output(tmp_path):
    # GIVEN a real-time flight carrying the box
    port = free_udp_port()
    truth = tmp_path / "truth.csv"
    out = tmp_path / "run"
    stub = StubProcess(_stub_args(port, truth)).start()
    try:
        proc = _companion(port, out, "--dob", "cdob")
        _wait_carrying(truth)
        # WHEN the flight controller dies (SIGKILL)
        os.kill(stub.pid, signal.SIGKILL)
        _stdout, stderr = proc.communicate(timeout=60)
    finally:
        stub.stop()
        stub.cleanup()
    # THEN the companion ends by itself (long before --timeout-s), non-zero, every output written
    assert proc.returncode == 1, stderr[-3000:]
    for name in OUTPUTS:
        assert (out / name).stat().st_size > 0, name
    m = json.loads((out / "metrics.json").read_text())
    assert m["final_phase"] == "failed" and m["reason"] == "autopilot_lost" and "autopilot lost" in m["reason_detail"]
    assert m["delivered"] is False
    # THEN the last recorded control step is within 3.5 s (vehicle time) of the last truth sample
    t = _truth(truth)
    signals = np.genfromtxt(out / "signals.csv", delimiter=",", names=True)
    assert abs(signals["time_s"][-1] - t["t_s"][-1]) < 3.5
