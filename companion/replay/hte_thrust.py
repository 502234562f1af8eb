"""The thrust PX4's hover-thrust estimator fused at each step, from what a ULog kept.

What the module reads (:func:`vertical_thrust`):

* v1.14 and newer: ``vehicle_thrust_setpoint.xyz - control_allocator_status.unallocated_thrust``
  (body FRD, normalised) rotated to NED by the ``vehicle_attitude`` quaternion; the vertical
  component, up positive. The module runs on the local-position callback right after EKF2
  publishes, so the thrust setpoint it sees carries the position controller's output of the
  step before (PX4 v1.17 HITL: the ``timestamp_sample`` of ``hover_thrust_estimate``, which is
  the thrust setpoint's publication time, is 4.0-4.6 ms, one 250 Hz IMU tick, before the
  estimate's). The logger keeps that setpoint at 50 Hz, but the same value also passes through
  ``vehicle_rates_setpoint.thrust_body`` and ``vehicle_attitude_setpoint.thrust_body`` at other
  phases: merged they sample it at ~220-250 Hz. With battery scaling on (MC_BAT_SCALE_EN) the
  rate controller scales the thrust, and only ``vehicle_thrust_setpoint`` is used.
* v1.13: ``-vehicle_local_position_setpoint.thrust[2]`` (world frame) of the step itself (the
  module waits for the setpoint of the cycle), merged with ``vehicle_attitude_setpoint``'s body
  thrust rotated by its ``q_d``, up to :data:`SAME_CYCLE_S` after the step.

The attitude is interpolated to the step; the allocator status (logged at 5 Hz) is held.
"""

from __future__ import annotations

import numpy as np

from companion.control.hte import thrust_up_from_body
from companion.replay.hte_imu import quats_at
from companion.replay.ulog import _first as _first_instance

__all__ = ["SAME_CYCLE_S", "topic_data", "topic_field", "vertical_thrust"]

#: A controller output stamped up to this long after a local-position sample belongs to its cycle, s.
SAME_CYCLE_S = 0.002


#: Instance 0 of a logged topic (the lowest multi id), or None: the ULog reader's own.
topic_data = _first_instance


def topic_field(topic: dict[str, np.ndarray] | None, key: str) -> np.ndarray:
    return topic[key].astype(np.float64) if topic is not None and key in topic else np.zeros(0)


def _latest_index(t_src_s: np.ndarray, t_s: np.ndarray, after_s: float = SAME_CYCLE_S) -> np.ndarray:
    """Index of the latest source sample stamped at or before ``t + after_s`` (-1 if none)."""
    return np.searchsorted(t_src_s, t_s + after_s, side="right") - 1


def _held(t_src_s: np.ndarray, values: np.ndarray, t_s: np.ndarray, after_s: float = SAME_CYCLE_S) -> np.ndarray:
    idx = _latest_index(t_src_s, t_s, after_s)
    out = values[np.clip(idx, 0, None)].astype(np.float64)
    out[idx < 0] = np.nan
    return out


