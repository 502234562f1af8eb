"""``companion predict``: predict a box's weight and disturbance from photos or a camera.

The parcel's printed label is read first (its QR code: parcel id and declared grams); the CNN
classifies every photo too and is the fallback (``companion.perception.label`` documents the rule,
``docs/label.md`` the accuracy). Neither needs PyTorch; ``--lstm`` adds the LSTM's ``d_p`` (and
imports it).

Each ``--image PATH`` may be a file or a directory (its image files, sorted). With ``--json``
every image gives one JSON object per line (``file``, ``weight_source`` label|cnn|fallback,
``mass_kg`` flown, ``label_text``, ``declared_mass_kg``, ``label_conflict``, the CNN's ``class``,
``probabilities`` and ``confidence``, ``fallback``, ``latency_ms`` ...; ``--sequences`` adds
``d_out_n`` and, with ``--lstm``, ``d_p_n``); otherwise a table. ``--camera SOURCE`` instead takes
``--frames`` frames from a camera, video or stream, drops blurred ones and votes.

Exit status: 0 when every image was predicted, 1 when any image or the camera failed (each
failure is one ``error: ...`` line on stderr; the other images are still predicted), 2 on a
usage error.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

__all__ = ["register", "run"]

_LOG = logging.getLogger(__name__)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``predict`` subcommand."""
    p = subparsers.add_parser(
        "predict", help="predict a box's weight (label, else CNN class) and disturbance from photos",
        description=__doc__.split("\n\n")[0].split(": ", 1)[1] + " The label gives the declared mass; the CNN the "
                    "class probabilities and the class's mass (0.1 k kg); the mass flown the output-disturbance "
                    "profile d_out, and with --lstm the LSTM the predicted input disturbance d_p (N, z up, 100 Hz, "
                    "sample 0 = grasp command).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--image", type=Path, nargs="+", metavar="PATH",
                     help="image files and/or directories of images")
    src.add_argument("--camera", metavar="SOURCE",
                     help="camera source: device index or /dev/videoN, video file, rtsp:// URL, GStreamer "
                          "pipeline, directory or glob")
    p.add_argument("--frames", type=int, default=5, help="with --camera: frames to capture and vote over")
    p.add_argument("--timeout-s", type=float, default=3.0, help="with --camera: capture time budget (s)")
    p.add_argument("--blur-threshold", type=float, default=None,
                   help="with --camera: minimum variance of the Laplacian of a sharp frame (None: 20)")
    p.add_argument("--weights", type=Path, default=None, metavar="DIR",
                   help="directory with cnn.pt/cnn.json and lstm.pt/lstm.json (None: the shipped models/weights)")
    p.add_argument("--confidence-threshold", type=float, default=0.6,
                   help="below this confidence the result is flagged fallback (use the conventional DOB)")
    p.add_argument("--t-carry-s", type=float, default=10.0, help="grasp to release time of the profile (s)")
    p.add_argument("--json", action="store_true", help="one JSON object per image per line")
    p.add_argument("--sequences", action="store_true", help="with --json: include d_out_n (and d_p_n with --lstm)")
    p.add_argument("--lstm", action="store_true", help="also run the LSTM for d_p (imports PyTorch)")
    p.set_defaults(func=run)


def _expand(paths: list[Path]) -> list[Path]:
    """Files as given, folders replaced by their image files (an empty folder stays, reported later)."""
    from companion.perception.camera import image_files_in

    out: list[Path] = []
    for path in paths:
        found = image_files_in(path) if path.is_dir() else []
        out.extend(found or [path])
    return out


def _table(rows: list) -> str:
    head = ("file", "class", "mass_kg", "source", "conf", "label", "conflict", "p(k=1..5)", "min d_out (N)", "ms")
    body = [(r.source, str(r.cnn.class_k), f"{r.mass_kg:.3f}", r.decision.weight_source, f"{r.cnn.confidence:.3f}",
             "-" if r.label is None else r.label.text, "yes" if r.decision.label_conflict else "no",
             " ".join(f"{p:.2f}" for p in r.cnn.probabilities), f"{float(r.d_out_n.min()):.3f}",
             f"{r.latency_ms:.1f}")
            for r in rows]
    widths = [max(len(x) for x in col) for col in zip(head, *body)]
    lines = ["  ".join(x.ljust(w) for x, w in zip(line, widths)) for line in (head, *body)]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run ``companion predict``; returns the exit code."""
    from mavkit.config import ConfigError
    from companion.perception.predictor import PredictorConfig
    from companion.perception.weight import WeightReader
    from models.checkpoint import CheckpointError
    from models.image import ImageError

    if args.frames < 1 or not args.timeout_s > 0:
        print("error: --frames must be >= 1 and --timeout-s > 0", file=sys.stderr)
        return 2
    try:
        config = PredictorConfig(confidence_threshold=args.confidence_threshold, t_carry_s=args.t_carry_s)
    except (ValueError, ConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    predictor: WeightReader | None = None

    def load() -> WeightReader:
        # Loaded on the first usable frame: refusing bad input never pays for the checkpoints
        # (nor, with --lstm, for PyTorch: ~300 MB).
        nonlocal predictor
        if predictor is None:
            predictor = WeightReader.load(args.weights, config, lstm=args.lstm)
        return predictor

    results, failed = [], 0
    if args.camera is not None:
        from companion.perception.camera import CameraError, CaptureConfig, capture

        try:
            cap_cfg = CaptureConfig() if args.blur_threshold is None else CaptureConfig(blur_threshold=args.blur_threshold)
            shot = capture(args.camera, args.frames, args.timeout_s, cap_cfg)
            if not shot.frames:
                raise CameraError(f"{args.camera}: all {len(shot.sharpness)} frames were blurred "
                                  f"(sharpness {max(shot.sharpness):.1f} < {cap_cfg.blur_threshold:g})")
            results.append(load().predict_frames(shot.frames, source=str(args.camera)))
        except (CameraError, ImageError, ValueError, CheckpointError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
    else:
        from companion.perception.camera import no_image_files, read_image_file

        for path in _expand(list(args.image)):
            t0 = time.perf_counter()
            if path.is_dir():  # a folder with no image in it
                print(f"error: {no_image_files(path)}", file=sys.stderr)
                failed += 1
                continue
            try:
                frame = read_image_file(path)
            except ImageError as exc:
                print(f"error: {exc}", file=sys.stderr)
                failed += 1
                continue
            try:
                model = load()
            except CheckpointError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 1
            try:
                res = model.predict_frames([frame], source=str(path), _t0=t0)
            except ImageError as exc:
                print(f"error: {exc}", file=sys.stderr)
                failed += 1
                continue
            results.append(res)
            if args.json:
                print(json.dumps(res.to_json(sequences=args.sequences)), flush=True)
    if args.camera is not None and args.json:
        print(json.dumps(results[0].to_json(sequences=args.sequences)))
    if not args.json and results:
        print(_table(results))
    return 1 if failed else 0
