"""PX4 ULog -> the inputs of PX4's hover-thrust estimator module, and a replay of it.

:func:`read_hte_feed` pulls from a ``.ulg`` exactly what PX4's ``mc_hover_thrust_estimator``
reads (``vehicle_local_position``: ``az``, ``vx/vy/vz``, ``dist_bottom``; ``vehicle_status``
armed; ``vehicle_land_detected`` landed and in-ground-effect; the thrust; the parameters
MPC_THR_HOVER and HTE_*), plus PX4's own ``hover_thrust_estimate`` for comparison only.
:func:`run_hte_feed` runs :class:`companion.control.hte.MulticopterHoverThrustEstimator` once
per local-position update (PX4 runs on that topic's callback; see "where the acceleration comes
from" below), and
:func:`compare_with_px4` measures the difference to PX4's estimate where PX4 says ``valid``.

The thrust follows the firmware version (``ver_sw_release``; :mod:`companion.replay.hte_thrust`):
v1.13 and older use ``-vehicle_local_position_setpoint.thrust[2]`` (world frame) of the step;
v1.14 and newer rotate ``vehicle_thrust_setpoint.xyz - control_allocator_status.unallocated_thrust``
by the ``vehicle_attitude`` quaternion, the setpoint being the latest published strictly before
the step (merged from the three topics that carry it). PX4's 20 ms freshness check on the thrust
and attitude is not applied: the logger keeps only a subsample of those topics.

Where the acceleration comes from (``az_source``, :data:`AZ_SOURCES`): PX4 runs the module on
every local-position publication (EKF2's filter rate, ~100 Hz), but flight controllers usually
log ``vehicle_local_position`` at 10 Hz. ``"logged"`` runs one step per logged sample (the
logged ``az``); ``"imu"`` runs one step per EKF step with ``az`` rebuilt from
``sensor_combined`` at the full IMU rate (:mod:`companion.replay.hte_imu`, which locates the EKF
steps on the IMU stream from the logged samples' ``timestamp_sample`` and refuses a
reconstruction that does not reproduce the logged ``az``), with ``vz`` following the rebuilt
``az`` between the logged samples and ``vx``, ``vy``, ``dist_bottom`` interpolated linearly. ``"auto"`` (the default) takes
``"imu"`` when the local position was logged at less than half the EKF rate and the
reconstruction passes its check, else ``"logged"``; :attr:`HteFeed.az_source` and
:attr:`HteFeed.az_source_note` say which one a log got and why.

Limits, said plainly: a log holds what the logger kept. The thrust is held from its logged
samples (~220-250 Hz merged on recent firmware, 10-20 Hz on v1.13); EKF steps on IMU samples the
logger dropped are predicted over without fusing; a 10 Hz log without a full-rate IMU stream can
only be replayed at its logged rate, and its estimate then follows PX4's only approximately
(its variance is ~10 times PX4's: :func:`compare_with_px4` reports the ratio).
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.control.hte import HteParams, MulticopterHoverThrustEstimator
from companion.replay.hte_imu import (AZ_FORMULAS, ImuReconstructionError, imu_accel_steps, step_rate_hz,
                                      velocity_between_anchors)
from companion.replay.hte_thrust import SAME_CYCLE_S, topic_data, topic_field, vertical_thrust
from companion.replay.logdata import ReplayError

__all__ = ["AZ_SOURCES", "HteFeed", "HteReplay", "SAME_CYCLE_S", "compare_with_px4", "implied_thrust", "px4_version",
           "read_hte_feed",
           "replay_hte_ulog", "run_hte_feed"]

_LOG = logging.getLogger(__name__)

#: |estimate - range limit| below which PX4's estimate counts as pinned at its range limit.
PINNED_TOL_NORM = 1e-4
#: Where ``az`` comes from: choose automatically, the logged local position, or rebuilt from the IMU.
AZ_SOURCES = ("auto", "logged", "imu")
#: ``"auto"`` rebuilds from the IMU when the local position was logged below this share of the EKF rate.
AUTO_IMU_RATE_SHARE = 0.5
_ARMING_STATE_ARMED = 2
_G_M_S2 = 9.80665  # PX4's CONSTANTS_ONE_G
_IMPLIED_MAX_LAG_S = 0.003
_PX4_MPC_THR_HOVER_DEFAULT = 0.5
_PX4_EKF2_PREDICT_US_DEFAULT = 10000


@dataclass(frozen=True)
class HteFeed:
    """The module's inputs from one log, one row per module run (a logged ``vehicle_local_position``
    sample, or an EKF step rebuilt from the IMU: see ``az_source``).

    Attributes
    ----------
    path : Path
    version : str
        Firmware release from ``ver_sw_release`` (``"v1.15.1"``), ``""`` when not logged.
    version_tuple : tuple of int
        (major, minor, patch), (0, 0, 0) when unknown.
    thrust_source : str
        Topic(s) the thrust came from.
    t_s, accel_z_ned_m_s2, vx_m_s, vy_m_s, vz_ned_m_s, dist_bottom_m : ndarray
        Local position timestamp (s; ``timestamp_sample`` for rebuilt steps) and the fields the
        module reads (NED, SI units).
    thrust_up_norm : ndarray
        Vertical thrust (up positive) in force at each sample; NaN when none was logged yet.
    armed_t_s, armed : ndarray
        Times (s) and values of ``vehicle_status`` armed state.
    landed_t_s, landed, in_ground_effect : ndarray
        Times (s) and values of ``vehicle_land_detected``.
    mpc_thr_hover_norm : float
        MPC_THR_HOVER from the log (PX4's default 0.5 when absent).
    params : HteParams
        HTE_* from the log, PX4 defaults for the missing ones.
    params_from_log : tuple of str
        The parameter names that were in the log.
    missing : tuple of str
        Inputs PX4's module reads that the log lacks (``vehicle_local_position.dist_bottom``...);
        empty for a complete feed. Missing velocities are taken as 0, a missing ``dist_bottom``
        as NaN (the module then never counts as in the air).
    px4_t_s, px4_hover_thrust_norm, px4_valid, px4_hover_thrust_var, px4_accel_innov_m_s2 : ndarray
        PX4's own ``hover_thrust_estimate`` (publication time, value, valid flag, variance,
        acceleration innovation); for comparison only.
    az_source : str
        ``"logged"`` (one row per logged local position) or ``"imu"`` (one row per EKF step, ``az``
        rebuilt from ``sensor_combined``).
    az_source_note : str
        How ``az`` was obtained, or why the IMU reconstruction was not used.
    logged_local_position_rate_hz : float
        Median rate at which ``vehicle_local_position`` was logged, Hz.
    unseen_step_t_s : ndarray
        (``"imu"`` only) times of EKF steps whose IMU sample the logger dropped: PX4 ran the
        module there on an ``az`` the log lacks; :func:`run_hte_feed` predicts over them without
        fusing, as PX4's covariance grew over them.
    """

    path: Path
    version: str
    version_tuple: tuple[int, int, int]
    thrust_source: str
    t_s: np.ndarray
    accel_z_ned_m_s2: np.ndarray
    vx_m_s: np.ndarray
    vy_m_s: np.ndarray
    vz_ned_m_s: np.ndarray
    dist_bottom_m: np.ndarray
    thrust_up_norm: np.ndarray
    armed_t_s: np.ndarray
    armed: np.ndarray
    landed_t_s: np.ndarray
    landed: np.ndarray
    in_ground_effect: np.ndarray
    mpc_thr_hover_norm: float
    params: HteParams
    params_from_log: tuple[str, ...] = ()
    missing: tuple[str, ...] = ()
    px4_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    px4_hover_thrust_norm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    px4_valid: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    px4_hover_thrust_var: np.ndarray = field(default_factory=lambda: np.zeros(0))
    px4_accel_innov_m_s2: np.ndarray = field(default_factory=lambda: np.zeros(0))
    az_source: str = "logged"
    az_source_note: str = ""
    logged_local_position_rate_hz: float = 0.0
    unseen_step_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def mean_run_rate_hz(self) -> float:
        """Mean rate of the module's runs, Hz (PX4's down-sampler may alternate 8 and 12 ms EKF
        steps, whose median says 83 Hz; see :func:`companion.replay.hte_imu.step_rate_hz`)."""
        return step_rate_hz(self.t_s)

    @property
    def local_position_rate_hz(self) -> float:
        """Median rate of the module's runs (the logged local position, or the rebuilt EKF steps), Hz."""
        return _rate_hz(self.t_s)


