"""The robust image-based feed-forward: the plan aligned, scaled and watched in flight.

Pure logic, no I/O. :class:`RobustFeedforward` wraps a
:class:`~companion.control.certificate.FeedforwardPlan` (one sequence from the grasp through
the release, step 0 at the grasp command) and implements the flight loop's ``Feedforward``
protocol (``value(steps_since_grasp, steps_since_release)``) plus ``observe(time_s, output)``,
which the loop calls with every step's :class:`~companion.control.pipeline.ControlOutput`.

What it does with the plan
--------------------------
* **Anticipation** (steps before the grasp command) is flown as planned.
* **Alignment.** After the grasp command the plan runs on schedule while the load seen (the
  summed external-force residual) keeps up with the plan's; when it falls behind, the plan is
  withdrawn (blended to zero) until the load's actual onset is found by
  :class:`~companion.control.sync.OnsetDetector` on the same residual. Once found,
  the plan is indexed from the estimated onset (a late onset no longer pushes the vehicle up
  before the box pulls it down), blended in over ``blend_s``.
* **Adaptation.** The detector's fit keeps refining the onset, the amplitude (the box's mass
  relative to the class's, clipped to ``scale_lo..scale_hi``) and the time scale of the
  transient until ``adapt_fraction`` of the transient has passed; the plan is scaled and
  time-stretched with them.
* **Monitor.** While aligned, the low-passed residual is compared with the adapted predicted
  force; when they differ by more than the noise explains (``monitor_sigma`` standard
  deviations and ``monitor_fraction`` of the predicted load) for ``monitor_hold_s``, the
  feed-forward fades out linearly over ``fade_s`` and the feedback (the DOB) is left alone.
* **Missed grasp.** No onset within ``missed_s`` of the grasp command: the plan is faded out and
  dropped (the release part too).
* **Release.** The same alignment from the release command, with the release's own detector
  (its baseline is the carried load, learnt during the carry).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mavkit.config import check_ranges, param
from companion.control.sync import ForceResidual, OnsetDetector, SyncParams

__all__ = ["RobustFeedforward", "RobustParams"]

_LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class RobustParams:
    """Settings of :class:`RobustFeedforward` (times in s, fractions of the predicted load).

    Attributes
    ----------
    sync : SyncParams
        The onset detector (its ``window_s`` is the armed window).
    hold_s : float
        How far into the *release* transient the plan is played before the release's onset is
        detected. Default 0.05.
    missed_s : float
        No onset this long after the grasp command: a missed grasp. Default 0.8.
    fade_s : float
        Length of the linear fade-out. Default 0.3.
    blend_s : float
        Blend from the held value to the aligned plan. Default 0.1.
    scale_lo, scale_hi : float
        Bounds of the amplitude adaptation. Defaults 0.5, 1.5.
    adapt_fraction : float
        Onset, amplitude and time scale are refitted until this fraction of the (stretched)
        transient has passed. Default 0.6.
    monitor_lpf_hz : float
        Low pass of the monitor's residual and prediction. Default 2.
    monitor_sigma : float
        Monitor threshold in standard deviations of the low-passed residual. Default 6.
    monitor_fraction : float
        Monitor threshold as a fraction of the predicted steady load (the larger of the two
        thresholds applies). Default 0.35.
    monitor_hold_s : float
        The discrepancy must last this long. Default 0.25.
    late_margin_n_steps : float
        Before the onset is detected the plan runs on schedule; it is withdrawn (blended to zero)
        when the load seen, summed over the steps since the command, falls behind the plan's by
        more than this (N times steps; the summed residual is velocity-noise limited, about 2
        N*steps std with the stub's noise) and by half the plan's. Default 4.
    """

    sync: SyncParams = field(default_factory=SyncParams)
    hold_s: float = param(0.05, "s", 0.0, 1.0)
    missed_s: float = param(0.8, "s", 0.0, 5.0, lo_open=True)
    fade_s: float = param(0.3, "s", 0.0, 5.0, lo_open=True)
    blend_s: float = param(0.1, "s", 0.0, 2.0)
    scale_lo: float = param(0.5, "1", 0.0, 1.0)
    scale_hi: float = param(1.5, "1", 1.0, 5.0)
    adapt_fraction: float = param(0.6, "1", 0.0, 1.0)
    monitor_lpf_hz: float = param(2.0, "Hz", 0.0, 50.0, lo_open=True)
    monitor_sigma: float = param(6.0, "1", 1.0, 100.0)
    monitor_fraction: float = param(0.35, "1", 0.0, 1.0)
    monitor_hold_s: float = param(0.25, "s", 0.0, 5.0)
    late_margin_n_steps: float = param(4.0, "N", 0.0, 1000.0)

    def __post_init__(self) -> None:
        check_ranges(self, prefix="robust.")


class _Event:
    """Alignment state of one event (grasp or release)."""

    def __init__(self, detector: OnsetDetector) -> None:
        self.detector = detector
        self.onset = 0.0          # steps after the command (smoothed)
        self.stretch = 1.0
        self.scale = 1.0
        self.aligned_at: int | None = None  # step (after the command) of the detection
        self.frozen = False


class RobustFeedforward:
    """The plan flown with event synchronisation, adaptation and a monitor (module docstring).

    Parameters
    ----------
    plan : FeedforwardPlan
    carry_steps : int
        Planned steps from the grasp command to the release command.
    mass_kg : float
        The companion's vehicle mass, kg.
    motor_time_constant_s : float
        The companion's motor lag, s.
    params : RobustParams, optional
    """

    def __init__(self, plan: Any, carry_steps: int, *, mass_kg: float, motor_time_constant_s: float,
                 params: RobustParams | None = None) -> None:
        self.plan = plan
        self.p = params if params is not None else RobustParams()
        self.ts_s = float(plan.ts_s)
        self.carry_steps = int(carry_steps)
        d_p = np.asarray(plan.d_p_n, dtype=float)
        if not 0 < self.carry_steps < d_p.size:
            raise ValueError(f"carry_steps {carry_steps} outside the plan's d_p ({d_p.size} samples)")
        self._d_p = d_p
        self._d_f = np.asarray(plan.d_f_n, dtype=float)
        self.steady_n = float(d_p[self.carry_steps - 1])
        big = np.abs(d_p[: self.carry_steps]) >= 0.999 * abs(self.steady_n)
        self.transient_steps = int(np.argmax(big)) if big.any() else self.carry_steps
        rel = d_p[self.carry_steps:] - self.steady_n
        step = lambda s: int(round(s / self.ts_s))  # noqa: E731
        self._hold, self._missed, self._fade = step(self.p.hold_s), step(self.p.missed_s), max(step(self.p.fade_s), 1)
        self._blend = max(step(self.p.blend_s), 1)
        self._mon_hold = step(self.p.monitor_hold_s)
        self._lookahead = -int(plan.first_step)
        self.residual = ForceResidual(mass_kg, motor_time_constant_s)
        self.grasp = _Event(OnsetDetector(d_p[: self.carry_steps], self.ts_s, self.p.sync))
        self.release = _Event(OnsetDetector(rel, self.ts_s, self.p.sync))
        self._alpha = 1.0 - math.exp(-2.0 * math.pi * self.p.monitor_lpf_hz * self.ts_s)
        self._res_lpf = 0.0
        self._pred_lpf = 0.0
        self._mon_count = 0
        self._fade_from: int | None = None  # the absolute step the fade started
        self._step = 0                        # absolute step counter (value calls)
        self._g: int | None = None
        self._r: int | None = None
        self._last_value = 0.0
        self._held_value = 0.0
        self.dropped = False
        self.events: list[tuple[float, str]] = []
        self._t = math.nan
        self._bias_n, self._sigma_n = 0.0, 0.0
        self._late = False
        self._c_obs = 0.0
        self._c_plan = 0.0

    # ------------------------------------------------------------------ indexing
    def _interp(self, arr: np.ndarray, offset: int, i: float) -> float:
        """``arr`` at fractional plan step ``i`` (``offset``: plan step of ``arr[0]``), zero outside."""
        x = i - offset
        if x < 0 or x > arr.size - 1:
            return 0.0
        k = int(math.floor(x))
        f = x - k
        return float(arr[k] if f == 0 or k + 1 >= arr.size else arr[k] * (1 - f) + arr[k + 1] * f)

    def _plan_step(self) -> tuple[float, float]:
        """(plan step to fly, amplitude) for the current step; plan step 0 = grasp command."""
        g, r = self._g, self._r
        ev_g = self.grasp
        if r is None:
            if g < 0:
                return float(g), 1.0
            if ev_g.aligned_at is None:
                return (float(g) if not self._late else 0.0), 1.0
            if g >= self.carry_steps - self._lookahead:   # the release's anticipation, as planned
                return float(g), ev_g.scale
            i = (g - ev_g.onset) / ev_g.stretch
            return float(min(max(i, 0.0), self.carry_steps - self._lookahead)), ev_g.scale
        ev_r = self.release
        if ev_r.aligned_at is None:
            return float(self.carry_steps + min(r, self._hold)), ev_g.scale
        return float(self.carry_steps + max((r - ev_r.onset) / ev_r.stretch, 0.0)), ev_g.scale

    # ------------------------------------------------------------------ Feedforward protocol
    def value(self, steps_since_grasp: int | None, steps_since_release: int | None) -> float:
        """``d_f`` (N) at this step (see :class:`companion.flight.Feedforward`)."""
        self._step += 1
        self._g, self._r = steps_since_grasp, steps_since_release
        if steps_since_grasp is None or self.dropped:
            self._last_value = 0.0
            return 0.0
        i, scale = self._plan_step()
        target = scale * self._interp(self._d_f, self.plan.first_step, i)
        ev = self.grasp if steps_since_release is None else self.release
        since = steps_since_grasp if steps_since_release is None else steps_since_release
        if ev is self.grasp and self._late and ev.aligned_at is None:
            target = self._held_value * max(0.0, 1.0 - 1.0 / self._blend)
            self._held_value = target
        elif ev.aligned_at is not None and since - ev.aligned_at < self._blend:
            w = (since - ev.aligned_at + 1) / self._blend
            target = (1.0 - w) * self._held_value + w * target
        elif ev.aligned_at is None:
            self._held_value = target
        if self._fade_from is not None:
            k = (self._step - self._fade_from) / self._fade
            if k >= 1.0:
                self.dropped = True
                target = 0.0
            else:
                target *= 1.0 - k
        self._last_value = target
        return target

    def _start_fade(self, why: str) -> None:
        if self._fade_from is None:
            self._fade_from = self._step
            self.events.append((self._t, why))
            _LOG.warning("feed-forward fading out: %s", why)

    # ------------------------------------------------------------------ measurements
    def observe(self, time_s: float, output: Any) -> None:
        """Feed one step's ControlOutput (``vz_m_s``, ``u_applied_n``, ``valid``, ``observer_active``)."""
        self._t = float(time_s)
        if not getattr(output, "valid", False):
            return
        res = self.residual.update(time_s, output.vz_m_s, output.u_applied_n)
        if res is None or not getattr(output, "observer_active", True):
            return
        g, r = self._g, self._r
        if self.dropped or g is None:
            self.grasp.detector.calibrate(res)
            return
        if r is None:
            self._observe_event(self.grasp, g, res, "grasp")
            if self.grasp.aligned_at is not None and g > self.grasp.onset + 1.5 * self.transient_steps * self.grasp.stretch:
                self.release.detector.calibrate(res)      # learn the carried load's level
        else:
            if self.grasp.detector.armed:
                self.grasp.detector.disarm()
            self._observe_event(self.release, r, res, "release")
        if self._fade_from is None and (self.grasp.aligned_at is not None):
            self._monitor(res)

    def _observe_event(self, ev: _Event, since: int, res: float, name: str) -> None:
        det = ev.detector
        if since < 0:
            det.calibrate(res)
            return
        if not det.armed and ev.aligned_at is None:
            det.arm()
            if name == "grasp":  # the monitor's baseline: the residual in the hover before the grasp
                self._bias_n, self._sigma_n = det.mean_n, det.sigma_n
        if name == "grasp" and ev.aligned_at is None and not self._late:
            # optimistic: the plan runs on schedule while the load seen keeps up with it
            self._c_obs += res - self._bias_n
            self._c_plan += self._interp(self._d_p, 0, float(since))
            lag = (self._c_obs - self._c_plan) * (-1.0 if self.steady_n < 0 else 1.0)
            if lag > max(self.p.late_margin_n_steps, 0.5 * abs(self._c_plan)):
                self._late = True
                self.events.append((self._t, f"load late: {abs(self._c_obs):.1f} of the planned "
                                    f"{abs(self._c_plan):.1f} N*steps seen; plan withdrawn until the onset"))
        if det.armed:
            found = det.update(res)
            if found is not None:
                ev.aligned_at = since
                ev.onset, ev.stretch = float(found.onset_step), found.stretch
                ev.scale = self._clip(found.scale) if name == "grasp" else ev.scale
                self.events.append((self._t, f"{name} onset detected {since - found.onset_step} steps after it "
                                    f"began ({found.onset_step} after the command), scale {found.scale:.2f}, "
                                    f"stretch {found.stretch:.2f}"))
            elif ev.aligned_at is not None and not ev.frozen and det.best is not None:
                b = det.best
                if since - ev.onset > self.p.adapt_fraction * self.transient_steps * ev.stretch:
                    ev.frozen = True
                    det.disarm()
                else:
                    ev.onset += 0.3 * (b.onset_step - ev.onset)
                    ev.stretch += 0.3 * (b.stretch - ev.stretch)
                    if name == "grasp":
                        ev.scale += 0.3 * (self._clip(b.scale) - ev.scale)
        if ev.aligned_at is None and since >= self._missed:
            det.disarm()
            if name == "grasp":
                self._start_fade(f"no load onset within {self.p.missed_s:.2f} s of the grasp command: missed grasp")
            else:
                self._start_fade(f"no release within {self.p.missed_s:.2f} s of the release command")

    def _clip(self, scale: float) -> float:
        return min(max(scale, self.p.scale_lo), self.p.scale_hi)

    def _predicted_force(self) -> float:
        i, scale = self._plan_step()
        return scale * self._interp(self._d_p, 0, i)

    def _monitor(self, res: float) -> None:
        if self._r is not None and self.release.aligned_at is None:
            return  # between the release command and its onset: the alignment logic decides
        a = self._alpha
        self._res_lpf += a * ((res - self._bias_n) - self._res_lpf)
        self._pred_lpf += a * (self._predicted_force() - self._pred_lpf)
        sigma_lpf = self._sigma_n * math.sqrt(a / (2.0 - a))
        limit = max(self.p.monitor_sigma * sigma_lpf, self.p.monitor_fraction * abs(self.steady_n))
        if abs(self._res_lpf - self._pred_lpf) > limit:
            self._mon_count += 1
            if self._mon_count > self._mon_hold:
                self._start_fade(f"measured disturbance {self._res_lpf:.2f} N left the prediction "
                                 f"{self._pred_lpf:.2f} N by more than {limit:.2f} N")
        else:
            self._mon_count = 0

    def summary(self) -> dict:
        """JSON-ready state: alignment, scale, stretch, fade and the events."""
        return {"grasp_onset_steps": self.grasp.onset if self.grasp.aligned_at is not None else None,
                "grasp_detected_at_steps": self.grasp.aligned_at, "scale": self.grasp.scale,
                "stretch": self.grasp.stretch,
                "release_onset_steps": self.release.onset if self.release.aligned_at is not None else None,
                "release_detected_at_steps": self.release.aligned_at, "dropped": self.dropped,
                "faded": self._fade_from is not None, "events": list(self.events)}
