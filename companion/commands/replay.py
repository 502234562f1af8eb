"""``companion replay LOG --out DIR``: recorded flights through the flight estimators."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

__all__ = ["register", "run"]

_LOG = logging.getLogger(__name__)


def _estimators(text: str) -> tuple[str, ...]:
    from companion.replay.run import ESTIMATORS

    names = tuple(n.strip().lower() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in ESTIMATORS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown estimator(s) {', '.join(bad) or '(none)'}; "
                                         f"choose from {', '.join(ESTIMATORS)}")
    return names


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive finite number")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``replay`` subcommand."""
    p = subparsers.add_parser(
        "replay",
        help="replay a .tlog, .ulg or `companion fly` folder through the flight estimators",
        description=(
            "Read a recorded flight (MAVLink .tlog from any autopilot, PX4 .ulg, or a `companion fly` "
            "output folder), find its airborne segments from the armed and landed state, and run the "
            "same estimators as live flight on the log's own clock: the conventional DOB (cdob, "
            "expressed as hover thrust) and the PX4-style hover-thrust estimator (hte). Writes "
            "DIR/replay.json and PNG plots, and prints a short summary."
        ),
    )
    p.add_argument("log", type=Path, help="the .tlog / .ulg file, or a `companion fly` output folder")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder (created)")
    p.add_argument("--mass-kg", type=_positive, default=None,
                   help="vehicle mass; when given the disturbance is also reported in newtons")
    p.add_argument("--hover-thrust", type=_positive, default=None, metavar="NORM",
                   help="hover-thrust parameter of the thrust model, 0..1 (default: the log's MPC_THR_HOVER, else 0.5)")
    p.add_argument("--estimators", type=_estimators, default=("cdob", "hte"),
                   help="comma-separated subset of cdob,hte (default both)")
    p.add_argument("--config", type=Path, default=None, metavar="TOML",
                   help="the flight's configuration (the [pipeline] table, as for `companion fly --config`); "
                        "default: DIR/pipeline.json of a flight folder, else the flight defaults")
    p.add_argument("--smooth-hz", type=float, default=None,
                   help="zero-phase low pass applied offline to the DOB's hover-thrust estimate, Hz "
                        "(0: off; default companion.replay.run.SMOOTH_HZ, 0.75)")
    p.add_argument("--min-airborne-s", type=float, default=2.0,
                   help="shortest armed-and-in-air span accepted as a flight (default 2 s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the replay; 0 on success (also when the log holds no airborne data), 1 on a bad log."""
    from mavkit.config import ConfigError
    from companion.replay.logdata import ReplayError
    from companion.replay.run import ReplayOptions, replay_log, summary_text, write_report
    from companion.replay.segments import SegmentParams

    from mavkit.config import from_mapping
    from companion.control.pipeline import PipelineConfig

    try:
        config = PipelineConfig()
        if args.config is not None:
            import tomllib

            try:
                data = tomllib.loads(args.config.read_text())
            except OSError as exc:
                raise ConfigError(f"cannot read {args.config}: {exc.strerror or exc}") from None
            except tomllib.TOMLDecodeError as exc:
                raise ConfigError(f"{args.config}: not valid TOML ({exc})") from None
            config = from_mapping(PipelineConfig, data.get("pipeline", {}))
        options = ReplayOptions(mass_kg=args.mass_kg, hover_thrust_norm=args.hover_thrust,
                                estimators=tuple(args.estimators),
                                smooth_hz=ReplayOptions.smooth_hz if args.smooth_hz is None else args.smooth_hz,
                                segments=SegmentParams(min_duration_s=args.min_airborne_s), config=config)
    except (ValueError, ConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        result = replay_log(args.log, options)
        paths = write_report(result, args.out)
    except ReplayError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(summary_text(result))
    print(f"wrote {', '.join(str(p) for p in paths)}")
    return 0
