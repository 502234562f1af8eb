"""``companion campaign``: Monte Carlo over seeded worlds, every mode flown in-process.

For each sample a world is drawn from the distribution file (``--world``, default the shipped
``warehouse``: box class and true mass, gripper delays, load transient and shape incl. an
elastic strap, missed grasps, airframe mismatch, sensor-noise scale, a vertical gust), the box's
photo is rendered from the true class and classified by the shipped CNN, and each mode is flown
in that world with its no-box run. Modes: the pipeline's feedback loops (``cdob``, ``cdob-paper``,
``hte``, ``indi``...) and the image-based ones, flown on cdob's loop: ``idob`` (the robust
feed-forward), ``idob-scheduled`` (the plan on schedule), ``idob-causal`` (the causal plan on
schedule) and ``idob-lstm`` (``idob`` with the plan synthesised against the LSTM's predicted input
disturbance d_p instead of the output-disturbance profile d_out: what the LSTM adds is
``idob-lstm`` against ``idob``). Writes
``DIR/campaign.json`` and ``DIR/report.md`` with figures. ``--replay-sample DIR I`` flies sample I
of a finished campaign again and writes its signals. Engines: ``local`` (a process pool, one
worker per core) or ``ray`` (``--ray-address`` joins a cluster started with ``ray start --head``).
Ctrl-C keeps the finished flights.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("campaign", help="Monte Carlo campaign over seeded worlds (in-process flights)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="output folder (required unless replaying)")
    p.add_argument("--n", type=int, default=40, help="samples (worlds) (default 40)")
    p.add_argument("--seed", type=int, default=0, help="campaign seed (default 0)")
    p.add_argument("--modes", default="cdob,idob", help="comma-separated modes, e.g. "
                   "cdob,idob,idob-scheduled,idob-causal,idob-lstm (default cdob,idob)")
    p.add_argument("--world", type=Path, default=None, metavar="FILE",
                   help="world distribution TOML, or a shipped world: warehouse (the default), matched "
                        "(the world the companion's models assume), pickup (the box on its shelf, taken by the "
                        "drone's pull; lab/pickup.py) or heavy (pickup on an airframe with 10-25 %% thrust margin)")
    p.add_argument("--lift-speeds", default="0.5", metavar="V,V,...",
                   help="pickup worlds: fly every mode at each of these peak lift speeds, m/s (e.g. 0.25,0.5,1.0); "
                        "writes the pareto table and figure")
    p.add_argument("--workers", type=int, default=None, help="parallel workers (default: one per core)")
    p.add_argument("--engine", choices=("local", "ray"), default="local", help="local process pool or Ray")
    p.add_argument("--ray-address", default=None, metavar="ADDR", help="join this Ray cluster (default: local Ray)")
    p.add_argument("--weights", type=Path, default=None, metavar="DIR", help="checkpoint folder (default: shipped)")
    p.add_argument("--config", type=Path, default=None, metavar="TOML",
                   help="table [pipeline]: the base of every mode's configuration, e.g. [pipeline.robust] "
                        "min_snr = 3 (each mode still sets its observer and, for the DOB modes, its DOB)")
    p.add_argument("--plan-cache", type=Path, default=None, metavar="DIR",
                   help="keep plans here between campaigns (default $COMPANION_CACHE_DIR/plans, else "
                        "$XDG_CACHE_HOME/companion/plans, else ~/.cache/companion/plans); a plan is reused only "
                        "for the same checkpoints, code, configuration and library versions")
    p.add_argument("--no-plan-cache", action="store_true", help="synthesise every plan, read and write no cache")
    p.add_argument("--label-fraction", type=float, default=0.0,
                   help="fraction of boxes carrying a printed shipping label (read first; plans for its mass)")
    p.add_argument("--mislabel-fraction", type=float, default=0.0,
                   help="fraction of labels declaring a wrong weight (another class's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-figures", action="store_true", help="no PNG figures")
    p.add_argument("--replay-sample", nargs=2, metavar=("DIR", "I"), default=None,
                   help="fly sample I of the campaign in DIR again (hover or pickup campaign) and write its signals")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from lab.engines import EngineError
    from lab.world import WorldError

    try:
        if args.replay_sample:
            from lab.campaign import replay_sample
            from lab.pickup_campaign import is_pickup_campaign, replay_pickup_sample

            run_dir, text = args.replay_sample
            try:
                index = int(text)
            except ValueError:
                raise ValueError(f"--replay-sample: I must be an integer, got {text!r}") from None
            replay = replay_pickup_sample if is_pickup_campaign(Path(run_dir)) else replay_sample
            folder = replay(Path(run_dir), index, weights=args.weights)
            print(f"wrote {folder}")
            return 0
        if args.out is None:
            raise ValueError("--out DIR is required")
        if args.engine == "local":
            from lab.engines import start_worker_server

            start_worker_server()  # the workers' code loads while this process imports and sets up
        from lab.campaign import CampaignSettings, run_campaign
        from lab.pickup import is_pickup_world
        from lab.world import resolve_world

        world_path = resolve_world(args.world)
        if is_pickup_world(world_path):
            return _run_pickup(args, world_path)

        pipeline = None
        if args.config is not None:
            from companion.control.settings import PipelineConfig
            from mavkit.config import from_mapping, read_toml

            table = read_toml(args.config, tables=("pipeline",)).get("pipeline", {})
            try:
                pipeline = from_mapping(PipelineConfig, table)
            except ValueError as exc:
                raise ValueError(f"{args.config}: {exc}") from None
        settings = CampaignSettings(pipeline=pipeline, out_dir=args.out, n=args.n, seed=args.seed,
                                    modes=tuple(m.strip() for m in args.modes.split(",") if m.strip()),
                                    world_path=args.world, workers=args.workers, engine=args.engine,
                                    ray_address=args.ray_address, weights=args.weights,
                                    progress=not args.no_progress, figures=not args.no_figures,
                                    plan_cache=not args.no_plan_cache, plan_cache_dir=args.plan_cache,
                                    label_fraction=args.label_fraction, mislabel_fraction=args.mislabel_fraction)
        doc = run_campaign(settings)
    except (ValueError, WorldError, EngineError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for mode, s in doc["summary"].items():
        b = s["box_induced_peak_m"]
        p = doc["paired"].get(mode, {})
        print(f"{mode:12s} n={s['n']:4d} crash={s['crash_rate']:.3f} box-induced median={1000 * (b['median'] or 0):.2f} mm "
              f"p90={1000 * (b['p90'] or 0):.2f} mm  ratio median={p.get('ratio_median', float('nan')):.3f} "
              f"worse={p.get('worse_fraction', float('nan')):.3f}")
    h2h = doc.get("lstm_contribution")
    if h2h:
        print(f"{h2h['mode']} / {h2h['other']} (what the LSTM adds) n={h2h['n']}: "
              f"ratio median={h2h['ratio_median']:.4f} p10={h2h['ratio_p10']:.4f} p90={h2h['ratio_p90']:.4f} "
              f"median diff={1000 * h2h['diff_median_m']:.3f} mm")
    print(f"{len(doc['flights'])} flights in {doc['elapsed_s']:.1f} s ({doc['flights_per_s']:.1f} flights/s); "
          f"wrote {args.out / 'campaign.json'} and {args.out / 'report.md'}")
    return 0 if not doc["settings"]["interrupted"] else 130


def _run_pickup(args: argparse.Namespace, world_path: Path) -> int:
    """``companion campaign`` over a pickup world (lab.pickup_campaign)."""
    from lab.pickup_campaign import run_pickup_campaign

    try:
        speeds = tuple(float(v) for v in args.lift_speeds.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"--lift-speeds: expected comma-separated numbers, got {args.lift_speeds!r}") from None
    modes = tuple(m.strip() for m in args.modes.split(",") if m.strip())
    doc = run_pickup_campaign(out_dir=args.out, world_path=world_path, n=args.n, seed=args.seed, modes=modes,
                              lift_speeds=speeds, workers=args.workers, weights=args.weights,
                              figures=not args.no_figures, plan_cache=not args.no_plan_cache,
                              plan_cache_dir=args.plan_cache, label_fraction=args.label_fraction,
                              mislabel_fraction=args.mislabel_fraction)
    for key, s in doc["summary"].items():
        o = s["outcomes"]
        tp, bi = s["total_peak_pickup_m"], s["box_induced_peak_m"]
        print(f"{key:14s} n={s['n']:3d} delivered={o['delivered']['k']} snag={o['snag']['k']} missed={o['missed']['k']} "
              f"refused={o['refused']['k']} crashed={o['crashed']['k']} aborted={o['aborted']['k']} "
              f"total pickup peak median={1000 * (tp['median'] or 0):.1f} mm p90={1000 * (tp['p90'] or 0):.1f} mm "
              f"box-induced median={1000 * (bi['median'] or 0):.1f} mm "
              f"pickup time median={s['pickup_duration_s']['median'] or float('nan'):.2f} s")
    for key, row in doc.get("label_checks", {}).items():
        cells = []
        for cat in ("more_than_one_class_off", "one_class_off", "true"):
            r = row[cat]["refused"]
            early = row[cat].get("refused_before_lift_off", {}).get("k", 0)
            snags = row[cat].get("snags", {"n": 0, "refused": 0})
            cells.append(f"{cat}: refused {r['k']}/{r['n']} ({early} before lift-off; snags {snags['refused']}/"
                         f"{snags['n']}; not checked {row[cat]['not_checked']}, crashed {row[cat]['crashed']})")
        print(f"{key:14s} labels read={row['labels_read']} (missed grasps {row['jaws_empty']['n']}) " + "; ".join(cells))
    print(f"wrote {args.out / 'campaign.json'} and {args.out / 'report.md'}")
    return 0
