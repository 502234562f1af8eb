"""Flight metrics from the typed step record."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.report import COLUMNS, FlightRecorder, StepRecord, event_times, flight_metrics, plot_comparison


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
