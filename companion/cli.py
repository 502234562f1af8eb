"""``companion``: the command-line entry point of the companion-computer application.

Subcommands live in :mod:`companion.commands`, one module each, exposing
``register(subparsers)`` and ``run(args) -> int``. Heavy imports (torch, OpenCV,
scipy) happen inside ``run`` so that ``companion --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
import tempfile

from companion import __version__
from mavkit.cli_help import HelpFormatter

__all__ = ["main", "build_parser", "ensure_writable_caches"]

#: Subcommand modules, in the order ``--help`` lists them.
COMMANDS = ("demo", "fly", "predict", "boxes", "synthesize", "replay", "campaign", "keygen")

_LOG = logging.getLogger("companion")


def ensure_writable_caches() -> None:
    """Point numba's and matplotlib's caches at a temporary folder when the defaults are not writable.

    Both default to folders under ``$HOME``; on a board whose home is read-only the first
    prediction would fail. Also caps OpenCV's decoder at 50 megapixels for formats whose size
    :func:`companion.perception.camera.read_image_file` cannot read from the header.
    """
    os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(50_000_000))
    home = os.path.expanduser("~")
    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(home, ".cache")
    probe = cache if os.path.isdir(cache) else home

    def writable(path: str) -> bool:
        if not os.access(path, os.W_OK):
            return False
        try:
            with tempfile.TemporaryFile(dir=path):
                return True
        except OSError:
            return False

    if writable(probe):
        return
    tmp = os.path.join(tempfile.gettempdir(), f"image-dob-cache-{os.getuid() if hasattr(os, 'getuid') else 0}")
    os.makedirs(tmp, exist_ok=True)
    os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(tmp, "numba"))
    os.environ.setdefault("MPLCONFIGDIR", os.path.join(tmp, "matplotlib"))


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every available subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="companion",
        description=(
            "Image-based disturbance observer for warehouse delivery drones: flies a PX4 vehicle "
            "(or the bundled SITL stub) over MAVLink, predicts the box's disturbance from a photo, "
            "and rejects it with a conventional DOB plus a certified feed-forward correction."
        ),
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_SubParser)
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"companion.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"companion.commands.{name}":
                continue  # subcommand not part of this build
            raise
        module.register(sub)
    return parser


class _SubParser(argparse.ArgumentParser):
    """Subcommand parsers share :class:`HelpFormatter` whatever the subcommand asked for."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs["formatter_class"] = HelpFormatter
        super().__init__(*args, **kwargs)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the process exit code."""
    ensure_writable_caches()
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # report an unknown option with the subcommand's own usage, not the top level's
        sub = _subparser(parser, getattr(args, "command", None))
        (sub or parser).error(f"unrecognized arguments: {' '.join(extra)}")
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


def _subparser(parser: argparse.ArgumentParser, name: str | None) -> argparse.ArgumentParser | None:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction) and name in action.choices:
            return action.choices[name]
    return None


if __name__ == "__main__":
    raise SystemExit(main())
