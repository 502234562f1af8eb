"""Chaos on the link during whole missions, judged from the stub's simulated truth (``--truth-csv``).

Each case flies the delivery mission (cdob, 0.5 kg box) against a real stub process over real UDP
with a seeded fault: loss with latency and jitter, heavy jitter, duplication, a 2 s cut, the
flight controller killed, and fuzzed datagrams hitting both ends. Whatever happens to the link,
the vehicle must not crash (truth), the companion must end (no hang), and its report must say
what happened. Bounded: each flight ends by its own mission or by the 3 s autopilot-lost grace.
"""

from __future__ import annotations

import asyncio
import csv
import os
import random
import signal
import socket
from pathlib import Path

import pytest

from companion.control.pipeline import config_for_mode
from companion.flight import FlightOptions, FlightResult, fly
from lab.udpflight import StubSettings
from sitl_stub.launch import StubProcess, free_udp_port

BOX_KG = 0.5
#: Touchdown faster than this (truth, m/s) is a hard landing: the measured failure of the 80 ms
#: jitter case was 1.6 m/s; the mission's descent reference is 0.3 m/s, PX4's MPC_LAND_SPEED 0.7.
MAX_TOUCHDOWN_M_S = 1.0


def _truth(path: Path) -> dict:
    rows = [r for r in csv.DictReader(path.open()) if None not in r.values() and r["crashed"] in ("0", "1")]
    alt = [-float(r["pos_d_m"]) for r in rows]
    # touchdown speed: the fastest descent in the last 5 cm before the first ground contact after flight
    airborne = next((i for i, a in enumerate(alt) if a > 0.5), None)
    touchdown = 0.0
    if airborne is not None:
        ground = next((i for i in range(airborne, len(alt)) if alt[i] < 0.005), len(alt))
        touchdown = max((float(rows[i]["vel_d_m_s"]) for i in range(airborne, ground) if alt[i] < 0.05), default=0.0)
    return {"crashed": any(r["crashed"] == "1" for r in rows), "max_alt_m": max(alt, default=0.0),
            "final_alt_m": alt[-1] if alt else 0.0, "t_end_s": float(rows[-1]["t_s"]) if rows else 0.0,
            "touchdown_m_s": touchdown}


async def _fly(tmp_path: Path, stub: StubSettings, *, during=None, killed: bool = False, mode: str = "cdob",
               **opts) -> tuple[FlightResult, dict, str]:
    """Fly against a stub on known ports; ``during(stub_proc, stub_port, companion_port)`` runs alongside.

    With ``killed`` the stub is expected to die (its exit is not an error)."""
    stub_port, companion_port = free_udp_port(), free_udp_port()
    truth = tmp_path / "truth.csv"
    args = stub.args(stub_port, companion_port) + ["--truth-csv", str(truth)]
    options = FlightOptions(mode=mode, pipeline=config_for_mode(mode),
                            connect_url=f"udpin:127.0.0.1:{companion_port}", wall_timeout_s=120.0, **opts)
    proc = StubProcess(args).start()
    side = asyncio.create_task(during(proc, stub_port, companion_port)) if during else None
    try:
        result = await fly(options)
    finally:
        if side is not None:
            side.cancel()
            await asyncio.gather(side, return_exceptions=True)
        log = proc.stderr_text()
        code = proc.stop()
        proc.cleanup()
    assert killed or code in (0, None, -signal.SIGTERM), f"stub exited with {code}: {log[-2000:]}"
    return result, _truth(truth), log