@dataclass(frozen=True)
class HteReplay:
    """The module's output at each local-position sample.

    Attributes
    ----------
    t_s : ndarray
        Local-position timestamps, s.
    hover_thrust_norm : ndarray
        Estimate after the sample.
    valid : ndarray of bool
        PX4's validity flag after the sample.
    fused : ndarray of bool
        Whether the sample was fused (passed the gate).
    range_norm : tuple of float
        The estimate's range (MPC_THR_HOVER -+ HTE_THR_RANGE, as clamped by PX4).
    hover_thrust_var : ndarray, optional
        The estimate's variance after the sample (empty when not recorded).
    """

    t_s: np.ndarray
    hover_thrust_norm: np.ndarray
    valid: np.ndarray
    fused: np.ndarray
    range_norm: tuple[float, float]
    hover_thrust_var: np.ndarray = field(default_factory=lambda: np.zeros(0))


def px4_version(release: int | None) -> tuple[str, tuple[int, int, int]]:
    """Decode ``ver_sw_release`` (0xMMmmppTT) into ``("v1.15.1", (1, 15, 1))``."""
    if not release:
        return "", (0, 0, 0)
    v = (int(release) >> 24 & 0xFF, int(release) >> 16 & 0xFF, int(release) >> 8 & 0xFF)
    return f"v{v[0]}.{v[1]}.{v[2]}", v


