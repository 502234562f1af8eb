"""A real flight for the replay tests: the stub process in lockstep, flown by ControlPipeline over
pymavlink (real UDP), with every packet sent and received recorded into a ``.tlog`` and the live
loop's ``d_hat`` kept per step."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from pymavlink.dialects.v20 import common as mav

from companion.control.baseline import Reference
from companion.control.pipeline import ControlPipeline, PipelineConfig, VehicleSample
from mavkit.tlog import TlogWriter
from lab.inprocess import min_jerk
from sitl_stub.launch import LockstepDriver, StubProcess, free_udp_port


@dataclass
class Flown:
    """What the live loop did."""

    tlog: Path
    time_s: list[float] = field(default_factory=list)
    d_hat_n: list[float] = field(default_factory=list)
    thrust_norm: list[float] = field(default_factory=list)
    z_m: list[float] = field(default_factory=list)
    grasp_time_s: float = float("nan")
    payload_mass_kg: float = 0.0


def fly_recorded(out_dir: Path, *, seed: int = 3, payload_mass_kg: float = 0.5, hover_m: float = 1.0,
                 takeoff_s: float = 2.5, grasp_s: float = 4.5, duration_s: float = 9.0,
                 config: PipelineConfig | None = None) -> Flown:
    """Take off, hover at ``hover_m``, grab the box at ``grasp_s`` (vehicle time since arming), hover on."""
    out_dir.mkdir(parents=True, exist_ok=True)
    flown = Flown(tlog=out_dir / "flight.tlog", payload_mass_kg=payload_mass_kg)
    bind, peer = free_udp_port(), free_udp_port()
    args = ["--bind", f"127.0.0.1:{bind}", "--connect", f"udpout:127.0.0.1:{peer}", "--lockstep",
            "--lockstep-idle-s", "30", "--seed", str(seed), "--payload-mass-kg", str(payload_mass_kg)]
    pipe = ControlPipeline(config)
    with StubProcess(args):
        d = LockstepDriver(peer, source_system=1)
        d.conn.mav.srcComponent = 195  # a companion computer shares the vehicle's system id
        d.mav = d.conn.mav  # the MAVLink 2 codec pymavlink switched to on the first packet
        log = TlogWriter(flown.tlog)

        def record(msg) -> None:
            log.write(msg.get_msgbuf())

        d.conn.mav.set_callback(record)
        d.conn.mav.set_send_callback(record)
        try:
            assert d.set_interval(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10_000) == mav.MAV_RESULT_ACCEPTED
            assert d.set_interval(mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 10_000) == mav.MAV_RESULT_ACCEPTED
            lp = d.latest["LOCAL_POSITION_NED"]
            log.write(lp.get_msgbuf())  # received before recording began: the first step reads it
            t0 = lp.time_boot_ms / 1000.0 + 0.1  # arm after 10 periods of setpoints (offboard needs them)
            grabbed = armed = False
            while lp.time_boot_ms / 1000.0 - t0 < duration_s:
                t = lp.time_boot_ms / 1000.0
                aq = d.latest.get("ATTITUDE_QUATERNION")
                q = (aq.q1, aq.q2, aq.q3, aq.q4) if aq is not None else (1.0, 0.0, 0.0, 0.0)  # level, at boot
                s, ds, dds = min_jerk(t - t0, takeoff_s)
                ref = Reference((0.0, 0.0, hover_m * s), (0.0, 0.0, hover_m * ds), (0.0, 0.0, hover_m * dds))
                sample = VehicleSample((lp.x, lp.y, lp.z), (lp.vx, lp.vy, lp.vz), q)
                out = pipe.step(t, sample, ref)
                if not armed and t >= t0:
                    assert d.command(176, 29, 6, 0) == mav.MAV_RESULT_ACCEPTED
                    assert d.command(400, 1) == mav.MAV_RESULT_ACCEPTED
                    armed = True
                if not grabbed and t - t0 >= grasp_s:
                    assert d.command(mav.MAV_CMD_DO_GRIPPER, 1, 1) == mav.MAV_RESULT_ACCEPTED
                    grabbed, flown.grasp_time_s = True, t
                assert out.valid, out.reason
                flown.time_s.append(t)
                flown.d_hat_n.append(out.d_hat_n)
                flown.thrust_norm.append(out.thrust_norm)
                flown.z_m.append(-lp.z)
                expected = lp.time_boot_ms + 10
                d.mav.set_attitude_target_send(lp.time_boot_ms, 1, 1, 0b111, list(out.q_ned_frd), 0.0, 0.0, 0.0,
                                               out.thrust_norm)
                lp = d.recv("LOCAL_POSITION_NED", lambda m: m.time_boot_ms >= expected)
        finally:
            log.close()
            d.close()
    return flown
