"""The paper's disturbance LSTM: output-disturbance sequence -> input-disturbance sequence.

Architecture (paper, Section 3.2): an LSTM layer, a fully connected layer and a regression
output, sequence to sequence. The input at step ``k`` is the output disturbance ``d_out(k)``
(the box's force on the drone, N, z up, 100 Hz), the output is the input disturbance
``d_in(k)`` (what a DOB must cancel at the thrust input, N, z up). Both are divided by
``scale_n`` inside the module so that the LSTM sees numbers of order one; callers work in
newtons.

The output-disturbance profile fed to it is built by the companion from the predicted mass and
its own prior about the load (``companion.control.profile.DisturbanceProfile``); this module holds
only the network.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

__all__ = ["DisturbanceLstm", "LstmConfig", "predict_sequence"]


@dataclass(frozen=True)
class LstmConfig:
    """Shape of :class:`DisturbanceLstm`.

    Attributes
    ----------
    hidden : int, default 32
        LSTM hidden units. Range 1..512.
    scale_n : float, default 10.0
        Newtons per unit of the network's internal signals (> 0).
    """

    hidden: int = 32
    scale_n: float = 10.0

    def __post_init__(self) -> None:
        if not 1 <= self.hidden <= 512:
            raise ValueError(f"hidden must be in 1..512, got {self.hidden}")
        if not (math.isfinite(self.scale_n) and self.scale_n > 0):
            raise ValueError(f"scale_n must be > 0, got {self.scale_n}")


class DisturbanceLstm(nn.Module):
    """LSTM layer -> fully connected -> regression, applied at every time step."""

    def __init__(self, config: LstmConfig = LstmConfig()) -> None:
        super().__init__()
        self.config = config
        self.lstm = nn.LSTM(input_size=1, hidden_size=config.hidden, batch_first=True)
        self.fc = nn.Linear(config.hidden, 1)

    def forward(self, d_out_n: torch.Tensor) -> torch.Tensor:
        """``(batch, steps)`` output disturbance (N) -> ``(batch, steps)`` input disturbance (N)."""
        h, _ = self.lstm((d_out_n / self.config.scale_n).unsqueeze(-1))
        return self.fc(h).squeeze(-1) * self.config.scale_n


def predict_sequence(model: DisturbanceLstm, d_out_n: np.ndarray) -> np.ndarray:
    """Run the LSTM on one sequence (``(steps,)``, N) or a batch (``(batch, steps)``); returns N."""
    x = torch.as_tensor(np.asarray(d_out_n, np.float32))
    single = x.ndim == 1
    if single:
        x = x[None]
    with torch.inference_mode():
        y = model(x).numpy().astype(np.float64)
    return y[0] if single else y
