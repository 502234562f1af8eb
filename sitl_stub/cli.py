"""``sitl-stub``: a PX4-compatible MAVLink flight controller over simulated quadrotor physics.

Examples::

    sitl-stub                                   # PX4 SITL instance 0: bind 14580, talk to 14540
    sitl-stub --instance 3 --lockstep --seed 7  # bind 14583, talk to 14543, lockstep clock
    sitl-stub --connect udpout:10.0.0.2:14540 --bind 0.0.0.0:14580 --tlog out.tlog
    sitl-stub --loss 0.05 --latency-ms 20 --jitter-ms 5 --cut-at-s 12 --cut-for-s 2
    sitl-stub --replay flight.tlog --speed 4    # play a recorded flight out over MAVLink
    sitl-stub bench --json bench.json           # bare-physics real-time factor
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys
from pathlib import Path

from mavkit.cli_help import HelpFormatter
from mavkit.config import ConfigError, replace_checked
from mavkit.signing import read_key_file
from mavkit.url import UrlError, parse_url

__all__ = ["main", "build_parser"]

_LOG = logging.getLogger("sitl_stub")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        print(f"error: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(2)


def _probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a probability in [0, 1]")
    return value


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value >= 0.0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number >= 0")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= value < 2**63:
        raise argparse.ArgumentTypeError(f"{text!r} must be an integer in [0, 2**63)")
    return value


def _positive(text: str) -> float:
    value = _non_negative(text)
    if value == 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The ``sitl-stub`` argument parser (every flag documented)."""
    p = _Parser(prog="sitl-stub", description=__doc__, formatter_class=HelpFormatter)
    clock = p.add_argument_group("clock")
    clock.add_argument("--lockstep", action="store_true",
                       help="advance the simulation 0.01 s per valid SET_ATTITUDE_TARGET instead of real time")
    clock.add_argument("--lockstep-idle-s", type=_positive, default=0.5, metavar="S",
                       help="in lockstep, advance in real time after S wall seconds without setpoints (default 0.5)")
    clock.add_argument("--duration-s", type=_positive, default=None, metavar="S",
                       help="exit after S seconds of simulated time (default: run until Ctrl-C)")
    sim = p.add_argument_group("vehicle")
    sim.add_argument("--seed", type=_seed, default=0, help="seed of sensor noise and link faults (default 0)")
    sim.add_argument("--params", type=Path, default=None, metavar="TOML",
                     help="stub parameters (airframe, gains, payload, sensors, PX4 COM_* ...); see sitl_stub.params")
    sim.add_argument("--payload-mass-kg", type=_non_negative, default=None, metavar="KG",
                     help="mass of the box DO_GRIPPER grabs (default 0.5, or the --params value)")
    sim.add_argument("--payload-transient-s", type=_positive, default=None, metavar="S",
                     help="time for the box's weight to build up after a grab (default 1.0)")
    sim.add_argument("--sensor-noise", choices=("default", "none", "legacy"), default="default",
                     help="estimate noise: the default model (calibrated on a real hover), none (estimates "
                          "equal the truth) or legacy (the earlier model, accel 0.05 m/s^2)")
    sim.add_argument("--gripper-ack", choices=("immediate", "ardupilot", "px4"), default="immediate",
                     help="DO_GRIPPER acks: ACCEPTED at once (immediate, the default, MAVSDK-safe; ardupilot "
                          "is the same, ArduPilot's way) or IN_PROGRESS then ACCEPTED after PD_GRIPPER_TO as "
                          "real PX4")
    sim.add_argument("--scenario", choices=("paper", "pickup"), default=None,
                     help="paper: the box's weight on a clock started by the grab; pickup: the box rests on a "
                          "shelf and is felt through the gripper's link (default: the --params value, paper)")
    link = p.add_argument_group("link")
    link.add_argument("--instance", type=int, default=0, metavar="N",
                      help="PX4 SITL instance: bind 14580+N and send to 14540+N (default 0)")
    link.add_argument("--connect", default=None, metavar="URL",
                      help="where to speak first, e.g. udpout:127.0.0.1:14540 (default: 127.0.0.1:14540+N)")
    link.add_argument("--bind", default=None, metavar="HOST:PORT",
                      help="local UDP address (default 0.0.0.0:14580+N)")
    link.add_argument("--tlog", type=Path, default=None, metavar="PATH",
                      help="record every MAVLink packet sent and received (.tlog; sim-time stamps in lockstep)")
    link.add_argument("--truth-csv", type=Path, default=None, metavar="PATH",
                      help="write the simulated truth (t, pos, vel, euler, payload force, crashed) every 0.01 s; "
                           "flushed every 0.2 s of wall time, so a killed stub loses at most that")
    link.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                      help="MAVLink 2 signing: sign everything, drop unsigned packets (FILE: 64 hex characters, mode 0600, "
                           "see 'companion keygen')")
    faults = p.add_argument_group("faults (seeded, both directions)")
    faults.add_argument("--loss", type=_probability, default=0.0, metavar="P", help="packet loss probability")
    faults.add_argument("--latency-ms", type=_non_negative, default=0.0, metavar="MS", help="one-way delay")
    faults.add_argument("--jitter-ms", type=_non_negative, default=0.0, metavar="MS",
                        help="extra uniform random delay in [0, MS]")
    faults.add_argument("--duplicate", type=_probability, default=0.0, metavar="P",
                        help="probability that a packet is delivered twice")
    faults.add_argument("--cut-at-s", type=_non_negative, default=None, metavar="T",
                        help="cut the link at simulated time T ...")
    faults.add_argument("--cut-for-s", type=_non_negative, default=0.0, metavar="D", help="... for D seconds")
    rep = p.add_argument_group("replay")
    rep.add_argument("--replay", type=Path, default=None, metavar="LOG",
                     help="instead of simulating, play a recorded flight (.tlog/.ulg) out over MAVLink")
    rep.add_argument("--speed", type=_positive, default=1.0, metavar="X",
                     help="replay speed factor on the recorded vehicle time (default 1; 2 plays a 21 s flight in 10.5 s)")
    rep.add_argument("--replay-clock", choices=("vehicle", "stamps"), default="vehicle",
                     help="pace the replay by the vehicle clock, time_boot_ms (default), or by the recording stamps")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-v: statustexts and debug)")
    sub = p.add_subparsers(dest="command", metavar="[bench]", title="optional command")
    bench = sub.add_parser("bench", help="real-time factor of the bare physics (no MAVLink)")
    bench.error = p.error  # type: ignore[method-assign]
    bench.add_argument("--json", type=Path, default=None, metavar="PATH", help="also write the figures as JSON")
    bench.add_argument("--duration-s", type=_positive, default=20.0, metavar="S", dest="bench_duration_s",
                       help="simulated seconds (default 20)")
    return p


