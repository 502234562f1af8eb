"""Flight metrics from the typed step record."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.report import (COLUMNS, FlightRecorder, StepRecord, all_event_times, event_times, flight_metrics,
                              plot_comparison, plot_event_windows, zoom_limits)


def _row(t: float, e_z: float, valid: bool) -> StepRecord:
    values = {c: 0.0 for c in COLUMNS if c != "phase"}
    values.update(time_s=t, t_mission_s=t, z_m=1.0 - (e_z if valid else 0.0), e_z_m=e_z if valid else math.nan,
                  thrust_norm=0.5, valid=1.0 if valid else 0.0)
    return StepRecord(phase="carry", **values)


def test_rms_error_skips_invalid_rows_instead_of_becoming_null() -> None:
    # GIVEN a hover with a constant 2 cm error and one invalid row (no setpoint, NaN error)
    rec = FlightRecorder()
    for k in range(2000):
        rec.append(_row(k * 0.01, 0.02, valid=(k != 700)))
    # WHEN the metrics are computed
    m = flight_metrics(rec.record(), mode="cdob", crashed=False)
    # THEN the RMS error is the error of the valid rows, not NaN
    assert m["rms_err_m"] == pytest.approx(0.02)
    assert np.isfinite(m["min_z_m"])


def test_recorder_refuses_positional_tuples() -> None:
    with pytest.raises(TypeError, match="StepRecord"):
        FlightRecorder().append(tuple(range(len(COLUMNS))))  # type: ignore[arg-type]


def test_event_times_and_comparison_figure(tmp_path) -> None:
    # GIVEN a record that hovers, carries from 5 s to 15 s, then hovers again
    rec = FlightRecorder()
    for k in range(2000):
        t = k * 0.01
        phase = "hover" if t < 5.0 else ("carry" if t < 15.0 else "hover_after")
        values = {c: 0.0 for c in COLUMNS if c != "phase"}
        values.update(time_s=t, t_mission_s=t, z_m=1.0 - 0.02 * (5.0 <= t < 6.0), ref_z_m=1.0, valid=1.0)
        rec.append(StepRecord(phase=phase, **values))
    record = rec.record()
    # THEN the grasp and release are found at the phase changes
    assert event_times(record) == pytest.approx({"grasp": 5.0, "release": 15.0})
    # AND the zoomed comparison figure is written and decodes as an image
    import cv2

    path = plot_comparison({"CDOB": record}, tmp_path / "z.png", signals=["z_m"], title="t", xlim=(3, 19), zoom=True)
    img = cv2.imread(str(path))
    assert img is not None and img.shape[0] > 100


def _hover(until_s: float, dip_m: float) -> object:
    """A 1 m hover that dips by ``dip_m`` for 1 s after the grasp at 5 s; released at 15 s, if it lasts."""
    rec = FlightRecorder()
    for k in range(int(until_s * 100)):
        t = k * 0.01
        phase = "hover" if t < 5.0 else ("carry" if t < 15.0 else "hover_after")
        values = {c: 0.0 for c in COLUMNS if c != "phase"}
        values.update(time_s=t, t_mission_s=t, z_m=1.0 - dip_m * (5.0 <= t < 6.0) - (t > 19.0), ref_z_m=1.0, valid=1.0)
        rec.append(StepRecord(phase=phase, **values))
    return rec.record()


def test_events_come_from_any_record_and_windows_zoom_to_millimetres(tmp_path) -> None:
    # GIVEN a run that stops at 6.3 s (a crash, listed first) and two that fly on and land at 19 s
    crashed, cdob, idob = _hover(6.3, 0.009), _hover(20.0, 0.009), _hover(20.0, 0.002)
    records = {"no DOB": crashed, "CDOB": cdob, "IDOB": idob}
    # WHEN the events are gathered THEN the release is found though the first run never reached it
    assert all_event_times(records.values()) == pytest.approx({"grasp": 5.0, "release": 15.0})
    # AND the grasp window's y axis spans about a centimetre, not the landing's metre
    lo, hi = zoom_limits([(r["t_mission_s"], r["z_m"]) for r in (cdob, idob)], 4.5, 8.0)
    assert hi - lo == pytest.approx(0.009 * 1.2)
    assert zoom_limits([(cdob["t_mission_s"], cdob["z_m"])], 30.0, 31.0) is None
    # AND the two-panel figure is written
    import cv2

    img = cv2.imread(str(plot_event_windows(records, tmp_path / "z.png", title="t")))
    assert img is not None and img.shape[1] > img.shape[0] > 100
