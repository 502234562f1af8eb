"""The paper's weight-class CNN and the one image preprocessing used by training and inference.

Architecture (paper, Section 3.1): convolution -> ReLU -> max-pooling -> fully connected ->
softmax -> classification. :class:`BoxCnn` is exactly that with one convolution block; the
softmax is applied by :func:`predict_proba` (training uses the logits with cross-entropy, which
is the same loss as softmax + classification output).

Preprocessing (:func:`preprocess`, the single function that turns any decoded OpenCV image into
the network input, used by ``models.training.datasets`` for training and by the predictor for
inference) lives in the torch-free :mod:`models.image` and is re-exported here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from models.image import CHANNEL_MEAN, CHANNEL_STD, INPUT_SIZE_PX, ImageError, decode_image, preprocess

__all__ = [
    "CHANNEL_MEAN",
    "CHANNEL_STD",
    "INPUT_SIZE_PX",
    "BoxCnn",
    "CnnConfig",
    "ImageError",
    "decode_image",
    "predict_proba",
    "preprocess",
]


@dataclass(frozen=True)
class CnnConfig:
    """Shape of :class:`BoxCnn`.

    Attributes
    ----------
    n_classes : int, default 5
        Output classes (weight classes k = 1..5). Range >= 2.
    conv_channels : int, default 16
        Filters of the convolution layer. Range 1..256.
    kernel_px : int, default 5
        Convolution kernel side (odd, 'same' padding). Range 1..11.
    pool_px : int, default 8
        Max-pooling window and stride. Must divide ``input_px``.
    input_px : int, default 64
        Input image side (must equal :data:`INPUT_SIZE_PX` for the shipped preprocessing).
    """

    n_classes: int = 5
    conv_channels: int = 16
    kernel_px: int = 5
    pool_px: int = 8
    input_px: int = INPUT_SIZE_PX

    def __post_init__(self) -> None:
        if self.n_classes < 2:
            raise ValueError(f"n_classes must be >= 2, got {self.n_classes}")
        if not 1 <= self.conv_channels <= 256:
            raise ValueError(f"conv_channels must be in 1..256, got {self.conv_channels}")
        if self.kernel_px % 2 != 1 or not 1 <= self.kernel_px <= 11:
            raise ValueError(f"kernel_px must be odd in 1..11, got {self.kernel_px}")
        if self.pool_px < 1 or self.input_px % self.pool_px:
            raise ValueError(f"pool_px ({self.pool_px}) must divide input_px ({self.input_px})")


class BoxCnn(nn.Module):
    """conv -> ReLU -> max-pool -> fully connected (logits); softmax in :func:`predict_proba`."""

    def __init__(self, config: CnnConfig = CnnConfig()) -> None:
        super().__init__()
        self.config = config
        c = config
        self.conv = nn.Conv2d(3, c.conv_channels, c.kernel_px, padding=c.kernel_px // 2)
        self.relu = nn.ReLU()
        self.pool = nn.MaxPool2d(c.pool_px)
        side = c.input_px // c.pool_px
        self.fc = nn.Linear(c.conv_channels * side * side, c.n_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits ``(batch, n_classes)`` for inputs ``(batch, 3, input_px, input_px)``."""
        x = self.pool(self.relu(self.conv(x)))
        return self.fc(torch.flatten(x, 1))


def predict_proba(model: BoxCnn, batch: np.ndarray | torch.Tensor) -> np.ndarray:
    """Softmax class probabilities ``(batch, n_classes)`` for preprocessed inputs."""
    x = torch.as_tensor(batch, dtype=torch.float32)
    if x.ndim == 3:
        x = x[None]
    with torch.inference_mode():
        return torch.softmax(model(x), dim=1).numpy()
