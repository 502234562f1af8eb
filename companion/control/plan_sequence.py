"""A feed-forward plan's sequences, what flying it needs (pure, light: NumPy only).

:class:`~companion.control.certificate.FeedforwardPlan` is a :class:`PlanSequence` plus what its
synthesis produced (the learning filter, its certificate, the predicted errors), whose modules
import scipy.optimize and slycot. A flight needs only the sequences: :meth:`PlanSequence.sequence` strips
the rest, so a campaign worker that receives a plan never imports the synthesis stack (about 1 s
of start-up per worker).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["PlanSequence"]


@dataclass(frozen=True)
class PlanSequence:
    """The feed-forward for one delivery (grasp through release), as sequences.

    Attributes
    ----------
    ts_s : float
        Control period, s.
    first_step : int
        Control step of ``d_f_n[0]``, counted from the step at which the grasp command is
        sent (step 0); ``-p`` for a look-ahead filter, 0 for a causal one.
    d_f_n : tuple of float
        Feed-forward force, N, paper sign (``u1 = u_bar - d_hat - d_f``).
    d_p_n : tuple of float
        The predicted input disturbance it was designed for (N, from step 0, tail included).
    """

    ts_s: float
    first_step: int
    d_f_n: tuple[float, ...]
    d_p_n: tuple[float, ...]
    _array: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_array", np.asarray(self.d_f_n, dtype=float))

    @property
    def last_step(self) -> int:
        """Control step of the plan's last sample."""
        return self.first_step + len(self.d_f_n) - 1

    def feedforward_at(self, step: int) -> float:
        """``d_f`` (N) at control step ``step`` (grasp command = 0); zero outside the plan."""
        i = step - self.first_step
        if 0 <= i < self._array.size:
            return float(self._array[i])
        return 0.0

    def feedforward_window(self, start_step: int, n_steps: int) -> np.ndarray:
        """``d_f`` for steps ``start_step .. start_step + n_steps - 1`` (zeros outside the plan)."""
        out = np.zeros(int(n_steps))
        lo = max(start_step, self.first_step)
        hi = min(start_step + n_steps, self.last_step + 1)
        if hi > lo:
            out[lo - start_step:hi - start_step] = self._array[lo - self.first_step:hi - self.first_step]
        return out

    def sequence(self) -> "PlanSequence":
        """The sequences alone (a plain :class:`PlanSequence`, whatever subclass this is)."""
        return PlanSequence(self.ts_s, self.first_step, self.d_f_n, self.d_p_n)
