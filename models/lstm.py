"""The paper's disturbance LSTM: output-disturbance sequence -> input-disturbance sequence.

Architecture (paper, Section 3.2): an LSTM layer, a fully connected layer and a regression
output, sequence to sequence. The input at step ``k`` is the output disturbance ``d_out(k)``
(the box's force on the drone, N, z up, 100 Hz), the output is the input disturbance
``d_in(k)`` (what a DOB must cancel at the thrust input, N, z up). Both are divided by
``scale_n`` inside the module so that the LSTM sees numbers of order one; callers work in
newtons.

:func:`output_disturbance_profile` is the paper's "output disturbance profile" built from a
mass: the box's weight builds up over the payload transient after the grasp (sample 0 = the
grasp command), is carried for ``t_carry_s``, and falls off over the transient after the
release, using the stub's own :func:`sitl_stub.payload.load_fraction`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from sitl_stub.payload import load_fraction

__all__ = ["DisturbanceLstm", "LstmConfig", "output_disturbance_profile", "predict_sequence"]

#: Gravity used for the box weight (m/s^2), the project's default.
GRAVITY_M_S2 = 9.81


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


def output_disturbance_profile(mass_kg: float, *, t_carry_s: float = 10.0, transient_s: float = 1.0,
                               sample_time_s: float = 0.01, n_samples: int | None = None,
                               gravity_m_s2: float = GRAVITY_M_S2) -> np.ndarray:
    """The box's force on the drone from the grasp command on: ``d_out = -m g (f(t) - f(t - t_carry))``.

    Parameters
    ----------
    mass_kg : float
        Box mass (kg, >= 0).
    t_carry_s : float, default 10.0
        Time from the grasp command to the release command (s, > 0).
    transient_s : float, default 1.0
        Length of the load build-up / fall-off (s, > 0), as the stub's payload transient.
    sample_time_s : float, default 0.01
        Sample period (s, > 0); sample ``i`` is at ``i * sample_time_s`` after the grasp command.
    n_samples : int, optional
        Length; default covers grasp to release plus one transient
        (``round((t_carry_s + transient_s) / sample_time_s)``, 1100 for the defaults).
    gravity_m_s2 : float, default 9.81

    Returns
    -------
    numpy.ndarray
        ``(n_samples,)`` newtons, z up (a hanging box is negative).
    """
    for name, v in (("t_carry_s", t_carry_s), ("transient_s", transient_s), ("sample_time_s", sample_time_s)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive number, got {v}")
    if not (math.isfinite(mass_kg) and mass_kg >= 0):
        raise ValueError(f"mass_kg must be a finite number >= 0, got {mass_kg}")
    if n_samples is None:
        n_samples = int(round((t_carry_s + transient_s) / sample_time_s))
    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    t = np.arange(n_samples) * sample_time_s
    carried = np.asarray(load_fraction(t, transient_s)) - np.asarray(load_fraction(t - t_carry_s, transient_s))
    return -mass_kg * gravity_m_s2 * carried
