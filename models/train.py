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
from models.datasets import ImageSet, image_set

__all__ = ["CnnTrainConfig", "confusion_matrix", "evaluate_cnn", "main", "train_cnn"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CnnTrainConfig:
    """CNN training settings.

    Attributes
    ----------
    seed : int, default 0
        Data and initialisation seed. Image set seeds are ``1000 seed + 1`` (train), ``+ 2``
        (validation), ``+ 3`` (test, default nuisance), ``+ 4`` (test, strongest nuisance).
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
    workers: int = 2
    threads: int = 1

    def __post_init__(self) -> None:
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
    train = image_set(cfg.n_train, base + 1, nuisance=cfg.train_nuisance, workers=cfg.workers,
                      progress=_progress("render train", cfg.n_train))
    val = image_set(cfg.n_val, base + 2, nuisance=cfg.train_nuisance, workers=cfg.workers,
                    progress=_progress("render val", cfg.n_val))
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
    metrics = {"val_accuracy_best": best_acc, "test_default": evaluate_cnn(model, test_default),
               "test_strongest": evaluate_cnn(model, test_strong)}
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
                 "test_strongest_seed": base + 4, "n_train": cfg.n_train, "n_val": cfg.n_val,
                 "n_test": cfg.n_test, "train_nuisance": list(cfg.train_nuisance)},
        "training": {**{k: v for k, v in asdict(cfg).items() if k not in ("train_nuisance",)},
                     "loss": "cross-entropy", "lr_schedule": "cosine from lr to 0.05 lr, per step",
                     "selection": "epoch with the best validation accuracy", "best_epoch": best_epoch,
                     "history": history},
        "metrics": metrics,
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
    parser.add_argument("--n-train", type=int, default=None, help="override the training set size")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    overrides = {k: v for k, v in (("seed", args.seed), ("epochs", args.epochs), ("optimizer", args.optimizer),
                                   ("lr", args.lr), ("n_train", args.n_train)) if v is not None}
    try:
        if args.model == "cnn":
            _, card = train_cnn(CnnTrainConfig(**overrides), args.out)
            m = card["metrics"]
            print(f"cnn: test accuracy {m['test_default']['accuracy']:.4f} (default nuisance), "
                  f"{m['test_strongest']['accuracy']:.4f} (strongest); trained in "
                  f"{card['timing_s']['total_from_scratch']:.0f} s; wrote {args.out / 'cnn.pt'}")
        else:
            from models.train_lstm import LstmTrainConfig, train_lstm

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
