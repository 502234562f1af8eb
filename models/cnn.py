"""The paper's weight-class CNN and the one image preprocessing used by training and inference.

Architecture (paper, Section 3.1): convolution -> ReLU -> max-pooling -> fully connected ->
softmax -> classification. :class:`BoxCnn` is exactly that with one convolution block by default;
an optional second block (convolution -> ReLU -> max-pooling, :attr:`CnnConfig.conv2_channels`)
goes between the first and the fully connected layer. The softmax is applied by
:func:`predict_proba` (training uses the logits with cross-entropy, which is the same loss as
softmax + classification output).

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
        Filters of the (first) convolution layer. Range 1..256.
    kernel_px : int, default 5
        Convolution kernel side (odd, 'same' padding). Range 1..11.
    pool_px : int, default 8
        Max-pooling window and stride. Must divide ``input_px``.
    input_px : int, default 64
        Input image side (px). :func:`models.image.preprocess` resizes a photo to it
        (``input_px=``); both classifiers pass the card's value. The paper's network takes
        :data:`INPUT_SIZE_PX`.
    conv2_channels : int, default 0
        Filters of an optional second convolution block (convolution -> ReLU -> max-pool) after
        the first one's pooling; 0 (the paper's network) leaves it out. Range 0..256.
    conv2_kernel_px : int, default 3
        Second convolution's kernel side (odd, 'same' padding). Range 1..11.
    pool2_px : int, default 2
        Second block's max-pooling window and stride. Must divide ``input_px // pool_px``.
    """

    n_classes: int = 5
    conv_channels: int = 16
    kernel_px: int = 5
    pool_px: int = 8
    input_px: int = INPUT_SIZE_PX
    conv2_channels: int = 0
    conv2_kernel_px: int = 3
    pool2_px: int = 2

    def __post_init__(self) -> None:
        if self.n_classes < 2:
            raise ValueError(f"n_classes must be >= 2, got {self.n_classes}")
        if not 1 <= self.conv_channels <= 256:
            raise ValueError(f"conv_channels must be in 1..256, got {self.conv_channels}")
        if self.kernel_px % 2 != 1 or not 1 <= self.kernel_px <= 11:
            raise ValueError(f"kernel_px must be odd in 1..11, got {self.kernel_px}")
        if self.pool_px < 1 or self.input_px % self.pool_px:
            raise ValueError(f"pool_px ({self.pool_px}) must divide input_px ({self.input_px})")
        if not 0 <= self.conv2_channels <= 256:
            raise ValueError(f"conv2_channels must be in 0..256 (0: no second block), got {self.conv2_channels}")
        if self.conv2_channels:
            if self.conv2_kernel_px % 2 != 1 or not 1 <= self.conv2_kernel_px <= 11:
                raise ValueError(f"conv2_kernel_px must be odd in 1..11, got {self.conv2_kernel_px}")
            pooled = self.input_px // self.pool_px
            if self.pool2_px < 1 or pooled % self.pool2_px:
                raise ValueError(f"pool2_px ({self.pool2_px}) must divide input_px // pool_px ({pooled})")

    @property
    def feature_side(self) -> int:
        """Side (px) of the feature map the fully connected layer reads."""
        side = self.input_px // self.pool_px
        return side // self.pool2_px if self.conv2_channels else side

    @property
    def feature_channels(self) -> int:
        """Channels of the feature map the fully connected layer reads."""
        return self.conv2_channels or self.conv_channels


class BoxCnn(nn.Module):
    """conv -> ReLU -> max-pool [-> conv2 -> ReLU -> max-pool] -> fully connected (logits).

    The bracketed block exists only with ``config.conv2_channels > 0``; the softmax is applied in
    :func:`predict_proba`.
    """

    def __init__(self, config: CnnConfig = CnnConfig()) -> None:
        super().__init__()
        self.config = config
        c = config
        self.conv = nn.Conv2d(3, c.conv_channels, c.kernel_px, padding=c.kernel_px // 2)
        self.relu = nn.ReLU()
        self.pool = nn.MaxPool2d(c.pool_px)
        if c.conv2_channels:
            self.conv2 = nn.Conv2d(c.conv_channels, c.conv2_channels, c.conv2_kernel_px,
                                   padding=c.conv2_kernel_px // 2)
            self.pool2 = nn.MaxPool2d(c.pool2_px)
        self.fc = nn.Linear(c.feature_channels * c.feature_side ** 2, c.n_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits ``(batch, n_classes)`` for inputs ``(batch, 3, input_px, input_px)``."""
        x = self.pool(self.relu(self.conv(x)))
        if self.config.conv2_channels:
            x = self.pool2(self.relu(self.conv2(x)))
        return self.fc(torch.flatten(x, 1))


def predict_proba(model: BoxCnn, batch: np.ndarray | torch.Tensor) -> np.ndarray:
    """Softmax class probabilities ``(batch, n_classes)`` for preprocessed inputs."""
    x = torch.as_tensor(batch, dtype=torch.float32)
    if x.ndim == 3:
        x = x[None]
    with torch.inference_mode():
        return torch.softmax(model(x), dim=1).numpy()
