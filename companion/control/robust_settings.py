"""Settings of the robust feed-forward (``[pipeline.robust]`` in a ``companion fly --config`` TOML file).

Kept apart from :mod:`companion.control.robust` so that the pipeline's configuration can hold them
without importing the feed-forward's numerics (scipy and slycot among them).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from mavkit.config import check_ranges, param
from companion.control.sync import SyncParams

__all__ = ["RobustParams"]


@dataclass(frozen=True)
class RobustParams:
    """Settings of :class:`RobustFeedforward` (times in s, fractions of the predicted load).

    Attributes
    ----------
    sync : SyncParams
        The onset detector (its ``window_s`` is the armed window). Default threshold 12 (not
        the detector's 30): the feed-forward waits for the detection, a false alarm costs only
        on a missed grasp, a late detection on every grasp. The amplitude is bounded to
        ``[0.3, 1.5]`` of the prediction (``max_scale``): without the bound a late onset with a
        huge amplitude explains a noise spike on the ramp's flat start, and the onset estimate at
        the detection runs late.
    missed_s : float
        No onset this long after the grasp command: a missed grasp. Default 0.8, range (0, 5].
    onset_tolerance_s : float
        A detected onset this close to the current hypothesis changes nothing. Default 0.08 (the
        onset estimate's spread on the calibrated sensor noise is several steps).
    scale_lo, scale_hi : float
        Bounds of the flown amplitude (grasp and carry). Defaults 0.5, 1.5.
    amplitude_sigma_n, amplitude_sigma_fraction : float
        The prior on the load's amplitude about the prediction: standard deviation
        ``hypot(amplitude_sigma_n, amplitude_sigma_fraction * |predicted load|)`` (N). The refits
        take the amplitude's posterior mode under this prior: early in the ramp the prediction,
        the measured one as the transient unfolds. Defaults 0.4 N (a box's mass within about
        0.04 kg of its class) and 0.08 (the thrust and mass model); ranges [0, 100] N, [0, 1].
    scale_tolerance : float
        A refitted amplitude this close to the flown one changes nothing (no re-plan). Default
        0.05, range [0, 1].
    offset_fade_s : float
        The flown grasp level minus the carried load (absorbed by the DOB in the carry) is kept
        through the release and faded out linearly over this long, starting a transient plus
        ``settle_s`` after the release onset. Default 3 s, range (0, 60].
    adapt_fraction : float
        The onset and time scale are refitted every ``refit_every_s`` after the detection until
        this fraction of the (predicted) transient has passed since the detection. Default 1.2.
    refit_every_s : float
        Period of the refits, s. Default 0.1.
    late_margin_n_steps : float
        "Late" needs the summed residual since the command to fall behind the plan's by more than
        this (N times steps; its noise is about 2 N*steps with the stub's) ... Default 6.
    late_fraction : float
        ... and by more than this fraction of the plan's. Default 0.5.
    correction_s : float
        Length of the correction after a re-plan. Default 1.5, range (0, 10].
    error_horizon_s : float
        Horizon of the error it minimises. Default 3.0, range (0, 20].
    correction_weight_m_n : float
        Regularisation ``w`` of a grasp's re-plans (m per N: 1 N of correction costs as much as
        ``w`` metres of error), from the onset's detection through the carry. Default 0.003,
        range [0, 1]. Re-chosen when cdob's order-3 type-3 Q had halved the box-induced errors the
        correction works on (0.01 had been set against the earlier cdob). On the default world,
        N = 200, median ratio against cdob on seeds 7 / 3 / 11 / 19 / 23: 0.72 / 0.73 / 0.71 /
        0.70 / 0.69 at 0.01, 0.70 / 0.70 / 0.67 / 0.68 / 0.66 at 0.003, 0.70 / 0.70 / 0.66 / 0.68
        / 0.66 at 0.002; worse than cdob in at most 0.5 % of samples on each. Held out, seeds 31
        / 37: 0.71 / 0.66 at 0.01, 0.68 / 0.62 at 0.003 (worse in 0 / 0 % and 0.5 / 0 %). The one
        sample worse by more than 10 % (seed 7's class-1 box classified as class 2) goes from
        1.53x to 1.94x: a stronger correction of a wrong amplitude.
    release_correction_weight_m_n : float
        The same for the release's re-plans. Default 0.01, range [0, 1]. At 0.003 the campaign's
        medians drop by another 0.01-0.04, but a ramp taken for a strap cut is then corrected
        with 2.4 N instead of 1.1 N in the 0.16 s before the monitor rejects the cut, and the
        rescued flight keeps the blind one's error (6.7 mm against 6.8 mm blind and 3.1 mm cdob,
        ``tests/companion/test_robust_monitor.py``; 3.4 mm at 0.01).
    refit_stretches : tuple of float
        Time-scale factors of the transient tried by the refit. Default (0.5 .. 1.5).
    stretch_evidence : float
        Another stretch or ramp shape than the one flown is taken only if it lowers the fit's cost
        (squared error over the residual's variance, plus the amplitude prior) by more than this.
        Default 4, range [0, 1e6]. Chosen on the default world (N = 200, seeds 7 and 3: the
        median ratio against cdob 0.56 -> 0.52 and 0.55 -> 0.51 from 20, worse fractions equal or
        lower; 1 lets the hypothesis chatter) and checked on seed 11 (0.57 -> 0.52, worse 1 %
        both).
    settle_s : float
        After the (refitted) transient plus this, the carry is settled. Default 0.5 s.
    carry_average_s : float
        The carried load (the release's amplitude) is the residual's mean over this. Default 1.0 s.
    release_window_s : float
        The release detectors (the plan's ramp, a step: a strap cut) stay armed this long after
        the release command. Default 1.5 s.
    step_max_lag_s : float
        A release is a step (the strap cut) only if the step template's detection comes at most
        this long after its onset estimate. Default 0.06 s.
    kernel_s : float
        Length of the plan's load -> ``d_f`` impulse response used to re-plan. Default 8 s.
    min_snr : float
        A predicted load below this many standard deviations of the residual (estimated in the
        hover before the grasp) is too small to time: fly the feedback loop only. Default 5
        (measured on the default world, N = 200, seeds 7 / 3 / 11 / 19, the last not used to
        choose: at 3 idob was worse than cdob in 1.5 / 0.5 / 1.0 / 1.0 % of samples, at 5 in
        0.5 / 0 / 0 / 0 %, the one left a misclassified box; the median ratio 0.53 -> 0.58,
        0.51 -> 0.59, 0.52 -> 0.56, 0.50 -> 0.53; all against the earlier order-4 cdob). With
        cdob's order-3 type-3 Q, seed 7: at 3 / 4 / 5 worse in 2.0 / 1.0 / 0.5 %, median 0.68 /
        0.69 / 0.72. Range [0, 100].
    absent_scale : float
        A carried load (measured in the settled carry) below this fraction of the predicted one:
        the detection was a false alarm on a missed grasp, cancel. Default 0.4.
    monitor : bool
        Run the monitor (module docstring, "broken"). Default True.
    monitor_tolerance : float
        The hypothesis is too far when its squared innovation exceeds this fraction of the
        feedback baseline's (:func:`~companion.control.sync.feedforward_harm`). Default 1 (the
        feed-forward adds error): below 1 it also drops a hypothesis that under-predicts a fast
        ramp early on and still helps (measured, 0.5: five class-5 exponential grasps flown at
        the baseline's peak instead of 0.4-0.56 of it), range [0, 1].
    monitor_threshold : float
        The statistic :func:`~companion.control.sync.feedforward_harm` (standard deviations) above
        which the hypothesis is dropped. Default 3, range [0.5, 100].
    wait_for_evidence : bool
        Fly nothing of the grasp (release) part before its onset is detected (default True): the
        onset is unannounced (0-0.4 s after the command in the warehouse), a plan flown on
        schedule for a load that comes late or never costs more than the correction after the
        detection; False flies the plan on schedule and re-plans on evidence. Measured against a
        hedge (the plan for the load's prior mean, onset uniform over 0-0.4 s after the command,
        flown until the detection, then re-planned): campaign seed 7, N = 200, median ratio 0.707
        (0.717 waiting), worse than cdob in 3.5 % of samples (0.5 %), missed grasps 1.15x cdob's
        peak (1.0): waiting stays.
    """

    sync: SyncParams = field(default_factory=lambda: SyncParams(threshold=12.0, max_scale=1.5))
    missed_s: float = param(0.8, "s", 0.0, 5.0, lo_open=True)
    onset_tolerance_s: float = param(0.08, "s", 0.0, 1.0)
    scale_lo: float = param(0.5, "1", 0.0, 1.0)
    scale_hi: float = param(1.5, "1", 1.0, 5.0)
    amplitude_sigma_n: float = param(0.4, "N", 0.0, 100.0)
    amplitude_sigma_fraction: float = param(0.08, "1", 0.0, 1.0)
    scale_tolerance: float = param(0.05, "1", 0.0, 1.0)
    offset_fade_s: float = param(3.0, "s", 0.0, 60.0, lo_open=True)
    adapt_fraction: float = param(1.2, "1", 0.0, 5.0)
    refit_every_s: float = param(0.1, "s", 0.0, 5.0, lo_open=True)
    late_margin_n_steps: float = param(6.0, "N", 0.0, 1000.0)
    late_fraction: float = param(0.5, "1", 0.0, 1.0)
    correction_s: float = param(1.5, "s", 0.0, 10.0, lo_open=True)
    error_horizon_s: float = param(3.0, "s", 0.0, 20.0, lo_open=True)
    correction_weight_m_n: float = param(0.003, "m/N", 0.0, 1.0)
    release_correction_weight_m_n: float = param(0.01, "m/N", 0.0, 1.0)
    refit_stretches: tuple[float, ...] = (0.5, 0.7, 0.85, 1.0, 1.2, 1.5)
    stretch_evidence: float = param(4.0, "1", 0.0, 1e6)
    settle_s: float = param(0.5, "s", 0.0, 10.0)
    carry_average_s: float = param(1.0, "s", 0.0, 10.0, lo_open=True)
    release_window_s: float = param(1.5, "s", 0.0, 5.0, lo_open=True)
    step_max_lag_s: float = param(0.06, "s", 0.0, 1.0)
    kernel_s: float = param(8.0, "s", 0.0, 60.0, lo_open=True)
    monitor: bool = True
    monitor_tolerance: float = param(1.0, "1", 0.0, 1.0)
    monitor_threshold: float = param(3.0, "1", 0.5, 100.0)
    wait_for_evidence: bool = True
    min_snr: float = param(5.0, "1", 0.0, 100.0)
    absent_scale: float = param(0.4, "1", 0.0, 1.0)

    def __post_init__(self) -> None:
        check_ranges(self, prefix="robust.")
        if self.error_horizon_s < self.correction_s:
            raise ValueError("robust.error_horizon_s must be >= robust.correction_s")
        if not self.refit_stretches or not all(0.2 <= s <= 5.0 for s in self.refit_stretches):
            raise ValueError("robust.refit_stretches must be a non-empty tuple of factors in [0.2, 5]")
