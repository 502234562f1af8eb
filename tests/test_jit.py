"""The kernel decorator's contract (``mavkit.jit``): cached, IEEE division."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavkit.jit import kernel


def _ratio(a, b):
    return a / b


def _floor_mod(a, b):
    return a % b


def test_a_division_by_zero_gives_ieee_values_not_an_exception() -> None:
    # GIVEN a kernel that divides
    ratio = kernel(_ratio)
    # WHEN the divisor is zero THEN the results are IEEE's (numba's default would raise)
    assert ratio(1.0, 0.0) == math.inf
    assert ratio(-1.0, 0.0) == -math.inf
    assert math.isnan(ratio(0.0, 0.0))


@pytest.mark.parametrize("a, b", [(7.25, 2.0), (-7.25, 2.0), (1e-300, 3.0), (5.0, -0.3), (2.0 * math.pi, math.pi)])
def test_non_zero_divisors_give_python_results_bit_for_bit(a: float, b: float) -> None:
    # GIVEN compiled division and modulo WHEN the divisor is not zero THEN they are Python's exactly
    assert kernel(_ratio)(a, b) == a / b
    assert kernel(_floor_mod)(a, b) == a % b  # Python's sign convention kept (yaw wrapping uses it)


def test_the_flight_kernels_take_a_zero_mass_without_raising() -> None:
    # GIVEN the airframe's packed parameters with a zero mass (a corrupt model)
    from sitl_stub import dynamics as dyn
    from sitl_stub.params import AirframeParams

    pp = dyn.pack_airframe(AirframeParams())
    pp[dyn.P_MASS] = 0.0
    x = np.zeros(dyn.N_STATE)
    out = np.zeros(dyn.N_STATE)
    # WHEN the derivative is taken THEN it is not finite (for the loop's checks) instead of raising
    dyn.derivative(x, np.zeros(4), 0.0, 0.0, pp, out)
    assert not np.all(np.isfinite(out))