@pytest.mark.slow
@pytest.mark.parametrize("name, lockstep, seed, faults", [
    # the acceptance (all 10 seeds: bench/bench_link_soak.py); seed 2 lost every HEARTBEAT
    # confirming OFFBOARD before the session requested them
    ("loss 0.3 + 20 ms latency + 5 ms jitter", False, 7, ("--loss", "0.3", "--latency-ms", "20", "--jitter-ms", "5")),
    pytest.param("loss 0.3 + 20 ms latency + 5 ms jitter", False, 2,
                 ("--loss", "0.3", "--latency-ms", "20", "--jitter-ms", "5"), marks=pytest.mark.soak),
    # 80 ms of jitter each way is, in effect, a 0-160 ms round trip with reordering: the velocity
    # DOB flies it because the session measures the round trip (TIMESYNC, vehicle time) and the
    # DOB pairs samples with the force flown then (before that: min height 0.57-0.73 m, one crash).
    # The requests must go out at instants unrelated to the samples' arrival (sent on arrival they
    # measured the round trip short, and this flight failed in 6 of 6 runs: docs/field-faults.md)
    pytest.param("80 ms jitter", False, 7, ("--jitter-ms", "80"), marks=pytest.mark.soak),
    # (duplicates in real time: the lockstep case below covers the path in the default run)
    pytest.param("duplication 0.2", False, 7, ("--duplicate", "0.2"), marks=pytest.mark.soak),
    ("duplication 0.2, lockstep", True, 2, ("--duplicate", "0.2")),
])
async def test_degraded_link_flies_the_mission_without_a_crash(tmp_path, name, lockstep, seed, faults):
    # GIVEN a seeded degraded link
    stub = StubSettings(lockstep=lockstep, seed=seed, payload_mass_kg=BOX_KG, extra_args=faults)
    # WHEN the mission is flown
    result, truth, _log = await _fly(tmp_path, stub)
    # THEN the vehicle never crashed (truth), the mission completed and landed softly
    assert not truth["crashed"], name
    assert result.phase == "done" and result.exit_code == 0, (name, result.phase, result.reason)
    assert truth["max_alt_m"] > 0.8 and truth["final_alt_m"] < 0.05
    assert truth["touchdown_m_s"] < MAX_TOUCHDOWN_M_S, (name, truth)
    # AND the round trip the DOB was told is the link's (TIMESYNC, vehicle time): no less than
    # the fixed latency both ways, and, with 80 ms of jitter, well past the 40 ms the DOB flies unpaired
    rtt = result.metrics["link_round_trip_s"]
    assert rtt >= 2 * float(dict(zip(faults, faults[1:])).get("--latency-ms", 0.0)) / 1000 - 0.002, rtt
    if "--jitter-ms" in faults and float(dict(zip(faults, faults[1:]))["--jitter-ms"]) >= 80:
        assert result.metrics["observer_link_delay_s"] > 0.04, result.metrics
    # AND setpoints kept streaming at the telemetry's rate: every sample not seen before was
    # answered (dropped ones with the held output); repeated datagrams were not answered twice
    st = result.stats
    assert st["stream_setpoints"] >= 0.99 * st["stream_samples"], (name, st)
    assert st["setpoints_sent"] <= st["telemetry_samples"] - st["duplicate_samples_unanswered"] + 1, (name, st)


@pytest.mark.soak  # a 40 s real-time flight; tests/integration/test_fly.py flies the cut in the default run
async def test_two_second_cut_hands_back_and_the_stub_lands_safely(tmp_path):
    # GIVEN a real-time flight whose link is cut for 2 s at t = 9 s (carrying the box)
    stub = StubSettings(lockstep=False, seed=4, payload_mass_kg=BOX_KG,
                        extra_args=("--cut-at-s", "9", "--cut-for-s", "2", "--duration-s", "40"))
    # WHEN it flies THEN the companion detects the loss, does not resume offboard, and the
    # vehicle, flown by the stub's own hold/land, never crashes
    result, truth, _log = await _fly(tmp_path, stub)
    assert result.stats["link_losses"] >= 1
    assert result.phase in ("handed_back", "failed"), (result.phase, result.reason)
    assert not truth["crashed"]


@pytest.mark.slow
async def test_flight_controller_killed_ends_the_flight_within_the_grace(tmp_path):
    # GIVEN a real-time flight whose stub process is SIGKILLed 6 s after the start (in the air)
    async def kill(proc: StubProcess, _sp: int, _cp: int) -> None:
        await asyncio.sleep(6.0)
        os.kill(proc.pid, signal.SIGKILL)

    stub = StubSettings(lockstep=False, seed=5, payload_mass_kg=BOX_KG)
    # WHEN it flies THEN the companion reports the autopilot lost and ends (no hang, no traceback)
    result, truth, _log = await _fly(tmp_path, stub, during=kill, killed=True)
    assert result.phase == "failed" and "autopilot lost" in result.reason, (result.phase, result.reason)
    assert result.stats["link_losses"] == 1
    assert not truth["crashed"]  # nothing was flown into the ground before the kill


@pytest.mark.slow
async def test_fuzzed_datagrams_at_both_ends_do_not_disturb_the_mission(tmp_path):
    # GIVEN a lockstep flight while a stranger sprays seeded random and truncated datagrams at
    # both the stub's and the companion's ports
    rng = random.Random(11)

    async def fuzz(_proc: StubProcess, stub_port: int, companion_port: int) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            while True:
                for port in (stub_port, companion_port):
                    n = rng.randint(1, 300)
                    data = bytes(rng.getrandbits(8) for _ in range(n))
                    if rng.random() < 0.5:
                        data = b"\xfd" + data  # looks like a MAVLink 2 frame start
                    try:
                        s.sendto(data, ("127.0.0.1", port))
                    except OSError:
                        pass
                await asyncio.sleep(0.002)

    stub = StubSettings(seed=3, payload_mass_kg=BOX_KG)
    # WHEN the mission is flown THEN it completes as without the fuzz, and the stranger was dropped
    result, truth, log = await _fly(tmp_path, stub, during=fuzz)
    assert result.phase == "done" and not truth["crashed"], (result.phase, result.reason)
    assert result.stats["rx_foreign_dropped"] > 0
    assert "error handling" not in log
