"""Parameters declared once: every ranged field (``mavkit.config.param``) of the converted
parameter dataclasses has its default inside its declared range, and a value just outside each
bound is refused with a one-line error naming the field."""

from __future__ import annotations

import dataclasses
import math

import pytest

from companion.control.baseline import BaselineParams
from companion.control.compensators import LiftoffAssistParams, Px4ZLoopParams
from companion.control.dob import DobParams
from companion.control.indi import IndiParams
from companion.control.settings import PipelineConfig, SafetyLimits, VehicleModel
from companion.control.thrust import ThrustLimits
from companion.mission import MissionConfig
from companion.pickup import PickupConfig
from mavkit.config import ConfigError

#: The parameter dataclasses whose ranges are declared in field metadata.
CONVERTED: list[type] = [VehicleModel, SafetyLimits, PipelineConfig, ThrustLimits, BaselineParams, DobParams,
                         IndiParams, Px4ZLoopParams, LiftoffAssistParams, MissionConfig, PickupConfig]


def _ranged_fields() -> list[tuple[type, dataclasses.Field]]:
    out = []
    for cls in CONVERTED:
        for f in dataclasses.fields(cls):
            lo, hi = f.metadata.get("range", (None, None))
            if lo is not None or hi is not None:
                out.append((cls, f))
    return out


RANGED = _ranged_fields()
IDS = [f"{cls.__name__}.{f.name}" for cls, f in RANGED]


def _outside(f: dataclasses.Field, side: str) -> float | int | None:
    """A value just outside the ``side`` ("lo" or "hi") bound of ``f``, or None if unbounded."""
    lo, hi = f.metadata["range"]
    lo_open, hi_open = f.metadata["open"]
    bound, is_open, sign = (lo, lo_open, -1) if side == "lo" else (hi, hi_open, 1)
    if bound is None:
        return None
    if is_open:
        return type(f.default)(bound) if isinstance(f.default, int) else float(bound)
    if isinstance(f.default, int) and not isinstance(f.default, bool):
        return int(bound) + sign
    return bound + sign * max(1e-9, 1e-6 * abs(bound))


def test_every_converted_class_declares_ranges() -> None:
    # GIVEN the converted classes WHEN their fields are inspected THEN each has a ranged field
    for cls in CONVERTED:
        assert any(c is cls for c, _ in RANGED), f"{cls.__name__} declares no ranged field"


@pytest.mark.parametrize(("cls", "f"), RANGED, ids=IDS)
def test_default_inside_declared_range(cls: type, f: dataclasses.Field) -> None:
    # GIVEN a ranged field WHEN its default is compared with its metadata THEN it lies inside
    lo, hi = f.metadata["range"]
    lo_open, hi_open = f.metadata["open"]
    d = f.default
    assert isinstance(d, (int, float)) and math.isfinite(d)
    if lo is not None:
        assert (d > lo) if lo_open else (d >= lo), f"{f.name} default {d} below {lo}"
    if hi is not None:
        assert (d < hi) if hi_open else (d <= hi), f"{f.name} default {d} above {hi}"
    assert f.metadata.get("unit") is not None
    # AND the defaults construct
    cls()


@pytest.mark.parametrize("side", ["lo", "hi"])
@pytest.mark.parametrize(("cls", "f"), RANGED, ids=IDS)
def test_value_just_outside_bound_refused(cls: type, f: dataclasses.Field, side: str) -> None:
    # GIVEN a value just outside one bound (the bound itself when it is open)
    value = _outside(f, side)
    if value is None:
        pytest.skip(f"{f.name} has no {side} bound")
    # WHEN the class is built with it THEN a ConfigError (a ValueError) names the field
    with pytest.raises(ConfigError, match=rf"\b{f.name}\b"):
        cls(**{f.name: value})
    assert issubclass(ConfigError, ValueError)


@pytest.mark.parametrize(("cls", "f"), RANGED, ids=IDS)
def test_non_finite_refused(cls: type, f: dataclasses.Field) -> None:
    # GIVEN NaN for a ranged float field WHEN the class is built THEN it is refused, field named
    if isinstance(f.default, int) and not isinstance(f.default, bool):
        pytest.skip("integer field")
    with pytest.raises(ConfigError, match=rf"\b{f.name}\b"):
        cls(**{f.name: math.nan})
