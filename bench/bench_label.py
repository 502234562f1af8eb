"""Weight from the parcel's label: speed per 320x240 photo, and the accuracy of label, CNN and both.

Speed: ``companion predict``'s path (:class:`companion.perception.weight.WeightReader`: decode a
JPEG, read the label, classify with the NumPy CNN, ``d_out`` of the mass flown) on rendered
320 x 240 photos at the default nuisance, 0.8 of them labelled; median over the photos. A fresh
process checks that this path never imports PyTorch.

Accuracy (held-out photos, seed :data:`ACCURACY_SEED` + level: fresh seeds, never used while
tuning), per nuisance level, 0.8 of the boxes labelled with their true mass (to the gram; the true
mass is the class's within +-0.045 kg), 320 x 240 (and 640 x 480 at two levels):

* label read: labelled boxes whose label was decoded (and misread: decoded to another payload);
* mass within 2 %: boxes with a read label whose ``mass_kg`` is within 2 % of the true mass;
* mass error: median ``|mass_kg - true|`` of the boxes whose weight came from the label, and of
  those whose weight came from the CNN's class;
* CNN right: the CNN's class, all boxes (and the labelled ones alone);
* combined right: the class of the ``mass_kg`` reported (label, else CNN), all boxes;
* wrong flown: a feed-forward flown (not ``fallback``) for a mass of the wrong class;
* fallback: boxes flown without a feed-forward (``weight_source == "fallback"``).

The pull's label check (:func:`companion.perception.label.label_consistent`) on the pickup
world's parcels (class 1-5, true mass the class's +-0.05 kg, every label wrong: another class's
mass), the pull's measured mass modelled as ``true x (model / true airframe mass) + noise``
with the airframe mass spread of the pickup world (+-5 %) and Gaussian noise of 0.01, 0.02 and
0.05 kg: a model of the measurement, not a flight.

Rates carry 95 % Wilson intervals in ``bench/results/label_accuracy.json`` (a run artefact).

Usage::

    python -m bench.run label               # speed and accuracy rows (300 photos per level)
    python -m bench.bench_label --n 300     # the same, standalone, with the accuracy table
    python -m bench.bench_label --seed 131000 --json bench/results/label_accuracy_131000.json  # a second fresh set
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bench.common import Row, print_table, write_json

NAME = "label"
#: Seeds of the held-out accuracy photos (one set per nuisance level: seed + index of the level).
ACCURACY_SEED = 126_000
LEVELS = ("none", "mild", "default", "strongest")
SPEED_SEED = 126_100
#: Seed of the pull-check parcels, their number, and the measurement noise levels (kg, 1 sigma).
PULL_SEED = 126_200
PULL_N = 20_000
PULL_NOISE_KG = (0.01, 0.02, 0.05)
#: Larger photos measured at these levels (fewer of them: a third of the 320 x 240 count).
LARGE_SIZE_PX = (640, 480)
LARGE_LEVELS = ("default", "strongest")
RESULTS = Path(__file__).resolve().parent / "results"


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a rate ``k / n``."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def _photos(n: int, seed: int, level: str, label_fraction: float = 0.8, mislabel_fraction: float = 0.0,
            size_px: tuple[int, int] = (320, 240)):
    from models.training.boxes import dataset_classes, image_seed, parcel_label, render_box

    classes = dataset_classes(n, seed)
    for i in range(n):
        k = int(classes[i])
        true_kg, label, wrong = parcel_label(seed, i, k, label_fraction=label_fraction,
                                             mislabel_fraction=mislabel_fraction)
        img = render_box(k, image_seed(seed, i), nuisance=level, label=label, size_px=size_px)
        ok, jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])  # as `companion boxes` writes
        assert ok
        yield k, true_kg, label, wrong, cv2.imdecode(jpeg, cv2.IMREAD_UNCHANGED)


def accuracy(reader: Any, n: int, seed: int, level: str, mislabel_fraction: float = 0.0,
             size_px: tuple[int, int] = (320, 240)) -> dict[str, Any]:
    """Counts and rates of one nuisance level (module docstring)."""
    c: dict[str, int] = {k: 0 for k in ("n", "labelled", "read", "misread", "within_2pct", "cnn_right",
                                        "cnn_right_labelled", "combined_right", "wrong_flown", "fallback",
                                        "unread_flown_as_label", "mislabelled", "mislabelled_read",
                                        "mislabel_flagged", "mislabel_flown")}
    err_kg: dict[str, list[float]] = {"label": [], "cnn": []}
    for k, true_kg, label, wrong, img in _photos(n, seed, level, mislabel_fraction=mislabel_fraction,
                                                 size_px=size_px):
        res = reader.predict_frames([img])
        c["n"] += 1
        c["cnn_right"] += res.cnn.class_k == k
        c["fallback"] += res.decision.fallback
        right = int(round(res.mass_kg / 0.1)) == k
        c["combined_right"] += right
        c["wrong_flown"] += (not right) and not res.decision.fallback
        if res.decision.weight_source in err_kg:
            err_kg[res.decision.weight_source].append(abs(res.mass_kg - true_kg))
        c["unread_flown_as_label"] += res.label is None and res.decision.weight_source == "label"
        if label is not None:
            c["labelled"] += 1
            c["cnn_right_labelled"] += res.cnn.class_k == k
            c["mislabelled"] += wrong
        if res.label is not None:
            printed = label.payload if label is not None else None
            if res.label.text != printed:
                c["misread"] += 1
                continue
            c["read"] += 1
            c["within_2pct"] += abs(res.mass_kg - true_kg) <= 0.02 * true_kg
            if wrong:
                c["mislabelled_read"] += 1
                c["mislabel_flagged"] += res.decision.label_conflict
                c["mislabel_flown"] += res.decision.weight_source == "label"
    rates = {"label_read": (c["read"], c["labelled"]), "within_2pct_of_read": (c["within_2pct"], c["read"]),
             "cnn_right": (c["cnn_right"], c["n"]), "cnn_right_labelled": (c["cnn_right_labelled"], c["labelled"]),
             "combined_right": (c["combined_right"], c["n"]), "wrong_flown": (c["wrong_flown"], c["n"]),
             "fallback": (c["fallback"], c["n"])}
    if mislabel_fraction > 0:
        rates["mislabel_flagged_of_read"] = (c["mislabel_flagged"], c["mislabelled_read"])
        rates["mislabel_flown_of_read"] = (c["mislabel_flown"], c["mislabelled_read"])
    return {"level": level, "seed": seed, "size_px": list(size_px), "mislabel_fraction": mislabel_fraction,
            "counts": c,
            "median_abs_mass_error_kg": {src: (statistics.median(v) if v else math.nan) for src, v in err_kg.items()},
            "rates": {name: {"k": k_, "n": n_, "rate": k_ / n_ if n_ else math.nan, "ci95": wilson(k_, n_)}
                      for name, (k_, n_) in rates.items()}}


def _torch_free() -> bool:
    """Whether a fresh process predicting a labelled photo leaves PyTorch unimported."""
    code = ("import sys, cv2\n"
            "from companion.perception.weight import WeightReader\n"
            "from models.training.boxes import parcel_label, render_box\n"
            "r = WeightReader.load().predict_frames([render_box(5, 7, nuisance='none', "
            "label=parcel_label(1, 0, 5, label_fraction=1.0)[1])])\n"
            "assert r.decision.weight_source == 'label', r\n"
            "print('torch' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    return out.returncode == 0 and out.stdout.strip() == "False"


def pull_check(n: int = PULL_N, seed: int = PULL_SEED) -> list[dict[str, Any]]:
    """The pull's label check on modelled measurements (module docstring): per noise level, the
    wrong labels caught (off by more than one class, and by exactly one) and the true labels refused."""
    from companion.perception.label import label_consistent
    from models.training.box_label import draw_parcel

    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x9011]))
    classes = rng.integers(1, 6, n)
    true_kg = np.round(0.1 * classes + rng.uniform(-0.05, 0.05, n), 3)
    airframe_ratio = 1.0 / rng.uniform(0.95, 1.05, n)  # the companion's airframe mass over the true one
    unit_noise = rng.standard_normal(n)
    declared = np.array([draw_parcel((seed, i), int(classes[i]), 0.1, 5, label_fraction=1.0, mislabel_fraction=1.0,
                                     true_mass_kg=float(true_kg[i]))[1].declared_mass_kg for i in range(n)])
    classes_off = np.abs(np.round((declared - true_kg) / 0.1))  # the label moves the mass by whole classes
    out = []
    for sigma in PULL_NOISE_KG:
        measured_n = np.maximum(0.0, true_kg * airframe_ratio + sigma * unit_noise) * 9.81
        caught = np.array([not label_consistent(d, m).consistent for d, m in zip(declared, measured_n)])
        refused = np.array([not label_consistent(t, m).consistent for t, m in zip(true_kg, measured_n)])
        rates = {"caught_more_than_one_class": (int(caught[classes_off >= 2].sum()), int((classes_off >= 2).sum())),
                 "caught_one_class": (int(caught[classes_off == 1].sum()), int((classes_off == 1).sum())),
                 "true_label_refused": (int(refused.sum()), n)}
        out.append({"noise_kg": sigma, "seed": seed, "rates": {
            name: {"k": k_, "n": n_, "rate": k_ / n_, "ci95": wilson(k_, n_)} for name, (k_, n_) in rates.items()}})
    return out


def run(quick: bool, n_accuracy: int | None = None, weights: Path | None = None,
        out_json: Path = RESULTS / "label_accuracy.json", accuracy_seed: int = ACCURACY_SEED) -> list[Row]:
    """Measure and return the rows (``quick``: fewer photos; ``weights``: a checkpoint directory
    other than the shipped one; ``accuracy_seed``: the held-out photo sets' base seed, one set per
    level at ``accuracy_seed + index``), writing the detail to ``out_json``."""
    from companion.perception.label import LabelReaderConfig, read_label
    from companion.perception.weight import WeightReader

    cv2.setNumThreads(1)
    reader = WeightReader.load(weights)
    photos = list(_photos(10 if quick else 40, SPEED_SEED, "default"))
    jpegs = [cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1] for *_, img in photos]
    reader.predict_frames([photos[0][-1]])  # warm-up
    t_label, t_full, cpu_full, t_opencv = [], [], [], []
    opencv = LabelReaderConfig(decoder="opencv")
    for (*_, img), jpeg in zip(photos, jpegs):
        t0 = time.perf_counter()
        read_label(img)
        t_label.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        read_label(img, opencv)
        t_opencv.append(time.perf_counter() - t0)
        t0, c0 = time.perf_counter(), time.process_time()
        reader.predict_frames([cv2.imdecode(jpeg, cv2.IMREAD_UNCHANGED)])
        t_full.append(time.perf_counter() - t0)
        cpu_full.append(time.process_time() - c0)
    ms_label, ms_full = statistics.median(t_label) * 1e3, statistics.median(t_full) * 1e3
    torch_free = _torch_free()
    rows = [Row(NAME, "read the label, 320x240 photo (median)", ms_label, "ms"),
            Row(NAME, "read the label with OpenCV's decoder instead (median)", statistics.median(t_opencv) * 1e3,
                "ms"),
            Row(NAME, "predict with label reading: decode, label, CNN, d_out (median)", ms_full, "ms", "<= 20",
                ms_full <= 20.0),
            Row(NAME, "p90 of the same", float(np.percentile(t_full, 90) * 1e3), "ms"),
            # CPU time of this process: what the wall time would be on an idle core (the
            # machine is shared; one thread)
            Row(NAME, "CPU time of the same (median)", statistics.median(cpu_full) * 1e3, "ms"),
            Row(NAME, "label path imports PyTorch", 0.0 if torch_free else 1.0, "bool", "== 0", torch_free)]
    n = n_accuracy if n_accuracy is not None else (60 if quick else 300)
    detail = []
    jobs = [(i, level, (320, 240), n) for i, level in enumerate(LEVELS)]
    jobs += [(len(LEVELS) + i, level, LARGE_SIZE_PX, max(20, n // 3)) for i, level in enumerate(LARGE_LEVELS)]
    for idx, level, size, n_level in jobs:
        acc = accuracy(reader, n_level, accuracy_seed + idx, level, size_px=size)
        detail.append(acc)
        r, where = acc["rates"], f"{level} {size[0]}x{size[1]}"
        strongest = level == "strongest" and size == (320, 240)
        rows += [Row(NAME, f"{where}: label read (of labelled)", 100 * r["label_read"]["rate"], "%"),
                 Row(NAME, f"{where}: misread labels", float(acc["counts"]["misread"]), "photos", "== 0",
                     acc["counts"]["misread"] == 0),
                 Row(NAME, f"{where}: unread label flown as a label", float(acc["counts"]["unread_flown_as_label"]),
                     "photos", "== 0", acc["counts"]["unread_flown_as_label"] == 0),
                 Row(NAME, f"{where}: mass within 2 % (of read)", 100 * r["within_2pct_of_read"]["rate"], "%",
                     ">= 90", r["within_2pct_of_read"]["rate"] >= 0.90),
                 Row(NAME, f"{where}: median mass error, weight from the label",
                     1000 * acc["median_abs_mass_error_kg"]["label"], "g"),
                 Row(NAME, f"{where}: median mass error, weight from the CNN",
                     1000 * acc["median_abs_mass_error_kg"]["cnn"], "g"),
                 Row(NAME, f"{where}: CNN class right", 100 * r["cnn_right"]["rate"], "%"),
                 Row(NAME, f"{where}: combined class right", 100 * r["combined_right"]["rate"], "%",
                     ">= 97" if strongest else "", r["combined_right"]["rate"] >= 0.97 if strongest else None),
                 Row(NAME, f"{where}: wrong class flown", 100 * r["wrong_flown"]["rate"], "%"),
                 Row(NAME, f"{where}: fallback (no feed-forward)", 100 * r["fallback"]["rate"], "%")]
    mis = accuracy(reader, n, accuracy_seed + 10, "default", mislabel_fraction=0.2)
    detail.append(mis)
    rows += [Row(NAME, "default, 0.2 mislabelled: wrong labels flagged (of read)",
                 100 * mis["rates"]["mislabel_flagged_of_read"]["rate"], "%"),
             Row(NAME, "default, 0.2 mislabelled: wrong labels flown (of read)",
                 100 * mis["rates"]["mislabel_flown_of_read"]["rate"], "%")]
    pull = pull_check(2000 if quick else PULL_N)
    for entry in pull:
        r = entry["rates"]
        rows += [Row(NAME, f"pull check, noise {entry['noise_kg']:g} kg: labels >1 class off caught",
                     100 * r["caught_more_than_one_class"]["rate"], "%", ">= 95",
                     r["caught_more_than_one_class"]["rate"] >= 0.95),
                 Row(NAME, f"pull check, noise {entry['noise_kg']:g} kg: labels 1 class off caught",
                     100 * r["caught_one_class"]["rate"], "%"),
                 Row(NAME, f"pull check, noise {entry['noise_kg']:g} kg: true labels refused",
                     100 * r["true_label_refused"]["rate"], "%")]
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps(
        {"photos_per_level": n, "weights": str(weights or "shipped"), "accuracy_seed": accuracy_seed,
         "speed_ms": {"label_median": ms_label, "label_opencv_median": statistics.median(t_opencv) * 1e3,
                      "predict_median": ms_full,
                                    "predict_cpu_median": statistics.median(cpu_full) * 1e3}, "torch_free": torch_free, "levels": detail, "pull_check": pull}, indent=1))
    return rows


def _cell(r: dict) -> str:
    lo, hi = r["ci95"]
    return f"{100 * r['rate']:.1f} ({100 * lo:.1f}-{100 * hi:.1f}) [{r['k']}/{r['n']}]"


def table(path: Path = RESULTS / "label_accuracy.json") -> str:
    """The Markdown accuracy tables of a run (docs/label.md): photos, then the pull's check."""
    doc = json.loads(path.read_text())
    lines = ["| nuisance | photo | label read (of labelled) | mass within 2 % (of read) | CNN class right | "
             "combined class right | wrong class flown | fallback | misread | median error label / CNN (g) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for acc in doc["levels"]:
        r, e = acc["rates"], acc["median_abs_mass_error_kg"]
        name = acc["level"] + (f", {acc['mislabel_fraction']:g} mislabelled" if acc["mislabel_fraction"] else "")
        lines.append(f"| {name} | {acc['size_px'][0]}x{acc['size_px'][1]} | {_cell(r['label_read'])} | "
                     f"{_cell(r['within_2pct_of_read'])} | {_cell(r['cnn_right'])} | {_cell(r['combined_right'])} | "
                     f"{_cell(r['wrong_flown'])} | {_cell(r['fallback'])} | {acc['counts']['misread']} | "
                     f"{1000 * e['label']:.0f} / {1000 * e['cnn']:.0f} |")
    lines += ["", "| measurement noise (kg) | labels > 1 class off caught | labels 1 class off caught | "
                  "true labels refused |", "|---|---|---|---|"]
    for entry in doc["pull_check"]:
        r = entry["rates"]
        lines.append(f"| {entry['noise_kg']:g} | {_cell(r['caught_more_than_one_class'])} | "
                     f"{_cell(r['caught_one_class'])} | {_cell(r['true_label_refused'])} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_label", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer photos")
    parser.add_argument("--n", type=int, default=None, help="photos per nuisance level (default 300; quick 60)")
    parser.add_argument("--weights", type=Path, default=None, help="checkpoint directory (default: the shipped one)")
    parser.add_argument("--seed", type=int, default=ACCURACY_SEED,
                        help=f"held-out photo sets' base seed (default {ACCURACY_SEED}; a second fresh set: 131000)")
    parser.add_argument("--json", type=Path, default=RESULTS / "label_accuracy.json", help="detail JSON output path")
    args = parser.parse_args(argv)
    if args.n is not None and args.n < 1:
        parser.error(f"--n must be >= 1, got {args.n}")
    if args.seed < 1000:
        parser.error(f"--seed must be a held-out seed (>= 1000; below are tuning seeds), got {args.seed}")
    rows = run(args.quick, args.n, args.weights, args.json, args.seed)
    print_table(rows)
    write_json(rows, args.json.with_name(args.json.stem + "_rows.json"))
    print()
    print(table(args.json))
    return 0 if all(r.ok is not False for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
