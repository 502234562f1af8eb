"""Onset detection (companion.control.sync) on the stub's simulator, in process."""

from __future__ import annotations

import numpy as np
import pytest

from companion.control.pipeline import PipelineConfig
from companion.control.profile import DisturbanceProfile
from companion.control.sync import ForceResidual, OnsetDetector, SyncParams
from lab.inprocess import simulate_payload_hover

CFG = PipelineConfig()
TS = CFG.sample_time_s


class Recorder:
    """A zero feed-forward that records the force residual of every step."""

    def __init__(self) -> None:
        self.fr = ForceResidual(CFG.vehicle.mass_kg, CFG.vehicle.motor_time_constant_s)
        self.r: list[float] = []

    def value(self, g, r):
        return 0.0

    def observe(self, t, out):
        v = self.fr.update(t, out.vz_m_s, out.u_applied_n)
        self.r.append(np.nan if v is None else v)


def residual(mass_kg: float, delay_s: float, seed: int = 1) -> np.ndarray:
    rec = Recorder()
    simulate_payload_hover(CFG, seed=seed, payload_mass_kg=mass_kg, feedforward=rec, load_delay_s=delay_s,
                           t_release_s=None, duration_s=7.0)
    return np.asarray(rec.r)


def run_detector(r: np.ndarray, mass_kg: float, k_cmd: int = 500, params: SyncParams | None = None):
    det = OnsetDetector(DisturbanceProfile().box_force_n(mass_kg, ts_s=TS, t_carry_s=10.0)[:1000], TS, params)
    for v in r[1:k_cmd]:
        det.update(v)
    det.arm()
    for k, v in enumerate(r[k_cmd:k_cmd + 80]):
        if det.update(v) is not None:
            return det.detection
    return None


def test_residual_measures_the_box_weight():
    # GIVEN a hover that grasps a 0.5 kg box at 5 s
    r = residual(0.5, 0.0)
    # THEN the force residual is ~0 before and ~-4.9 N a second after, with about 0.5 N of noise
    assert abs(np.nanmean(r[200:500])) < 0.1 and np.nanstd(r[200:500]) < 1.0
    assert np.nanmean(r[620:690]) == pytest.approx(-0.5 * 9.81, rel=0.05)


@pytest.mark.parametrize("delay_s", [0.0, 0.2, 0.4])
def test_detector_finds_the_onset_of_a_half_kilo_box(delay_s):
    # GIVEN a 0.5 kg box whose load starts delay_s after the grasp command
    det = run_detector(residual(0.5, delay_s), 0.5)
    # THEN it is found within 0.4 s of the onset, the onset estimated within 0.15 s at detection
    # (the fit refines it afterwards)
    assert det is not None
    onset = delay_s / TS
    assert det.detected_step - onset <= 40
    assert abs(det.onset_step - onset) <= 15


@pytest.mark.parametrize("delay_s", [0.0, 0.2, 0.4])
def test_a_bounded_amplitude_pins_the_onset_down(delay_s):
    # GIVEN a 0.2 kg box, 0.2 kg template, the robust feed-forward's threshold 12, amplitude unbounded or
    # bounded to 1.5 of the prediction
    r = residual(0.2, delay_s)
    free = run_detector(r, 0.2, params=SyncParams(threshold=12.0))
    bounded = run_detector(r, 0.2, params=SyncParams(threshold=12.0, max_scale=1.5))
    # THEN the bounded detector fires with its amplitude in [min_scale, 1.5], no later than 0.4 s
    # after the onset (the onset estimate at the detection is coarse at this SNR: the refits refine it)
    onset = delay_s / TS
    assert bounded is not None and 0.3 <= bounded.scale <= 1.5
    assert bounded.detected_step - onset <= 40
    # AND its onset error is no larger than the unbounded detector's
    assert free is None or abs(bounded.onset_step - onset) <= abs(free.onset_step - onset)


def test_detector_stays_quiet_in_a_hover_without_a_box():
    # GIVEN hovers without a box (missed grasps), three seeds
    # THEN no onset is declared in the armed window
    for seed in (1, 2, 3):
        assert run_detector(residual(0.0, 0.0, seed), 0.5) is None


def test_detector_rejects_a_bad_profile():
    with pytest.raises(ValueError, match="profile_n must hold"):
        OnsetDetector(np.zeros(10), TS)
    with pytest.raises(ValueError, match="stretches"):
        SyncParams(stretches=())
    with pytest.raises(Exception, match="sync.max_scale"):
        SyncParams(max_scale=0.5)


def _glr_afresh(history, mean, sig2, first, last, templates, energies, min_scale, max_scale):
    """The detector's best template written plainly with NumPy (its arithmetic before the kernel)."""
    r = np.asarray(history) - mean
    n = r.size
    best = None
    for k, (tpl, energy) in enumerate(zip(templates, energies)):
        onsets = np.arange(first, last + 1)
        cg = np.correlate(r, tpl[:n], "full")[n - 1 + onsets]
        eg = energy[n - onsets - 1]
        ok = eg > 0
        safe = np.where(ok, eg, 1.0)
        if max_scale is None:
            stat = np.where(ok & (cg > 0), cg * cg / (sig2 * safe), 0.0)
            i = int(np.argmax(stat))
            scale = cg[i] / eg[i] if eg[i] > 0 else 0.0
        else:
            a = np.clip(cg / safe, min_scale, max_scale)
            stat = np.where(ok, (2.0 * a * cg - a * a * eg) / sig2, 0.0)
            i = int(np.argmax(stat))
            scale = float(a[i])
        if best is None or stat[i] > best[0]:
            best = (float(stat[i]), int(onsets[i]), float(scale), k)
    return best


@pytest.mark.parametrize("max_scale", [None, 1.5])
def test_the_glr_kernel_is_the_detectors_numpy_statistic(max_scale):
    import math

    from companion.control.sync import glr_kernel

    # GIVEN a detector's templates (three stretches) and residual histories of a ramp in noise (seed 4)
    det = OnsetDetector(-np.clip(np.arange(120) / 80.0, 0.0, 1.0) * 4.9, 0.01,
                        SyncParams(stretches=(0.7, 1.0, 1.4), max_scale=max_scale))
    rng = np.random.default_rng(4)
    for n in (6, 40, 150, 280):
        h = list(-4.9 * np.clip((np.arange(n) - 10) / 70.0, 0.0, 1.0) + rng.normal(0.0, 0.3, n) + 0.2)
        first, last = 0, min(n - 1, 80)
        # WHEN the kernel fits every candidate onset and template
        got = glr_kernel(np.asarray(h), 0.2, 0.09, first, last, det._template_rows, det._energy_rows, 0.3,
                         math.nan if max_scale is None else max_scale)
        want = _glr_afresh(h, 0.2, 0.09, first, last, det._template_rows, det._energy_rows, 0.3, max_scale)
        # THEN it picks the same onset and stretch, with the same statistic and amplitude (to rounding)
        assert (got[1], got[3]) == (want[1], want[3])
        assert got[0] == pytest.approx(want[0], rel=1e-12, abs=1e-12)
        assert got[2] == pytest.approx(want[2], rel=1e-12, abs=1e-12)
    assert got[0] > det.params.threshold  # the longest history holds the ramp: a detection-sized statistic
