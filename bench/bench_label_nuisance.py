"""Which nuisance component stops the label reader at the strongest nuisance (a diagnosis).

Renders the same labelled tuning photos (seed :data:`TUNING_SEED`, below 1000: never a held-out
set) at one nuisance level with every component on, then with each component of
:data:`models.training.boxes.NUISANCE_COMPONENTS` switched off in turn (its random numbers still
drawn, so the rest of each photo is the same), and with all of them off; each photo gets the JPEG
round trip ``companion boxes`` gives it. Reports the share of labels read (95 % Wilson interval,
``[k/n]``), and how many the reader misread (decoded to another payload: must be 0).

Usage::

    python -m bench.run label_nuisance                   # the rows (150 photos; --quick: 30)
    python -m bench.bench_label_nuisance                 # 150 photos, strongest nuisance
    python -m bench.bench_label_nuisance --n 150 --level default --json bench/results/label_nuisance.json
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any, Iterable

import cv2

from bench.bench_label import RESULTS, wilson
from bench.common import Row

log = logging.getLogger(__name__)

NAME = "label_nuisance"

#: Seed of the tuning photos (below 1000: tuning seeds, never a held-out set).
TUNING_SEED = 807


def read_rate(n: int, seed: int, level: str, off: Iterable[str] = (), reader_config: Any = None) -> dict[str, Any]:
    """Labels read of ``n`` labelled photos (all labelled, true mass) with the components ``off`` switched off.

    Returns
    -------
    dict
        ``read``, ``misread``, ``n``, the rate and its 95 % Wilson interval, and the reads per
        reader attempt.
    """
    from companion.perception.label import read_label
    from models.training.boxes import dataset_classes, image_seed, parcel_label, render_box

    off_set = frozenset(off)
    classes = dataset_classes(n, seed)
    read = misread = 0
    attempts: dict[str, int] = {}
    for i in range(n):
        k = int(classes[i])
        _, label, _ = parcel_label(seed, i, k, label_fraction=1.0)
        img = render_box(k, image_seed(seed, i), nuisance=level, label=label, nuisance_off=off_set)
        ok, jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
        if not ok:  # pragma: no cover - OpenCV always encodes a valid uint8 image
            raise RuntimeError("JPEG encoding failed")
        got = read_label(cv2.imdecode(jpeg, cv2.IMREAD_UNCHANGED), reader_config)
        if got is None:
            continue
        if got.text != label.payload:
            misread += 1
            continue
        read += 1
        attempts[got.attempt] = attempts.get(got.attempt, 0) + 1
    lo, hi = wilson(read, n)
    return {"off": sorted(off_set), "n": n, "read": read, "misread": misread, "rate": read / n, "ci95": [lo, hi],
            "attempts": attempts}


def diagnose(n: int, seed: int, level: str, reader_config: Any = None) -> list[dict[str, Any]]:
    """:func:`read_rate` with everything on, each component off in turn, and everything off."""
    from models.training.boxes import NUISANCE_COMPONENTS

    configs: list[tuple[str, ...]] = [()] + [(c,) for c in NUISANCE_COMPONENTS] + [NUISANCE_COMPONENTS]
    out = []
    for off in configs:
        row = read_rate(n, seed, level, off, reader_config)
        log.info("off %s: %d/%d read, %d misread", ",".join(off) or "-", row["read"], n, row["misread"])
        out.append(row)
    return out


def table(rows: list[dict[str, Any]]) -> str:
    """Markdown table of :func:`diagnose`'s rows."""
    from models.training.boxes import NUISANCE_COMPONENTS

    lines = ["| switched off | label read | change (points) | misread |", "|---|---|---|---|"]
    base = rows[0]["rate"]
    for r in rows:
        name = ("nothing (all on)" if not r["off"] else
                "all" if len(r["off"]) == len(NUISANCE_COMPONENTS) else ", ".join(r["off"]))
        lo, hi = r["ci95"]
        lines.append(f"| {name} | {100 * r['rate']:.1f} ({100 * lo:.1f}-{100 * hi:.1f}) [{r['read']}/{r['n']}] | "
                     f"{100 * (r['rate'] - base):+.1f} | {r['misread']} |")
    return "\n".join(lines)


def run(quick: bool) -> list[Row]:
    """``bench.run``'s rows: labels read at the strongest nuisance, every component on, each off
    in turn and all off (``quick``: 30 photos, else 150), and the misreads (must be 0)."""
    cv2.setNumThreads(1)
    rows = diagnose(30 if quick else 150, TUNING_SEED, "strongest")
    out = []
    for r in rows:
        name = ", ".join(r["off"]) if 0 < len(r["off"]) < 3 else ("none" if not r["off"] else "all")
        out.append(Row(NAME, f"strongest, off: {name}: label read", 100 * r["rate"], "%"))
    misread = sum(r["misread"] for r in rows)
    out.append(Row(NAME, "misread labels, all configurations", float(misread), "photos", "== 0", misread == 0))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_label_nuisance", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=150, help="labelled photos per configuration (default 150)")
    parser.add_argument("--seed", type=int, default=TUNING_SEED, help=f"photo set seed (default {TUNING_SEED})")
    parser.add_argument("--level", default="strongest", help="nuisance level (default strongest)")
    parser.add_argument("--json", type=Path, default=RESULTS / "label_nuisance.json", help="detail JSON output")
    args = parser.parse_args(argv)
    if args.n < 1:
        parser.error(f"--n must be >= 1, got {args.n}")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cv2.setNumThreads(1)
    rows = diagnose(args.n, args.seed, args.level)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"seed": args.seed, "level": args.level, "rows": rows}, indent=1))
    log.info("%s", table(rows))
    return 0 if all(r["misread"] == 0 for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
