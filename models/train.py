"""Train the perception networks and write checkpoints with JSON model cards.

Usage::

    python -m models.train cnn  [--seed S] [--epochs N] [--out DIR]
    python -m models.train lstm [--seed S] [--epochs N] [--out DIR]

Both select the checkpoint by the validation metric (accuracy for the CNN, RMSE for the LSTM),
evaluate it on held-out test data rendered or simulated from seeds never used in training, and
write ``DIR/cnn.pt`` + ``DIR/cnn.json`` (or ``lstm.*``). ``DIR`` defaults to the shipped
``models/weights``.
"""

from __future__ import annotations

import argparse
import copy
import functools
import logging
import math
import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from models.boxes import CLASSES, class_mass_kg
from models.checkpoint import WEIGHTS_DIR, save_checkpoint
from models.cnn import CHANNEL_MEAN, CHANNEL_STD, INPUT_SIZE_PX, BoxCnn, CnnConfig
from models.datasets import (CARRY_TIME_S, GRASP_TIME_S, MASS_RANGE_KG, SAMPLE_TIME_S, TRANSIENT_S, ImageSet,
                             SequenceSet, image_set, sequence_set)
from models.lstm import DisturbanceLstm, LstmConfig

__all__ = ["CnnTrainConfig", "LstmTrainConfig", "confusion_matrix", "evaluate_cnn", "evaluate_lstm", "main",
           "train_cnn", "train_lstm"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CnnTrainConfig:
    """CNN training settings.

    Attributes
    ----------
    seed : int, default 0
        Data and initialisation seed. Image set seeds are ``1000 seed + 1`` (train), ``+ 2``
        (validation), ``+ 3`` (test, default nuisance), ``+ 4`` (test, strongest nuisance),
        ``+ 5`` (test, default nuisance, every image gray).
    epochs : int, default 5
        Passes over the training set (>= 1).
    n_train, n_val, n_test : int, default 8000, 1000, 1000
        Set sizes (>= 5 each); the test size applies to each of the two test sets.
    optimizer : {"sgd", "adam"}, default "sgd"
        The paper's SGD (with momentum) by default.
    batch_size : int, default 1
        The paper's batch size of one by default.
    lr : float, default 0.001
        Peak learning rate (cosine decay to 5 % of it over the run).
    momentum : float, default 0.9
        SGD momentum.
    weight_decay : float, default 1e-4
        L2 penalty.
    train_nuisance : (float, float), default (0.0, 1.0)
        Each training image draws its nuisance strength uniformly from this range.
    gray_fraction : float, default 0.1
        Fraction of training and validation images delivered as gray (monochrome cameras).
    workers : int, default 2
        Rendering processes.
    threads : int, default 1
        ``torch.set_num_threads`` for training (batch-1 steps do not gain from more).
    """

    seed: int = 0
    epochs: int = 5
    n_train: int = 8000
    n_val: int = 1000
    n_test: int = 1000
    optimizer: Literal["sgd", "adam"] = "sgd"
    batch_size: int = 1
    lr: float = 0.001
    momentum: float = 0.9
    weight_decay: float = 1e-4
    train_nuisance: tuple[float, float] = (0.0, 1.0)
    gray_fraction: float = 0.1
    workers: int = 2
    threads: int = 1

    def __post_init__(self) -> None:
        if not 0.0 <= self.gray_fraction <= 1.0:
            raise ValueError(f"gray_fraction must be in [0, 1], got {self.gray_fraction}")
        if self.epochs < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")
        if min(self.n_train, self.n_val, self.n_test) < 5:
            raise ValueError("n_train, n_val and n_test must each be >= 5")
        if self.batch_size < 1 or not self.lr > 0:
            raise ValueError("batch_size must be >= 1 and lr > 0")
        if self.optimizer not in ("sgd", "adam"):
            raise ValueError(f"optimizer must be 'sgd' or 'adam', got {self.optimizer!r}")


def confusion_matrix(y_true: np.ndarray, y_pred: np.ndarray, n_classes: int) -> np.ndarray:
    """Counts ``[true, predicted]``."""
    cm = np.zeros((n_classes, n_classes), np.int64)
    np.add.at(cm, (np.asarray(y_true), np.asarray(y_pred)), 1)
    return cm


def evaluate_cnn(model: BoxCnn, data: ImageSet, batch: int = 256) -> dict[str, Any]:
    """Accuracy and confusion matrix (rows true class k = 1..5, columns predicted) on ``data``."""
    model.eval()
    preds = []
    with torch.inference_mode():
        for i in range(0, len(data), batch):
            preds.append(model(torch.from_numpy(data.x[i:i + batch])).argmax(1).numpy())
    pred = np.concatenate(preds)
    cm = confusion_matrix(data.y, pred, model.config.n_classes)
    return {"accuracy": float((pred == data.y).mean()), "n": len(data), "seed": data.seed,
            "nuisance": data.nuisance, "confusion_true_by_pred": cm.tolist()}


def _progress(desc: str, total: int) -> Any:
    return functools.partial(tqdm, total=total, desc=desc, unit="img", leave=False, file=sys.stderr)


def train_cnn(cfg: CnnTrainConfig, out_dir: Path | None = None) -> tuple[BoxCnn, dict[str, Any]]:
    """Render the data, train the CNN, select by validation accuracy, test, save; returns (model, card)."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    t_start = time.perf_counter()
    base = 1000 * cfg.seed
    train = image_set(cfg.n_train, base + 1, nuisance=cfg.train_nuisance, gray_fraction=cfg.gray_fraction,
                      workers=cfg.workers, progress=_progress("render train", cfg.n_train))
    val = image_set(cfg.n_val, base + 2, nuisance=cfg.train_nuisance, gray_fraction=cfg.gray_fraction,
                    workers=cfg.workers, progress=_progress("render val", cfg.n_val))
    t_render = time.perf_counter() - t_start

    model = BoxCnn(CnnConfig(n_classes=len(CLASSES)))
    if cfg.optimizer == "sgd":
        opt: torch.optim.Optimizer = torch.optim.SGD(model.parameters(), lr=cfg.lr, momentum=cfg.momentum,
                                                     weight_decay=cfg.weight_decay)
    else:
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = math.ceil(cfg.n_train / cfg.batch_size)
    total_steps = cfg.epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda step: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(step, total_steps) / total_steps)))
    loss_fn = nn.CrossEntropyLoss()
    x_all, y_all = torch.from_numpy(train.x), torch.from_numpy(train.y)
    gen = torch.Generator().manual_seed(cfg.seed)
    best_acc, best_state, best_epoch, history = -1.0, None, 0, []
    t_train0 = time.perf_counter()
    for epoch in range(1, cfg.epochs + 1):
        model.train()
        order = torch.randperm(len(train), generator=gen)
        running, seen = 0.0, 0
        bar = tqdm(range(steps_per_epoch), desc=f"cnn epoch {epoch}/{cfg.epochs}", unit="step", leave=False,
                   file=sys.stderr, mininterval=0.5)
        for step in bar:
            idx = order[step * cfg.batch_size:(step + 1) * cfg.batch_size]
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(model(x_all[idx]), y_all[idx])
            loss.backward()
            opt.step()
            sched.step()
            running += loss.item() * len(idx)
            seen += len(idx)
            if step % 500 == 0:
                bar.set_postfix(loss=f"{running / max(seen, 1):.3f}")
        val_acc = evaluate_cnn(model, val)["accuracy"]
        history.append({"epoch": epoch, "train_loss": running / max(seen, 1), "val_accuracy": val_acc})
        log.info("epoch %d: train loss %.4f, val accuracy %.4f", epoch, running / max(seen, 1), val_acc)
        tqdm.write(f"cnn epoch {epoch}: train loss {running / max(seen, 1):.4f}, val accuracy {val_acc:.4f}",
                   file=sys.stderr)
        if val_acc > best_acc:
            best_acc, best_state, best_epoch = val_acc, copy.deepcopy(model.state_dict()), epoch
    t_train = time.perf_counter() - t_train0
    assert best_state is not None
    model.load_state_dict(best_state)
    model.eval()

    t_test0 = time.perf_counter()
    test_default = image_set(cfg.n_test, base + 3, nuisance="default", workers=cfg.workers,
                             progress=_progress("render test", cfg.n_test))
    test_strong = image_set(cfg.n_test, base + 4, nuisance="strongest", workers=cfg.workers,
                            progress=_progress("render test (strongest)", cfg.n_test))
    test_gray = image_set(cfg.n_test, base + 5, nuisance="default", gray_fraction=1.0, workers=cfg.workers,
                          progress=_progress("render test (gray)", cfg.n_test))
    metrics = {"val_accuracy_best": best_acc, "test_default": evaluate_cnn(model, test_default),
               "test_strongest": evaluate_cnn(model, test_strong), "test_gray": evaluate_cnn(model, test_gray)}
    t_test = time.perf_counter() - t_test0
    card = {
        "model": "cnn",
        "description": "Weight-class classifier from a box photo (paper Sec. 3.1): conv -> ReLU -> max-pool -> "
                       "fully connected -> softmax.",
        "architecture": "BoxCnn",
        "config": asdict(model.config),
        "parameters": int(sum(p.numel() for p in model.parameters())),
        "classes": list(CLASSES),
        "mass_kg": [class_mass_kg(k) for k in CLASSES],
        "output": "softmax probabilities over classes k = 1..5; mass_kg = 0.1 k",
        "input": {"preprocess": "models.cnn.preprocess", "size_px": INPUT_SIZE_PX, "channel_order": "BGR",
                  "scale": "1/255", "mean": list(CHANNEL_MEAN), "std": list(CHANNEL_STD),
                  "colour_handling": "gray -> 3 equal channels; BGRA -> composited on mid grey; 16-bit -> 8-bit",
                  "resize": "to size_px x size_px ignoring aspect ratio (area interpolation when shrinking)"},
        "data": {"renderer": "models.boxes.render_box (rendered photos, JPEG round trip)",
                 "seed": cfg.seed, "train_seed": base + 1, "val_seed": base + 2, "test_seed": base + 3,
                 "test_strongest_seed": base + 4, "test_gray_seed": base + 5, "n_train": cfg.n_train, "n_val": cfg.n_val,
                 "n_test": cfg.n_test, "train_nuisance": list(cfg.train_nuisance),
                 "gray_fraction": cfg.gray_fraction},
        "training": {**{k: v for k, v in asdict(cfg).items() if k not in ("train_nuisance",)},
                     "loss": "cross-entropy", "lr_schedule": "cosine from lr to 0.05 lr, per step",
                     "selection": "epoch with the best validation accuracy", "best_epoch": best_epoch,
                     "history": history},
        "metrics": metrics,
        "notes": [
            "Architecture as the paper: one convolution block (16 filters 5x5, ReLU, 8x8 max-pool) and one fully "
            "connected layer to 5 classes; softmax at inference. An 8x8 pool was chosen over 4x4 on the same data "
            "(strongest-nuisance validation accuracy 0.92-0.95 against 0.91, four times fewer FC weights); no "
            "deeper variant was needed.",
            "Optimiser as the paper: SGD with batch size 1, here with momentum 0.9, weight decay 1e-4 and a cosine "
            "learning-rate decay from 1e-3 (3e-3 diverged at batch 1).",
            "Training images are rendered (models.boxes), not photographed: each weight class is dressed the way "
            "parcels of that weight are (size, cardboard grade, tape, HEAVY stickers, straps) under nuisance "
            "variation. The accuracy measures recognition of those cues under that nuisance, not transfer to "
            "real photographs.",
            "A tenth of the training and validation images are gray (as from a monochrome camera): without them "
            "a gray photo lost the colour cues and was misread; metrics.test_gray measures gray photos.",
            "timing_s was measured on a 2-core machine shared with other work; render_* ran in 2 processes.",
        ],
        "timing_s": {"render_train_val": round(t_render, 2), "train": round(t_train, 2),
                     "render_and_evaluate_test": round(t_test, 2),
                     "total_from_scratch": round(time.perf_counter() - t_start, 2)},
        "machine": {"python": platform.python_version(), "torch": torch.__version__,
                    "processor": platform.processor() or platform.machine(), "threads": cfg.threads,
                    "render_workers": cfg.workers},
    }
    if out_dir is not None:
        save_checkpoint(model, out_dir, "cnn", card)
    return model, card


@dataclass(frozen=True)
class LstmTrainConfig:
    """LSTM training settings.

    Attributes
    ----------
    seed : int, default 0
        Data and initialisation seed. The 1000-sequence set uses seed ``1000 seed + 11`` (split
        80/10/10 into train/validation/test by index); the fresh test set ``1000 seed + 12``.
    epochs : int, default 60
        Passes over the training split (>= 1).
    n_sequences : int, default 1000
        Flights in the train/validation/test set (the paper's 1000; >= 10).
    n_fresh : int, default 100
        Fresh test flights (each flown twice: with and without sensor noise; >= 1).
    optimizer : {"adam", "sgd"}, default "adam"
        Adam instead of the paper's plain mini-batch gradient descent: within the training-time
        budget (a few hundred steps) plain gradient descent does not get near the noise floor.
    batch_size : int, default 64
        Smaller than the paper's 256: per step a batch of 64 costs a quarter of the time of 256
        on one CPU thread, so four times as many updates fit the budget. Measured on this data:
        batch 256, 80 epochs, 148 s -> test RMSE 2.1 % of the mean peak; batch 64, 40 epochs,
        89 s -> 0.8 %.
    lr : float, default 0.005
        Peak learning rate (cosine decay to 5 % of it).
    momentum : float, default 0.9
        For SGD.
    hidden : int, default 32
        LSTM hidden units.
    transient_weight : float, default 5.0
        Loss weight of the samples in the grasp transient (the first ``transient_s + 0.5`` s) and
        the release transient (from 0.05 s before the release command on) relative to the carry
        (>= 1; the weights are normalised to mean 1). The feed-forward matters in the transients;
        on this data a weight of 5 cut the largest grasp-window error from 5.1 % to 3.1 % of the
        peak and the mean RMSE from 0.83 % to 0.72 %.
    workers : int, default 2
        Simulation processes.
    threads : int, default 1
        ``torch.set_num_threads`` (on 2 shared cores one thread is several times faster).
    """

    seed: int = 0
    epochs: int = 60
    n_sequences: int = 1000
    n_fresh: int = 100
    optimizer: Literal["sgd", "adam"] = "adam"
    batch_size: int = 64
    lr: float = 0.005
    momentum: float = 0.9
    hidden: int = 32
    transient_weight: float = 5.0
    workers: int = 2
    threads: int = 1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.transient_weight) and self.transient_weight >= 1.0):
            raise ValueError(f"transient_weight must be >= 1, got {self.transient_weight}")
        if self.epochs < 1 or self.n_sequences < 10 or self.n_fresh < 1 or self.batch_size < 1:
            raise ValueError("need epochs >= 1, n_sequences >= 10, n_fresh >= 1, batch_size >= 1")
        if not self.lr > 0 or self.optimizer not in ("sgd", "adam"):
            raise ValueError("lr must be > 0 and optimizer 'sgd' or 'adam'")


def evaluate_lstm(model: DisturbanceLstm, data: SequenceSet, d_out: np.ndarray | None = None,
                  d_in: np.ndarray | None = None) -> dict[str, Any]:
    """RMSE figures of the model on ``data`` (against the noisy ``d_in`` and, if present, ``d_in_clean``).

    ``rmse_over_peak`` is the mean over sequences of RMSE / peak |d_in| (clean target when present):
    the acceptance figure. ``grasp_window_*`` are the same kind of figures over the first
    ``transient_s + 0.5`` s only (mean over sequences of RMSE and of the largest error, over the peak). ``noise_floor_over_peak`` is the same ratio for the noisy target itself
    against the clean one (what no predictor of the mean can go below on the noisy target).
    """
    model.eval()
    x = torch.from_numpy(data.d_out if d_out is None else d_out)
    target_noisy = data.d_in if d_in is None else d_in
    with torch.inference_mode():
        pred = model(x).numpy()
    target = data.d_in_clean if data.d_in_clean is not None else target_noisy
    peak = np.abs(target).max(axis=1)
    n_grasp = int(round((TRANSIENT_S + 0.5) / SAMPLE_TIME_S))
    rmse_i = np.sqrt(np.mean((pred - target) ** 2, axis=1))
    out: dict[str, Any] = {
        "n": int(pred.shape[0]), "seed": data.seed,
        "target": "d_in_clean" if data.d_in_clean is not None else "d_in",
        "rmse_n": float(np.sqrt(np.mean((pred - target) ** 2))),
        "rmse_over_peak": float(np.mean(rmse_i / peak)),
        "rmse_over_peak_max": float(np.max(rmse_i / peak)),
        "rmse_over_mean_peak": float(np.sqrt(np.mean((pred - target) ** 2)) / peak.mean()),
        "grasp_window_s": TRANSIENT_S + 0.5,
        "grasp_window_rmse_over_peak": float(np.mean(np.sqrt(np.mean((pred - target)[:, :n_grasp] ** 2, axis=1))
                                                     / peak)),
        "grasp_window_max_error_over_peak": float(np.mean(np.abs(pred - target)[:, :n_grasp].max(axis=1) / peak)),
        "peak_n_mean": float(peak.mean()),
        "rmse_vs_noisy_n": float(np.sqrt(np.mean((pred - target_noisy) ** 2))),
    }
    if data.d_in_clean is not None:
        floor_i = np.sqrt(np.mean((target_noisy - target) ** 2, axis=1))
        out["noise_floor_n"] = float(np.sqrt(np.mean((target_noisy - target) ** 2)))
        out["noise_floor_over_peak"] = float(np.mean(floor_i / peak))
        out["rmse_vs_noisy_over_peak"] = float(np.mean(np.sqrt(np.mean((pred - target_noisy) ** 2, axis=1)) / peak))
    return out


def train_lstm(cfg: LstmTrainConfig, out_dir: Path | None = None) -> tuple[DisturbanceLstm, dict[str, Any]]:
    """Simulate the flights, train the LSTM, select by validation RMSE, test, save; returns (model, card)."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    t_start = time.perf_counter()
    base = 1000 * cfg.seed
    full = sequence_set(cfg.n_sequences, base + 11, workers=cfg.workers,
                        progress=functools.partial(tqdm, total=cfg.n_sequences, desc="simulate flights",
                                                   unit="flight", leave=False, file=sys.stderr))
    t_sim = time.perf_counter() - t_start
    n_tr, n_va = int(0.8 * len(full)), int(0.1 * len(full))
    split = {"train": slice(0, n_tr), "val": slice(n_tr, n_tr + n_va), "test": slice(n_tr + n_va, len(full))}
    x_tr, y_tr = torch.from_numpy(full.d_out[split["train"]]), torch.from_numpy(full.d_in[split["train"]])
    x_va, y_va = torch.from_numpy(full.d_out[split["val"]]), torch.from_numpy(full.d_in[split["val"]])

    model = DisturbanceLstm(LstmConfig(hidden=cfg.hidden))
    if cfg.optimizer == "adam":
        opt: torch.optim.Optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    else:
        opt = torch.optim.SGD(model.parameters(), lr=cfg.lr, momentum=cfg.momentum)
    steps_per_epoch = math.ceil(n_tr / cfg.batch_size)
    total = cfg.epochs * steps_per_epoch
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda step: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(step, total) / total)))
    n_steps = int(full.d_out.shape[1])
    weight = torch.ones(n_steps)
    weight[:int(round((TRANSIENT_S + 0.5) / SAMPLE_TIME_S))] = cfg.transient_weight
    weight[int(round((CARRY_TIME_S - 0.05) / SAMPLE_TIME_S)):] = cfg.transient_weight
    weight /= weight.mean()
    gen = torch.Generator().manual_seed(cfg.seed)
    best_rmse, best_state, best_epoch, history = math.inf, None, 0, []
    t_train0 = time.perf_counter()
    bar = tqdm(range(1, cfg.epochs + 1), desc="lstm epochs", unit="epoch", leave=False, file=sys.stderr)
    for epoch in bar:
        model.train()
        order = torch.randperm(n_tr, generator=gen)
        running = 0.0
        for step in range(steps_per_epoch):
            idx = order[step * cfg.batch_size:(step + 1) * cfg.batch_size]
            opt.zero_grad(set_to_none=True)
            err2 = (model(x_tr[idx]) - y_tr[idx]) ** 2
            loss = torch.mean(weight * err2)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
            running += err2.mean().item() * len(idx)
        model.eval()
        with torch.inference_mode():
            val_rmse = float(torch.sqrt(torch.mean((model(x_va) - y_va) ** 2)))
        history.append({"epoch": epoch, "train_rmse_n": math.sqrt(running / n_tr), "val_rmse_n": val_rmse})
        bar.set_postfix(train=f"{math.sqrt(running / n_tr):.4f}", val=f"{val_rmse:.4f}")
        if val_rmse < best_rmse:
            best_rmse, best_state, best_epoch = val_rmse, copy.deepcopy(model.state_dict()), epoch
    t_train = time.perf_counter() - t_train0
    assert best_state is not None
    model.load_state_dict(best_state)
    model.eval()

    t_test0 = time.perf_counter()
    fresh = sequence_set(cfg.n_fresh, base + 12, clean=True, workers=cfg.workers,
                         progress=functools.partial(tqdm, total=cfg.n_fresh, desc="simulate fresh flights",
                                                    unit="flight", leave=False, file=sys.stderr))
    test = SequenceSet(d_out=full.d_out[split["test"]], d_in=full.d_in[split["test"]], d_in_clean=None,
                       mass_kg=full.mass_kg[split["test"]], seed=full.seed)
    metrics = {"val_rmse_n_best": best_rmse, "test_split": evaluate_lstm(model, test),
               "test": evaluate_lstm(model, fresh)}
    t_test = time.perf_counter() - t_test0
    card = {
        "model": "lstm",
        "description": "Output-disturbance sequence -> input-disturbance sequence (paper Sec. 3.2): LSTM layer -> "
                       "fully connected -> regression, sequence to sequence.",
        "architecture": "DisturbanceLstm",
        "config": asdict(model.config),
        "parameters": int(sum(p.numel() for p in model.parameters())),
        "input": {"signal": "d_out: box force on the drone, N, z up (models.lstm.output_disturbance_profile)",
                  "sample_time_s": SAMPLE_TIME_S, "n_steps": n_steps, "sample_0": "grasp command",
                  "t_carry_s": CARRY_TIME_S, "transient_s": TRANSIENT_S},
        "output": {"signal": "d_in: input disturbance the DOB must cancel, N, z up, same samples"},
        "data": {
            "source": "companion.offline.simulate_payload_hover: default ControlPipeline (conventional low-pass DOB) "
                      "on sitl_stub.sim.Simulator with default StubParams (sensor noise on), hover at (1, 1, 1) m, "
                      f"grasp at {GRASP_TIME_S} s, release {CARRY_TIME_S} s later",
            "d_in_definition": "nominal DOB (Q = z^-1, D = m (1 - z^-1)^2 / Ts^2, m = 1.2 kg) on the flight's "
                               "noise-free true height and applied thrust force, minus its value just before the "
                               "grasp (box-induced part); the flight itself flown on noisy sensors",
            "mass_range_kg": list(MASS_RANGE_KG), "mass_distribution": "uniform",
            "seed": cfg.seed, "set_seed": base + 11, "n_sequences": cfg.n_sequences,
            "split": {k: [v.start, v.stop] for k, v in split.items()},
            "fresh_test_seed": base + 12, "n_fresh": cfg.n_fresh,
            "fresh_test_target": "d_in_clean: the same flights without sensor noise",
        },
        "training": {**asdict(cfg), "loss": "MSE in N^2, transient samples weighted by transient_weight "
                                            "(weights normalised to mean 1)", "grad_clip_norm": 1.0,
                     "lr_schedule": "cosine from lr to 0.05 lr, per step",
                     "selection": "epoch with the lowest validation RMSE", "best_epoch": best_epoch,
                     "history": history[:: max(1, len(history) // 20)] + history[-1:]},
        "metrics": metrics,
        "notes": [
            "Architecture as the paper: one LSTM layer (32 units), a fully connected layer, regression (MSE).",
            "Optimiser: Adam with mini-batches of 64 instead of the paper's plain mini-batch gradient descent "
            "with 256. Measured on this data: batch 256 with Adam, 80 epochs, 148 s of training reached a fresh-"
            "test RMSE of 2.1 % of the mean peak; batch 64, 40 epochs, 89 s reached 0.8 %. Plain gradient "
            "descent does not get near either within the time budget.",
            "Loss: the grasp and release transients weigh 5 times the carry (training.transient_weight), "
            "because the feed-forward acts there; on this data it cut the largest grasp-window error from "
            "5.1 % to 3.1 % of the peak (40 epochs). 60 epochs instead of 40 gained a little more.",
            "The recovered d_in carries the thrust noise of a flight on noisy sensors (about 0.115 N RMS, "
            "5.3 % of the mean peak on the fresh set): that part is not predictable from d_out, so the "
            "acceptance figure (metrics.test.rmse_over_peak) is measured against d_in_clean, the same flight "
            "without sensor noise; metrics.test.rmse_vs_noisy_n next to noise_floor_n shows the model sits "
            "at the noise floor on the noisy target.",
            "What d_in holds besides the box force: the nominal DOB models no motor lag, so it books the lag "
            "between the thrust commanded and the thrust delivered (motor time constant 0.03 s) as disturbance, "
            "most of it in the transients. A nominal tracking system that models the motor lag itself should "
            "be driven by the box force (the predictor's d_out_n) instead: in the noise-free demo flight (seed "
            "1, class 5, companion.demo at this commit) the box-induced grasp peak was 1.5 mm with d_out as "
            "d_p against 6.2 mm with this LSTM's d_p (conventional DOB: 66 mm).",
            "timing_s was measured on a 2-core machine shared with other work; the flights ran in 2 processes.",
        ],
        "timing_s": {"simulate": round(t_sim, 2), "train": round(t_train, 2),
                     "simulate_and_evaluate_test": round(t_test, 2),
                     "total_from_scratch": round(time.perf_counter() - t_start, 2)},
        "machine": {"python": platform.python_version(), "torch": torch.__version__,
                    "processor": platform.processor() or platform.machine(), "threads": cfg.threads,
                    "simulation_workers": cfg.workers},
    }
    if out_dir is not None:
        save_checkpoint(model, out_dir, "lstm", card)
    return model, card


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m models.train cnn|lstm [--seed S] [--epochs N] [--out DIR]``."""
    parser = argparse.ArgumentParser(prog="python -m models.train", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", choices=("cnn", "lstm"), help="which network to train")
    parser.add_argument("--seed", type=int, default=0, help="data and initialisation seed (default 0)")
    parser.add_argument("--epochs", type=int, default=None, help="training epochs (default: the model's)")
    parser.add_argument("--out", type=Path, default=WEIGHTS_DIR, help=f"output directory (default {WEIGHTS_DIR})")
    parser.add_argument("--optimizer", choices=("sgd", "adam"), default=None, help="override the optimiser")
    parser.add_argument("--lr", type=float, default=None, help="override the learning rate")
    parser.add_argument("--n-train", type=int, default=None,
                        help="override the training set size (CNN images; LSTM: flights in the split set)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    size_key = "n_train" if args.model == "cnn" else "n_sequences"
    overrides = {k: v for k, v in (("seed", args.seed), ("epochs", args.epochs), ("optimizer", args.optimizer),
                                   ("lr", args.lr), (size_key, args.n_train)) if v is not None}
    try:
        if args.model == "cnn":
            _, card = train_cnn(CnnTrainConfig(**overrides), args.out)
            m = card["metrics"]
            print(f"cnn: test accuracy {m['test_default']['accuracy']:.4f} (default nuisance), "
                  f"{m['test_strongest']['accuracy']:.4f} (strongest); trained in "
                  f"{card['timing_s']['total_from_scratch']:.0f} s; wrote {args.out / 'cnn.pt'}")
        else:
            _, card = train_lstm(LstmTrainConfig(**overrides), args.out)
            m = card["metrics"]["test"]
            print(f"lstm: test RMSE {m['rmse_n']:.4g} N = {100 * m['rmse_over_peak']:.2f} % of peak; trained in "
                  f"{card['timing_s']['total_from_scratch']:.0f} s; wrote {args.out / 'lstm.pt'}")
    except (ValueError, OSError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
