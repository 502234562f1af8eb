"""Perception benchmarks: CNN and LSTM inference, the whole predict chain, rendering, training time.

All timings are medians on one torch thread (``torch.set_num_threads(1)``), the way the
predictor runs on the companion board. The training-time rows are the from-scratch figures the
training run measured and wrote into the shipped model cards (training is not repeated here).
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import torch

from bench.common import Row, median_time_s

NAME = "perception"


def run(quick: bool) -> list[Row]:
    """Measure and return the rows (``quick`` uses fewer repeats)."""
    from companion.perception.predictor import Predictor
    from models.training.boxes import render_box
    from models.checkpoint import WEIGHTS_DIR
    from models.cnn import preprocess
    from companion.control.profile import DisturbanceProfile

    torch.set_num_threads(1)
    repeats = 7 if quick else 31
    pred = Predictor.load()
    photo = render_box(3, 12_345)
    ok, jpeg = cv2.imencode(".jpg", photo, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    data = jpeg.tobytes()
    x = torch.from_numpy(preprocess(photo)[None])
    d_out = torch.from_numpy(DisturbanceProfile().box_force_n(0.3).astype(np.float32)[None])

    def cnn() -> None:
        with torch.inference_mode():
            torch.softmax(pred.cnn(x), dim=1)

    def lstm() -> None:
        with torch.inference_mode():
            pred.lstm(d_out)

    rows = []
    t_pre = median_time_s(lambda: preprocess(cv2.imdecode(jpeg, cv2.IMREAD_UNCHANGED)), repeats=repeats) * 1e3
    t_cnn = median_time_s(cnn, repeats=repeats, warmup=3) * 1e3
    t_lstm = median_time_s(lstm, repeats=repeats, warmup=2) * 1e3
    t_full = median_time_s(lambda: pred.predict_bytes(data), repeats=repeats, warmup=2) * 1e3
    t_render = median_time_s(lambda: render_box(4, 99), repeats=max(5, repeats // 3)) * 1e3
    rows += [
        Row(NAME, "decode + preprocess 320x240 JPEG", t_pre, "ms"),
        Row(NAME, "CNN inference per image (1 thread)", t_cnn, "ms", "<= 5", t_cnn <= 5.0),
        Row(NAME, f"LSTM on a {d_out.shape[1]}-step sequence (1 thread)", t_lstm, "ms", "<= 50", t_lstm <= 50.0),
        Row(NAME, "full predict: decode, preprocess, CNN, LSTM", t_full, "ms", "<= 100", t_full <= 100.0),
        Row(NAME, "render one 320x240 box photo", t_render, "ms"),
    ]
    totals = []
    for name in ("cnn", "lstm"):
        card = json.loads((WEIGHTS_DIR / f"{name}.json").read_text())
        total = float(card["timing_s"]["total_from_scratch"])
        totals.append(total)
        rows.append(Row(NAME, f"{name} training from scratch (model card)", total, "s"))
    rows.append(Row(NAME, "CNN + LSTM training from scratch (model cards)", sum(totals), "s", "<= 600",
                    sum(totals) <= 600.0))
    return rows
