"""``companion boxes``: render labelled warehouse box photos to a directory.

Writes ``N`` images (balanced over the weight classes k = 1..5) and ``DIR/labels.csv`` with the
columns ``file,class,mass_kg,true_mass_kg,label,declared_mass_kg,mislabelled``. A fraction of the
boxes (``--label-fraction``) carries a printed shipping label whose QR code holds a parcel id and
the declared mass in grams; a fraction of those (``--mislabel-fraction``) declares a wrong weight.
The same ``--seed`` always writes the same pictures; they are the images the CNN is trained and
tested on (``models.training.boxes.render_box``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``boxes`` subcommand."""
    p = subparsers.add_parser("boxes", help="render labelled box photos (images + labels.csv)",
                              description=__doc__.split("\n\n")[0].split(": ", 1)[1] + " " + __doc__.split("\n\n")[1],
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory (created)")
    p.add_argument("--n", type=int, default=100, help="number of images")
    p.add_argument("--seed", type=int, default=0, help="set seed")
    p.add_argument("--strength", default="default",
                   help="nuisance strength: none, mild, default, strongest, or a number in [0, 1]")
    p.add_argument("--format", choices=("jpg", "png"), default="jpg", help="image file format")
    p.add_argument("--size", default="320x240", metavar="WxH", help="image size in pixels")
    p.add_argument("--label-fraction", type=float, default=0.8,
                   help="fraction of boxes carrying a printed shipping label (QR: parcel id, declared grams)")
    p.add_argument("--mislabel-fraction", type=float, default=0.0,
                   help="fraction of labels declaring a wrong weight (another class's)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``companion boxes``; returns the exit code."""
    from functools import partial

    from tqdm import tqdm

    from models.training.boxes import nuisance_strength, write_dataset

    try:
        strength = nuisance_strength(args.strength)
        w, h = (int(v) for v in str(args.size).lower().split("x"))
    except ValueError as exc:
        msg = str(exc) if "nuisance" in str(exc) else f"--size must look like 320x240, got {args.size!r}"
        print(f"error: {msg}", file=sys.stderr)
        return 2
    if args.n < 1:
        print(f"error: --n must be >= 1, got {args.n}", file=sys.stderr)
        return 2
    for flag, v in (("--label-fraction", args.label_fraction), ("--mislabel-fraction", args.mislabel_fraction)):
        if not 0.0 <= v <= 1.0:
            print(f"error: {flag} must be in [0, 1], got {v}", file=sys.stderr)
            return 2
    if not (32 <= w <= 4096 and 32 <= h <= 4096):
        print(f"error: --size must be within 32..4096 per side, got {args.size}", file=sys.stderr)
        return 2
    try:
        csv_path = write_dataset(args.out, args.n, args.seed, nuisance=strength, fmt=args.format, size_px=(w, h),
                                 label_fraction=args.label_fraction, mislabel_fraction=args.mislabel_fraction,
                                 progress=partial(tqdm, desc="render boxes", unit="img", file=sys.stderr))
    except OSError as exc:
        print(f"error: {exc.strerror or exc}: {getattr(exc, 'filename', '') or args.out}", file=sys.stderr)
        return 1
    print(f"wrote {args.n} images and {csv_path}")
    return 0
