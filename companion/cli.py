"""``companion``: the command-line entry point of the companion-computer application.

Subcommands live in :mod:`companion.commands`, one module each, exposing
``register(subparsers)`` and ``run(args) -> int``. Heavy imports (torch, OpenCV,
python-control) happen inside ``run`` so that ``companion --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from companion import __version__

__all__ = ["main", "build_parser"]

#: Subcommand modules, in the order ``--help`` lists them.
COMMANDS = ("demo", "fly", "predict", "boxes", "synthesize", "replay")

_LOG = logging.getLogger("companion")


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every available subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="companion",
        description=(
            "Image-based disturbance observer for warehouse delivery drones: flies a PX4 vehicle "
            "(or the bundled SITL stub) over MAVLink, predicts the box's disturbance from a photo, "
            "and rejects it with a conventional DOB plus a certified feed-forward correction."
        ),
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"companion.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"companion.commands.{name}":
                continue  # subcommand not part of this build
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # last line of defence: one clear line, never a traceback
        _LOG.debug("unhandled error", exc_info=True)
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