def _addresses(args) -> tuple[tuple[str, int], tuple[str, int]]:
    bind = ("0.0.0.0", 14580 + args.instance)
    remote = ("127.0.0.1", 14540 + args.instance)
    if args.bind is not None:
        url = parse_url(f"udpin:{args.bind}")
        bind = (url.host, url.port)
    if args.connect is not None:
        url = parse_url(args.connect)
        if url.kind != "udpout":
            raise UrlError(f"--connect {args.connect!r}: the stub speaks first to a destination; use udpout:HOST:PORT "
                           f"(use --bind for the local address)")
        remote = (url.host, url.port)
    return bind, remote


def _stub_params(args):
    from sitl_stub.params import SensorNoise, load_stub_params

    params = load_stub_params(args.params)
    payload = {}
    if args.payload_mass_kg is not None:
        payload["mass_kg"] = args.payload_mass_kg
    if args.payload_transient_s is not None:
        payload["transient_s"] = args.payload_transient_s
    if payload:
        params = replace_checked(params, payload=replace_checked(params.payload, **payload))
    if args.scenario is not None:
        params = replace_checked(params, scenario=args.scenario)
    if args.sensor_noise == "none":
        params = replace_checked(params, sensors=SensorNoise.none())
    elif args.sensor_noise == "legacy":
        params = replace_checked(params, sensors=replace_checked(SensorNoise.legacy(),
                                                                 noise_scale=params.sensors.noise_scale))
    return params


def _run_bench(args) -> int:
    from sitl_stub.sim import run_bare_benchmark

    result = run_bare_benchmark(args.bench_duration_s, seed=args.seed)
    print(f"rtf {result['rtf']:.1f}x  ({result['sim_s']:.1f} s simulated in {result['wall_s']:.3f} s wall, "
          f"{result['physics_steps']} physics steps)")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return 0


def _run_replay(args, bind, remote) -> int:
    try:
        from sitl_stub.playback import play_until_signalled
    except ImportError as exc:
        print(f"error: --replay is not available in this build ({exc})", file=sys.stderr)
        return 1
    connect = args.connect or f"udpout:{remote[0]}:{remote[1]}"
    return play_until_signalled(args.replay, speed=args.speed, connect_url=connect, bind=f"{bind[0]}:{bind[1]}",
                                clock=args.replay_clock)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``sitl-stub`` console script; returns the exit code."""
    args = build_parser().parse_args(argv)
    level = logging.DEBUG if args.verbose else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    if args.command == "bench":
        return _run_bench(args)
    try:
        if not 0 <= args.instance <= 1000:
            raise UrlError(f"--instance {args.instance} is outside 0..1000")
        if args.replay is not None:
            bind, remote = _addresses(argparse.Namespace(**{**vars(args), "connect": None}))
            return _run_replay(args, bind, remote)
        bind, remote = _addresses(args)
        if args.cut_for_s and args.cut_at_s is None:
            raise UrlError("--cut-for-s needs --cut-at-s (when the cut starts)")
        from sitl_stub.autopilot import AutopilotOptions
        from sitl_stub.faults import FaultConfig
        from sitl_stub.server import ServerConfig, serve

        params = _stub_params(args)
        signing_key = read_key_file(args.signing_key) if args.signing_key is not None else b""
        config = ServerConfig(
            bind_host=bind[0], bind_port=bind[1], remote_host=remote[0], remote_port=remote[1],
            lockstep=args.lockstep, lockstep_idle_s=args.lockstep_idle_s, seed=args.seed,
            faults=FaultConfig(loss_prob=args.loss, latency_ms=args.latency_ms, jitter_ms=args.jitter_ms,
                               duplicate_prob=args.duplicate, cut_at_s=args.cut_at_s, cut_for_s=args.cut_for_s),
            tlog_path=args.tlog, truth_csv_path=args.truth_csv, duration_s=args.duration_s,
            signing_key=signing_key)
        options = AutopilotOptions(gripper_ack=args.gripper_ack)
    except (UrlError, ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        asyncio.run(serve(config, params, options))
    except OSError as exc:
        print(f"error: could not open UDP {bind[0]}:{bind[1]}: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:  # a setting the simulator refuses at start
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        pass
    return 0


def console() -> int:
    """The process's entry (``sitl-stub``, ``python -m sitl_stub``): :func:`main`, then SIGINT is
    ignored while the process exits. A stop request (SIGINT) that races the stub's own end (its
    ``--duration-s``) would otherwise arrive after the server has given its handler back and
    turn a clean exit into death by SIGINT."""
    code = main()
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread: nothing to protect
        pass
    return code


if __name__ == "__main__":
    raise SystemExit(console())