def _rate_hz(t_s: np.ndarray) -> float:
    dt = np.diff(t_s)
    dt = dt[dt > 0]
    return float(1.0 / np.median(dt)) if dt.size else 0.0


def _selected_bias(ulog: object) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``estimator_sensor_bias`` accelerometer bias of the EKF instance the selector chose most."""
    sel = topic_data(ulog, "estimator_selector_status")
    inst = int(np.bincount(sel["primary_instance"].astype(np.int64)).argmax()) if sel is not None else 0
    found = [d for d in ulog.data_list if d.name == "estimator_sensor_bias"]  # type: ignore[attr-defined]
    found = [d for d in found if d.multi_id == inst] or found
    if not found or "accel_bias[2]" not in found[0].data:
        return None, None
    b = found[0].data
    t_key = "timestamp_sample" if "timestamp_sample" in b else "timestamp"
    return b[t_key] * 1e-6, np.stack([b[f"accel_bias[{i}]"] for i in range(3)], axis=1).astype(np.float64)


def _imu_steps(ulog: object, lp: dict[str, np.ndarray]):
    """The EKF steps with ``az`` rebuilt from ``sensor_combined`` (raises ImuReconstructionError)."""
    sc = topic_data(ulog, "sensor_combined")
    att = topic_data(ulog, "vehicle_attitude")
    if sc is None or "accelerometer_m_s2[2]" not in sc:
        raise ImuReconstructionError("no sensor_combined.accelerometer_m_s2 in the log")
    if att is None or "q[0]" not in att:
        raise ImuReconstructionError("no vehicle_attitude in the log")
    if "timestamp_sample" not in lp:
        raise ImuReconstructionError("vehicle_local_position has no timestamp_sample")
    att_key = "timestamp_sample" if "timestamp_sample" in att else "timestamp"
    bias_t, bias = _selected_bias(ulog)
    predict_us = float(ulog.initial_parameters.get("EKF2_PREDICT_US", _PX4_EKF2_PREDICT_US_DEFAULT))  # type: ignore[attr-defined]
    return imu_accel_steps(
        imu_t_s=sc["timestamp"] * 1e-6, accel_body_m_s2=np.stack([sc[f"accelerometer_m_s2[{i}]"] for i in range(3)], axis=1),
        att_t_s=att[att_key] * 1e-6, att_q_wxyz=np.stack([att[f"q[{i}]"] for i in range(4)], axis=1),
        bias_t_s=bias_t, accel_bias_m_s2=bias, lpos_sample_t_s=lp["timestamp_sample"] * 1e-6,
        lpos_az_m_s2=lp["az"], ekf2_predict_us=predict_us,
        imu_integral_dt_s=sc["gyro_integral_dt"] * 1e-6 if "gyro_integral_dt" in sc else None)


def _choose_az(ulog: object, lp: dict[str, np.ndarray], az_source: str):
    """(steps or None, note): the IMU reconstruction when requested / worth it, else None and why."""
    if az_source == "logged":
        return None, "logged vehicle_local_position.az (requested)"
    try:
        steps = _imu_steps(ulog, lp)
    except ImuReconstructionError as exc:
        if az_source == "imu":
            raise
        return None, f"logged vehicle_local_position.az (IMU reconstruction not possible: {exc})"
    logged_hz = _rate_hz(lp["timestamp"] * 1e-6)
    ekf_hz = step_rate_hz(np.sort(np.concatenate([steps.t_s, steps.unseen_step_t_s])))
    if az_source == "auto" and logged_hz >= AUTO_IMU_RATE_SHARE * ekf_hz:
        return None, f"logged vehicle_local_position.az (logged at {logged_hz:.0f} Hz, EKF rate {ekf_hz:.0f} Hz)"
    note = (f"az rebuilt from sensor_combined at {steps.imu_rate_hz:.0f} Hz, EKF steps of (median) "
            f"{steps.imu_steps_per_ekf_step} IMU sample(s) = EKF rate {ekf_hz:.0f} Hz (local position logged at "
            f"{logged_hz:.0f} Hz; the down-sampler model closed {steps.step_model_hit_share:.1%} of the logged steps "
            f"itself); az as EKF2 formed it here: the {AZ_FORMULAS[steps.az_formula]}; "
            f"{steps.anchors} logged samples anchor the steps, median |rebuilt - logged az| there "
            f"{steps.anchor_median_abs_diff_m_s2:.1e} m/s^2; {steps.dropped_imu_samples} IMU samples missing from the "
            f"log, {steps.unseen_step_t_s.size} EKF steps on them predicted over without fusing")
    return steps, note


def read_hte_feed(path: str | Path, *, az_source: str = "auto", thrust_merged: bool = True) -> HteFeed:
    """Read the hover-thrust estimator's inputs from a PX4 ULog.

    Parameters
    ----------
    path : str or Path
    az_source : {"auto", "logged", "imu"}
        Where ``az`` comes from (see the module docstring). Default ``"auto"``.
    thrust_merged : bool
        Merge every logged topic that carries the thrust setpoint (default), or take the one
        topic PX4 reads alone (:func:`companion.replay.hte_thrust.vertical_thrust`).

    Raises
    ------
    ReplayError
        If the file cannot be read, has no ``vehicle_local_position`` with ``az``, or
        ``az_source="imu"`` and the log does not allow the reconstruction.
    ValueError
        If ``az_source`` is not one of :data:`AZ_SOURCES`.
    """
    if az_source not in AZ_SOURCES:
        raise ValueError(f"az_source must be one of {AZ_SOURCES}, got {az_source!r}")
    path = Path(path)
    try:
        from pyulog import ULog
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise ReplayError(f"pyulog is needed to read {path}: {exc}") from None
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            ulog = ULog(str(path))
    except FileNotFoundError:
        raise ReplayError(f"cannot read {path}: no such file") from None
    except Exception as exc:  # pyulog raises its own and struct errors on damaged files
        raise ReplayError(f"{path}: not a readable ULog file ({exc})") from None
    version, vt = px4_version(ulog.msg_info_dict.get("ver_sw_release"))
    lp = topic_data(ulog, "vehicle_local_position")
    if lp is None or "az" not in lp:
        raise ReplayError(f"{path}: no vehicle_local_position with az: nothing to feed the hover-thrust estimator")
    t_logged = lp["timestamp"] * 1e-6
    try:
        steps, az_note = _choose_az(ulog, lp, az_source)
    except ImuReconstructionError as exc:
        raise ReplayError(f"{path}: cannot rebuild az from the IMU: {exc}") from None
    _LOG.info("%s: %s", path.name, az_note)
    if steps is None:
        t = t_logged
        az = lp["az"].astype(np.float64)

        def lp_field(key: str, absent: float) -> np.ndarray:
            return lp[key].astype(np.float64) if key in lp else np.full(t.shape, absent)
    else:
        t = steps.t_s
        az = steps.accel_z_ned_m_s2
        t_lp = lp["timestamp_sample"] * 1e-6

        def lp_field(key: str, absent: float) -> np.ndarray:
            if key not in lp:
                return np.full(t.shape, absent)
            if key == "vz":  # follows the rebuilt az between the logged samples
                return velocity_between_anchors(t, steps.vz_integral_m_s, t_lp, lp["vz"].astype(np.float64))
            return np.interp(t, t_lp, lp[key].astype(np.float64))
    thrust, source = vertical_thrust(ulog, t, vt, merged=thrust_merged)
    st = topic_data(ulog, "vehicle_status")
    ld = topic_data(ulog, "vehicle_land_detected")
    hte = topic_data(ulog, "hover_thrust_estimate")
    init = ulog.initial_parameters
    hte_names = ("HTE_HT_NOISE", "HTE_ACC_GATE", "HTE_HT_ERR_INIT", "HTE_THR_RANGE", "HTE_VXY_THR", "HTE_VZ_THR")
    from_log = tuple(n for n in ("MPC_THR_HOVER", *hte_names) if n in init)
    if ulog.changed_parameters:
        changed = sorted({name for _, name, _ in ulog.changed_parameters if name in ("MPC_THR_HOVER", *hte_names)})
        if changed:
            _LOG.warning("%s: %s changed in flight; the replay uses the initial values", path, ", ".join(changed))
    empty_f, empty_b = np.zeros(0), np.zeros(0, dtype=bool)
    missing = [f"vehicle_local_position.{k}" for k in ("vx", "vy", "vz", "dist_bottom") if k not in lp]
    missing += [name for name, topic in (("vehicle_status", st), ("vehicle_land_detected", ld)) if topic is None]
    if not source:
        missing.append("thrust (vehicle_thrust_setpoint + vehicle_attitude, or vehicle_local_position_setpoint.thrust)")
    return HteFeed(
        path=path, version=version, version_tuple=vt, thrust_source=source, t_s=t,
        accel_z_ned_m_s2=az, vx_m_s=lp_field("vx", 0.0), vy_m_s=lp_field("vy", 0.0), vz_ned_m_s=lp_field("vz", 0.0),
        dist_bottom_m=lp_field("dist_bottom", np.nan), thrust_up_norm=thrust,
        armed_t_s=st["timestamp"] * 1e-6 if st is not None else empty_f,
        armed=(st["arming_state"] == _ARMING_STATE_ARMED) if st is not None else empty_b,
        landed_t_s=ld["timestamp"] * 1e-6 if ld is not None else empty_f,
        landed=ld["landed"].astype(bool) if ld is not None else empty_b,
        in_ground_effect=(ld["in_ground_effect"].astype(bool) if ld is not None and "in_ground_effect" in ld
                          else np.zeros(0 if ld is None else len(ld["timestamp"]), dtype=bool)),
        mpc_thr_hover_norm=float(init.get("MPC_THR_HOVER", _PX4_MPC_THR_HOVER_DEFAULT)),
        params=HteParams.from_px4({k: init[k] for k in hte_names if k in init}),
        params_from_log=from_log, missing=tuple(missing),
        px4_t_s=hte["timestamp"] * 1e-6 if hte is not None else empty_f,
        px4_hover_thrust_norm=hte["hover_thrust"].astype(np.float64) if hte is not None else empty_f,
        px4_valid=hte["valid"].astype(bool) if hte is not None else empty_b,
        px4_hover_thrust_var=topic_field(hte, "hover_thrust_var"), px4_accel_innov_m_s2=topic_field(hte, "accel_innov"),
        az_source="logged" if steps is None else "imu", az_source_note=az_note,
        logged_local_position_rate_hz=_rate_hz(t_logged),
        unseen_step_t_s=np.zeros(0) if steps is None else steps.unseen_step_t_s,
    )


def run_hte_feed(feed: HteFeed, *, params: HteParams | None = None, mpc_thr_hover_norm: float | None = None) -> HteReplay:
    """Run PX4's module logic over the feed, one step per row (local-position sample or EKF step).

    Parameters
    ----------
    feed : HteFeed
    params : HteParams, optional
        Override of the log's HTE_* parameters.
    mpc_thr_hover_norm : float, optional
        Override of the log's MPC_THR_HOVER.
    """
    hte = MulticopterHoverThrustEstimator(params or feed.params,
                                          mpc_thr_hover_norm=mpc_thr_hover_norm or feed.mpc_thr_hover_norm)
    n = feed.t_s.shape[0]
    out, valid, fused, var = np.empty(n), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool), np.empty(n)
    # land detector and arming state: the latest message before each run, as the module's
    # subscriptions see them (events at the same time as a sample are taken before it)
    ia = il = iu = 0
    unseen = feed.unseen_step_t_s
    for k in range(n):
        t = float(feed.t_s[k])
        while ia < feed.armed_t_s.shape[0] and feed.armed_t_s[ia] <= t:
            hte.set_armed(bool(feed.armed[ia]))
            ia += 1
        while il < feed.landed_t_s.shape[0] and feed.landed_t_s[il] <= t:
            hte.set_landed(bool(feed.landed[il]))
            il += 1
        while iu < unseen.shape[0] and unseen[iu] < t:  # an EKF step the log has no az for: predict only
            if k:
                hte.update_local_position(float(unseen[iu]), 0.0, thrust_up_norm=None)
            iu += 1
        thr = float(feed.thrust_up_norm[k])
        status = hte.update_local_position(t, float(feed.accel_z_ned_m_s2[k]),
                                           thrust_up_norm=thr if math.isfinite(thr) else None,
                                           vz_ned_m_s=float(feed.vz_ned_m_s[k]), vx_m_s=float(feed.vx_m_s[k]),
                                           vy_m_s=float(feed.vy_m_s[k]), dist_bottom_m=float(feed.dist_bottom_m[k]))
        out[k], valid[k], fused[k] = hte.hover_thrust_norm, hte.valid, bool(status is not None and status.fused)
        var[k] = hte.ekf.hover_thrust_var
    return HteReplay(feed.t_s, out, valid, fused, (hte.range_min_norm, hte.range_max_norm), var)


def compare_with_px4(feed: HteFeed, replay: HteReplay, window_s: tuple[float, float] | None = None) -> dict:
    """|ours - PX4's| at PX4's published samples where PX4 says ``valid``.

    Ours is the state after the latest local-position sample at or before each PX4 publication.
    ``window_s`` (start, end; log clock, s) restricts the comparison to PX4's samples inside it.

    Returns
    -------
    dict
        ``samples``, ``median_abs_diff``, ``p95_abs_diff``, ``max_abs_diff`` (None without
        samples), ``valid_agreement`` (share of those samples where ours is valid too),
        ``px4_pinned_at_limit`` (PX4's valid estimate sat at MPC_THR_HOVER +- HTE_THR_RANGE),
        ``px4_pinned_fraction``, ``var_ratio_median`` (our variance over PX4's, median),
        ``local_position_rate_hz`` (the module's runs),
        ``logged_local_position_rate_hz``, ``az_source``, ``version``.
    """
    ok = feed.px4_valid & np.isfinite(feed.px4_hover_thrust_norm)
    if window_s is not None:
        ok &= (feed.px4_t_s >= window_s[0]) & (feed.px4_t_s <= window_s[1])
    t_px4 = feed.px4_t_s[ok]
    idx = np.searchsorted(replay.t_s, t_px4, side="right") - 1
    inside = idx >= 0
    px4 = feed.px4_hover_thrust_norm[ok][inside]
    ours = replay.hover_thrust_norm[idx[inside]]
    d = np.abs(ours - px4)
    lo, hi = replay.range_norm
    pinned = (np.abs(px4 - lo) < PINNED_TOL_NORM) | (np.abs(px4 - hi) < PINNED_TOL_NORM)
    stats = {"samples": int(d.size), "version": feed.version, "az_source": feed.az_source,
             "local_position_rate_hz": round(feed.local_position_rate_hz, 2),
             "logged_local_position_rate_hz": round(feed.logged_local_position_rate_hz, 2),
             "median_abs_diff": float(np.median(d)) if d.size else None,
             "p95_abs_diff": float(np.percentile(d, 95)) if d.size else None,
             "max_abs_diff": float(np.max(d)) if d.size else None,
             "valid_agreement": float(np.mean(replay.valid[idx[inside]])) if d.size else None,
             "var_ratio_median": _var_ratio(feed, replay, ok, idx, inside),
             "px4_pinned_at_limit": bool(pinned.any()),
             "px4_pinned_fraction": float(np.mean(pinned)) if d.size else 0.0,
             "range_norm": [float(lo), float(hi)]}
    return stats


def implied_thrust(feed: HteFeed) -> tuple[np.ndarray, np.ndarray]:
    """The vertical thrust PX4 fused, from its own logged innovation, at the feed rows it ran on.

    PX4 publishes ``accel_innov = a_up - (g T / Th - g)`` with the estimate ``Th`` before the
    update; with ``a_up`` our row's ``-az`` and ``Th`` the published (updated) estimate (they
    differ by ``K innov``, ~1e-5), ``T = Th (a_up - innov + g) / g``. Only PX4 samples published
    within 3 ms after a row are used (the row PX4 ran on).

    Returns
    -------
    rows : ndarray of int
        Feed rows.
    thrust_up_norm : ndarray
        PX4's fused vertical thrust at those rows.
    """
    if not feed.px4_accel_innov_m_s2.size:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    ok = feed.px4_valid & np.isfinite(feed.px4_accel_innov_m_s2) & np.isfinite(feed.px4_hover_thrust_norm)
    t = feed.px4_t_s[ok]
    k = np.searchsorted(feed.t_s, t, side="right") - 1
    near = (k >= 0) & (t - feed.t_s[np.clip(k, 0, None)] < _IMPLIED_MAX_LAG_S)
    k = k[near]
    th = feed.px4_hover_thrust_norm[ok][near]
    innov = feed.px4_accel_innov_m_s2[ok][near]
    return k, th * (-feed.accel_z_ned_m_s2[k] - innov + _G_M_S2) / _G_M_S2


def _var_ratio(feed: HteFeed, replay: HteReplay, ok: np.ndarray, idx: np.ndarray, inside: np.ndarray) -> float | None:
    """Median of our estimate's variance over PX4's at the compared samples (1: the same number
    of steps and fusions, the same ``dt``), None without both variances."""
    if not (replay.hover_thrust_var.size and feed.px4_hover_thrust_var.size and inside.any()):
        return None
    px4 = feed.px4_hover_thrust_var[ok][inside]
    good = np.isfinite(px4) & (px4 > 0)
    return float(np.median(replay.hover_thrust_var[idx[inside]][good] / px4[good])) if good.any() else None


def replay_hte_ulog(path: str | Path) -> dict:
    """Read, run and compare one ULog; the ``estimators.hte`` entry of ``replay.json``.

    Returns
    -------
    dict
        ``t_s``, ``hover_thrust_norm``, ``valid`` (per module run), ``method``, ``az_source``,
        ``az_source_note``,
        ``version``, ``thrust_source``, ``mpc_thr_hover_norm``, ``params_from_log`` and
        ``px4_comparison`` (see :func:`compare_with_px4`; None without PX4's estimate).
    """
    feed = read_hte_feed(path)
    replay = run_hte_feed(feed)
    return {
        "method": "PX4 mc_hover_thrust_estimator module logic (companion.control.hte) on the logged inputs",
        "version": feed.version, "thrust_source": feed.thrust_source,
        "mpc_thr_hover_norm": feed.mpc_thr_hover_norm, "params_from_log": list(feed.params_from_log),
        "missing_inputs": list(feed.missing), "local_position_rate_hz": round(feed.local_position_rate_hz, 2),
        "az_source": feed.az_source, "az_source_note": feed.az_source_note,
        "logged_local_position_rate_hz": round(feed.logged_local_position_rate_hz, 2),
        "t_s": [float(x) for x in replay.t_s], "hover_thrust_norm": [float(x) for x in replay.hover_thrust_norm],
        "valid": [bool(v) for v in replay.valid],
        "px4_comparison": compare_with_px4(feed, replay) if feed.px4_t_s.size else None,
    }