def _merged(streams: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Several logged samplings of one signal as one time-ordered stream (times s, values (n, k))."""
    t = np.concatenate([ts for ts, _ in streams])
    v = np.concatenate([vs for _, vs in streams])
    order = np.argsort(t, kind="stable")
    return t[order], v[order]


def _body_thrust_streams(ulog: object, merged: bool) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[str]]:
    """Every logged sampling of the body thrust setpoint the rate controller publishes.

    ``vehicle_thrust_setpoint.xyz`` is ``vehicle_rates_setpoint.thrust_body``, which is
    ``vehicle_attitude_setpoint.thrust_body`` (the position controller's output) passed on a
    tick later; with battery scaling off (MC_BAT_SCALE_EN 0) the three carry the same values, and
    the logger keeps each at its own phase, so together they sample the thrust ~5x denser.
    """
    names = ["vehicle_thrust_setpoint.xyz"]
    streams = []
    tsp = topic_data(ulog, "vehicle_thrust_setpoint")
    if tsp is None or "xyz[2]" not in tsp:
        return [], []
    streams.append((tsp["timestamp"] * 1e-6, np.stack([tsp[f"xyz[{i}]"] for i in range(3)], axis=1)))
    if merged and not int(ulog.initial_parameters.get("MC_BAT_SCALE_EN", 0)):  # type: ignore[attr-defined]
        for topic in ("vehicle_rates_setpoint", "vehicle_attitude_setpoint"):
            d = topic_data(ulog, topic)
            if d is not None and "thrust_body[2]" in d:
                streams.append((d["timestamp"] * 1e-6, np.stack([d[f"thrust_body[{i}]"] for i in range(3)], axis=1)))
                names.append(f"{topic}.thrust_body")
    return streams, names


def vertical_thrust(ulog: object, t_s: np.ndarray, version: tuple[int, int, int], *,
                    merged: bool = True) -> tuple[np.ndarray, str]:
    """Vertical thrust (up positive) the module fused at each step, and where it came from.

    v1.14+: the latest body thrust setpoint published strictly before the step's sample time
    (the module runs right after EKF2 publishes, so it sees the position controller's output of
    the step before), minus the allocator's unallocated thrust, rotated by the attitude
    interpolated to the step. v1.13: the world-frame setpoint of the step itself
    (``vehicle_local_position_setpoint.thrust[2]``, which the module waits for, merged with
    ``vehicle_attitude_setpoint`` rotated by its ``q_d``), up to :data:`SAME_CYCLE_S` after.
    ``merged=False`` takes the one topic PX4 reads (``vehicle_thrust_setpoint``,
    ``vehicle_local_position_setpoint``) alone, to show what merging buys.
    """
    lsp = topic_data(ulog, "vehicle_local_position_setpoint")
    if version >= (1, 14, 0) or version == (0, 0, 0):
        att = topic_data(ulog, "vehicle_attitude")
        streams, names = _body_thrust_streams(ulog, merged)
        if streams and att is not None:
            tt, body = _merged(streams)
            idx = np.searchsorted(tt, t_s, side="left") - 1  # strictly before the step
            b = body[np.clip(idx, 0, None)].astype(np.float64)
            b[idx < 0] = np.nan
            cas = topic_data(ulog, "control_allocator_status")
            un = np.zeros_like(b)
            if cas is not None and "unallocated_thrust[2]" in cas:
                tc = cas["timestamp"] * 1e-6
                un = np.stack([np.nan_to_num(_held(tc, cas[f"unallocated_thrust[{i}]"], t_s, 0.0)) for i in range(3)],
                              axis=1)
            q = quats_at(att["timestamp"] * 1e-6, np.stack([att[f"q[{i}]"] for i in range(4)], axis=1), t_s)
            out = np.array([thrust_up_from_body(tuple(q[k]), tuple(b[k]), tuple(un[k])) for k in range(t_s.shape[0])])
            return out, (" / ".join(names) + " (merged) - control_allocator_status.unallocated_thrust, rotated by "
                         "vehicle_attitude")
    if lsp is not None and "thrust[2]" in lsp:
        streams = [(lsp["timestamp"] * 1e-6, -lsp["thrust[2]"].astype(np.float64))]
        asp = topic_data(ulog, "vehicle_attitude_setpoint")
        source = "-vehicle_local_position_setpoint.thrust[2]"
        if merged and asp is not None and "q_d[0]" in asp and "thrust_body[2]" in asp:
            q_d = np.stack([asp[f"q_d[{i}]"] for i in range(4)], axis=1)
            body = np.stack([asp[f"thrust_body[{i}]"] for i in range(3)], axis=1)
            up = np.array([thrust_up_from_body(tuple(q_d[k]), tuple(body[k])) for k in range(q_d.shape[0])])
            streams.append((asp["timestamp"] * 1e-6, up))
            source += " / vehicle_attitude_setpoint.thrust_body rotated by q_d (merged)"
        tt, up = _merged(streams)
        return _held(tt, up, t_s), source
    return np.full(t_s.shape, np.nan), ""
