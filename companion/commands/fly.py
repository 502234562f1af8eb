"""``companion fly``: fly the delivery mission against PX4 or the SITL stub."""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
import time
from pathlib import Path

from companion.idob import IDOB_MODES

__all__ = ["register", "run", "build_flight_options"]

_LOG = logging.getLogger(__name__)

MODES = ("none", "cdob", "cdob-paper", "cdob-vel", "cdob-acc", "hte", "indi", *IDOB_MODES)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "fly", help="fly the delivery mission (take off, grasp, carry, release, land)",
        description=(
            "Fly the warehouse delivery mission over MAVLink: take off to the hover point, grasp the "
            "box at --grasp-time-s, release it at --release-time-s, land and disarm. Writes "
            "DIR/flight.tlog, DIR/signals.csv, DIR/metrics.json, DIR/events.json and PNG figures."),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--connect", default="udpin://0.0.0.0:14540", metavar="URL",
                   help="MAVLink link: udpin://HOST:PORT (listen; PX4 SITL and sitl-stub speak first), "
                        "udpout:HOST:PORT, serial:/dev/ttyAMA0:921600")
    p.add_argument("--dob", choices=MODES, default="cdob",
                   help="disturbance compensation: none, conventional DOB (cdob: the best variant; "
                        "cdob-paper: plant inverse from height as in the paper; cdob-vel, cdob-acc), "
                        "PX4's hover-thrust stack (hte), vertical INDI (indi), or image-based DOB "
                        "(idob: the robust feed-forward, re-planned on the measured load's onset, time "
                        "scale, amplitude, release and a missed grasp; idob-scheduled: the plan on "
                        "schedule; both need --image or --camera)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="output folder (default ./runs/fly-<mode>-<timestamp>)")
    p.add_argument("--config", type=Path, default=None, metavar="TOML",
                   help="tables [pipeline] (control law, DOB, vehicle model) and [mission]")
    p.add_argument("--mass-kg", type=float, default=None, help="nominal vehicle mass for the controller (default 1.2)")
    p.add_argument("--hover-thrust", type=float, default=None, help="nominal hover thrust, 0..1 (default 0.5)")
    p.add_argument("--grasp-time-s", type=float, default=None, help="mission time of the grasp (default 5)")
    p.add_argument("--release-time-s", type=float, default=None, help="mission time of the release (default 15)")
    p.add_argument("--rate-hz", type=float, default=100.0, help="control / telemetry rate")
    pk = p.add_argument_group("scenario")
    pk.add_argument("--scenario", choices=("paper", "pickup"), default="paper",
                    help="paper: grasp and release on the clock (the paper's mission); pickup: hover over the box "
                         "on its shelf, grab, pull it up, carry it to the drop point, set it down or drop it, land "
                         "(settings: [pickup] in --config)")
    pk.add_argument("--lift-speed-m-s", type=float, default=None, metavar="V",
                    help="pickup: peak speed of the smooth (minimum-jerk) lift to the carry height, m/s (default 0.5)")
    pk.add_argument("--place-speed-m-s", type=float, default=None, metavar="V",
                    help="pickup: descent speed of the set-down (default 0.25)")
    pk.add_argument("--delivery", choices=("set_down", "drop"), default=None,
                    help="pickup: set the box down on the drop-off surface (default) or release it in hover")
    p.add_argument("--reconnect", choices=("hold", "land", "resume"), default="hold",
                   help="after a link loss: leave the autopilot's failsafe in charge (hold), command "
                        "AUTO.LAND (land), or re-enter offboard (resume, only with --allow-resume)")
    p.add_argument("--allow-resume", action="store_true", help="operator permission for --reconnect resume")
    p.add_argument("--timeout-s", type=float, default=300.0,
                   help="wall-clock limit of the flight; the wait for the heartbeat is at most min(15 s, this)")
    p.add_argument("--safe-action", choices=("hold", "land"), default="hold",
                   help="what SIGINT / SIGTERM request from the autopilot before the companion stops")
    p.add_argument("--max-sample-lateness-s", type=float, default=None, metavar="S",
                   help="answer telemetry decoded this much later than the link's fastest delivery (queued "
                        "behind a stall of this process) with the held setpoint instead of controlling with it "
                        "(default 0.1; 0: off; acts only while the vehicle's clock runs in real time)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                   help="MAVLink 2 signing key file (64 hex characters, mode 0600: refused if group or others "
                        "may read it; see 'companion keygen')")
    idob = p.add_argument_group("image-based DOB (--dob idob)")
    idob.add_argument("--image", action="append", default=[], metavar="PATH",
                      help="photo(s) of the box, or a folder of them (repeatable)")
    idob.add_argument("--camera", default=None, metavar="SPEC",
                      help="camera: V4L2 index (0), video file, RTSP/GStreamer URL")
    idob.add_argument("--weights", type=Path, default=None, metavar="DIR", help="checkpoint folder (default: shipped)")
    idob.add_argument("--min-confidence", type=float, default=None,
                      help="below this prediction confidence fly the conventional DOB")
    idob.add_argument("--force-class", type=int, default=None, metavar="K",
                      help="override the predicted weight class (misclassification studies)")
    idob.add_argument("--filter", choices=("causal", "lookahead"), default="lookahead",
                      help="learning filter used for the feed-forward (look-ahead is legitimate: the "
                           "predicted error is known before the flight)")
    idob.add_argument("--disturbance", choices=("dout", "lstm"), default="dout",
                      help="what the plan is synthesised against: the class's output-disturbance profile d_out, or "
                           "the LSTM's predicted input disturbance d_p (the paper's chain; it measured the same)")
    idob.add_argument("--plan-timeout-s", type=float, default=10.0, metavar="S",
                      help="wall-clock bound of the hover in which the photo is taken, the class predicted and the "
                           "filter synthesised; without a certified plan by then the conventional DOB flies")
    p.set_defaults(func=run)


def build_flight_options(args: argparse.Namespace, out_dir: Path):
    """FlightOptions from the parsed arguments (shared with ``companion demo``)."""
    from mavkit.config import from_mapping, read_toml
    from companion.control.pipeline import PipelineConfig
    from companion.flight import FlightOptions
    from companion.mavlink.session import ReconnectPolicy
    from companion.mission import MissionConfig

    from companion.pickup import PickupConfig

    pipeline_table, mission_table, pickup_table = {}, {}, {}
    if args.config is not None:
        data = read_toml(args.config, tables=("pipeline", "mission", "pickup"))
        pipeline_table, mission_table = data.get("pipeline", {}), data.get("mission", {})
        pickup_table = dict(data.get("pickup", {}))
    for flag, key in (("lift_speed_m_s", "lift_speed_m_s"), ("place_speed_m_s", "place_speed_m_s"),
                      ("delivery", "delivery")):
        if getattr(args, flag, None) is not None:
            pickup_table[key] = getattr(args, flag)
    from companion.control.pipeline import MODE_DOB
    from mavkit.config import to_mapping

    observer = "cdob" if args.dob in MODE_DOB else args.dob
    pipeline_table = {**pipeline_table, "observer": observer}
    if args.dob in MODE_DOB:  # the mode's DOB (plant input, Q), under the TOML's own [pipeline.dob] keys
        pipeline_table["dob"] = {**to_mapping(MODE_DOB[args.dob]), **pipeline_table.get("dob", {})}
    vehicle = dict(pipeline_table.get("vehicle", {}))
    if args.mass_kg is not None:
        vehicle["mass_kg"] = args.mass_kg
    if args.hover_thrust is not None:
        vehicle["hover_thrust_norm"] = args.hover_thrust
    if vehicle:
        pipeline_table["vehicle"] = vehicle
    if args.grasp_time_s is not None:
        mission_table["grasp_time_s"] = args.grasp_time_s
    if args.release_time_s is not None:
        mission_table["release_time_s"] = args.release_time_s
    pipeline = from_mapping(PipelineConfig, pipeline_table)
    mission = from_mapping(MissionConfig, mission_table)
    pickup = from_mapping(PickupConfig, pickup_table)
    reconnect = ReconnectPolicy(action=args.reconnect, operator_allows_resume=args.allow_resume)
    extra = {}
    if getattr(args, "plan_timeout_s", None) is not None:
        extra["plan_timeout_s"] = args.plan_timeout_s
    if getattr(args, "max_sample_lateness_s", None) is not None:
        extra["max_sample_lateness_s"] = args.max_sample_lateness_s
    if getattr(args, "safe_action", None) is not None:
        extra["safe_action"] = args.safe_action
    if getattr(args, "signing_key", None) is not None:
        from mavkit.signing import read_key_file

        extra["signing_key"] = read_key_file(args.signing_key)
    timeout_s = args.timeout_s
    return FlightOptions(connect_url=args.connect, mode=args.dob, pipeline=pipeline, mission=mission,
                         control_rate_hz=args.rate_hz, reconnect=reconnect,
                         tlog_path=str(out_dir / "flight.tlog"), wall_timeout_s=timeout_s,
                         connect_timeout_s=min(15.0, timeout_s) if timeout_s > 0 else 15.0,
                         scenario=getattr(args, "scenario", "paper"), pickup=pickup, **extra)


def run(args: argparse.Namespace) -> int:
    from mavkit.config import ConfigError
    from companion.flight import fly, write_flight_outputs
    from companion.mavlink.session import ConnectTimeout
    from companion.outputs import (OutputError, OutputFolder, expected_output_bytes, signals_deferred,
                                  write_progress)
    from mavkit.url import UrlError, parse_url

    try:
        parse_url(args.connect)
    except UrlError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.dob in IDOB_MODES and not args.image and args.camera is None:
        print(f"error: --dob {args.dob} needs --image PATH or --camera SPEC (the photo of the box)", file=sys.stderr)
        return 2
    if not args.timeout_s > 0:
        print(f"error: --timeout-s must be > 0 s, got {args.timeout_s:g}", file=sys.stderr)
        return 2
    out_dir = args.out or Path("runs") / f"fly-{args.dob}-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        options = build_flight_options(args, out_dir)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    # before arming (before even connecting): can the folder hold what this flight writes?
    folder = OutputFolder(out_dir)
    flight_s = options.mission.land_time_s + options.plan_timeout_s + 10.0  # arming, take-off lead, landing
    try:
        folder.prepare(expected_output_bytes(flight_s, options.control_rate_hz, figures=not args.no_figures))
    except OutputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    capture = None
    certificate = None
    worker = None
    if args.dob in IDOB_MODES:
        from companion.idob import ImageFeedforwardError, prepare_image_dob

        print("starting the planner process (torch, checkpoints)...", file=sys.stderr, flush=True)
        try:
            capture, certificate, worker = prepare_image_dob(args, options)
        except ImageFeedforwardError as exc:
            folder.release_reserve()
            print(f"error: {exc}", file=sys.stderr)
            return 1
    print(f"waiting for PX4 heartbeat on {args.connect} (up to {options.connect_timeout_s:g} s)...",
          file=sys.stderr, flush=True)
    try:
        result = asyncio.run(fly(options, capture=capture, handle_signals=True,
                                 progress=lambda r: write_progress(folder, r)))
    except ConnectTimeout as exc:
        folder.release_reserve()
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        if worker is not None:
            worker.close()
    if certificate is not None:  # the capture's prediction and the learning filter's certificate
        summary = certificate() or {}
        result.metrics["image_dob"] = {k: v for k, v in summary.items() if k != "certificate"}
        result.metrics["certificate"] = summary.get("certificate")
    with signals_deferred():
        write_flight_outputs(result, folder, figures=not args.no_figures, title=f"companion fly --dob {args.dob}")
    m = result.metrics
    said = result.reason if result.reason.startswith(m["reason"]) else f"{m['reason']}: {result.reason}"
    if m.get("scenario") == "pickup":
        print(f"{args.dob}: pickup {m['outcome']}; final phase {result.phase} ({said.rstrip(': ')}); "
              f"crashed={m['crashed']} "
              f"pickup_duration={m['pickup_duration_s']:.2f} s total_peak_pickup={m['total_peak_pickup_m']:.4f} m "
              f"total_peak_place={m['total_peak_place_m']:.4f} m saturated={m['saturated_s']:.2f} s "
              f"touchdown: {m['touchdown_detected'] or '-'} -> {out_dir}")
        return result.exit_code
    print(f"{args.dob}: final phase {result.phase} ({said.rstrip(': ')}); "
          f"crashed={m['crashed']} grasped={m['grasped']} delivered={m['delivered']} min_z={m['min_z_m']:.3f} m "
          f"peak_err_grasp={m['peak_err_grasp_m']:.4f} m peak_err_release={m['peak_err_release_m']:.4f} m "
          f"rms_err={m['rms_err_m']:.4f} m plan: {m['plan']['outcome']} -> {out_dir}")
    if m.get("box_attached") and not m.get("delivered"):
        print("WARNING: the box is still attached to the vehicle (grabbed, never released)")
    if m.get("tlog_error"):
        print(f"WARNING: flight.tlog stopped during the flight: {m['tlog_error']} (the flight went on)")
    if folder.errors:
        moved = f"; {', '.join(folder.moved)} written instead to {folder.fallback}" if folder.moved else ""
        print(f"WARNING: {out_dir} could not take every output ({'; '.join(folder.errors)}){moved}")
    return result.exit_code
