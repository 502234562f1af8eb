"""``companion demo``: the paper's scenario on the bundled stub, every mode side by side.

For each seed the demo starts the stub (lockstep, seeded, default sensor noise) as its own
process per flight and flies the delivery mission over UDP:

* ``none``, ``cdob``, ``hte``: no compensation, the conventional DOB, PX4's hover-thrust estimator;
* ``idob``: the image-based DOB, from a photo of the stub's true box rendered for the demo;
* ``idob-causal``: the same with the causal learning filter (``idob`` flies the look-ahead one, which
  is legitimate because ``e_p`` is known before the flight);
* ``idob-misclassified``: ``idob`` with the class forced one class off;
* a no-box run for ``none``, ``cdob`` and ``hte`` (``idob`` without a box is ``cdob``'s), so that the
  box-induced error ``|e_z(t) - e_z_nobox(t)|`` separates the box from the take-off transient.

Writes ``DIR/report.md``, ``DIR/metrics.json``, the paper's figures as PNG and each flight's own
folder; prints the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from pathlib import Path

__all__ = ["register", "run"]

_LOG = logging.getLogger(__name__)


def register(subparsers: argparse._SubParsersAction) -> None:
    from lab.modes import DEMO_MODES

    p = subparsers.add_parser(
        "demo", help="the paper's three cases (and PX4's estimator) on the bundled stub",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="output folder (default ./runs/<timestamp>)")
    p.add_argument("--seeds", default="1", metavar="LIST", help="comma-separated stub seeds (default 1)")
    p.add_argument("--box-mass-kg", type=float, default=0.5, help="true mass of the stub's box (default 0.5 = class 5)")
    p.add_argument("--sensor-noise", choices=("default", "none"), default="default", help="stub estimate noise")
    p.add_argument("--vehicle-mass-scale", type=float, default=1.0,
                   help="true vehicle mass / the companion's nominal 1.2 kg (e.g. 1.2 for 20%% heavier)")
    p.add_argument("--filter", choices=("causal", "lookahead"), default="lookahead",
                   help="learning filter of the idob runs (idob-causal always flies the causal one)")
    p.add_argument("--modes", default=",".join(DEMO_MODES), metavar="LIST",
                   help=f"comma-separated runs per seed, from: {', '.join(DEMO_MODES)} (default all)")
    p.add_argument("--jobs", type=int, default=2, help="flights flown at once (default 2)")
    p.add_argument("--scenario", choices=("paper", "pickup", "both"), default="both",
                   help="paper: the paper's clock-driven grasp and release (DIR/report.md); pickup: the box taken "
                        "off its shelf by each mode's own pull, carried and set down (cdob, hte, indi, idob of "
                        "--modes; DIR/pickup/report.md); both (default)")
    p.add_argument("--weights", type=Path, default=None, metavar="DIR", help="checkpoint folder (default: shipped)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                   help="sign every flight's link with this MAVLink 2 key file (see 'companion keygen')")
    p.set_defaults(func=run)


def _parse_seeds(text: str) -> tuple[int, ...]:
    try:
        seeds = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise ValueError(f"--seeds must be comma-separated integers, got {text!r}") from None
    if not seeds:
        raise ValueError("--seeds is empty")
    return seeds


def run(args: argparse.Namespace) -> int:
    try:
        from lab.demo import DemoSettings, run_demo
        from mavkit.signing import read_key_file

        if args.signing_key is not None:
            read_key_file(args.signing_key)  # a bad key file: one-line error before any flight

        settings = DemoSettings(
            out_dir=args.out or Path("runs") / time.strftime("%Y%m%d-%H%M%S"),
            seeds=_parse_seeds(args.seeds), box_mass_kg=args.box_mass_kg, sensor_noise=args.sensor_noise,
            vehicle_mass_scale=args.vehicle_mass_scale, filter_kind=args.filter,
            modes=tuple(m.strip() for m in args.modes.split(",") if m.strip()), jobs=args.jobs,
            weights=args.weights, figures=not args.no_figures, signing_key_file=args.signing_key,
            scenario=args.scenario,
            progress=lambda text: print(f"demo: {text}", file=sys.stderr, flush=True))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    summary = run_demo(settings)
    print(summary["table"])
    reports = [settings.out_dir / part / "report.md" for part in
               {"paper": ("",), "pickup": ("pickup",), "both": ("", "pickup")}[settings.scenario]]
    print(f"\nwrote {', '.join(str(r) for r in reports)} (with metrics.json and figures beside each) "
          f"in {time.perf_counter() - summary['t0']:.1f} s")
    return 0 if summary["ok"] else 1
