"""``companion keygen FILE``: write a new MAVLink 2 signing key (64 hex characters, mode 0600)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "keygen", help="write a new MAVLink 2 signing key file",
        description="Write a random 32-byte MAVLink 2 signing secret to FILE as 64 hex characters, mode "
                    "0600. Refuses to overwrite. Give the same FILE to 'sitl-stub --signing-key' and "
                    "'companion fly --signing-key' (or 'companion demo --signing-key').")
    p.add_argument("file", type=Path, metavar="FILE", help="key file to create")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mavkit.signing import SigningKeyError, write_key_file

    try:
        path = write_key_file(args.file)
    except SigningKeyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote signing key {path} (mode 0600)")
    return 0
