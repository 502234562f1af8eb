"""How the project compiles its numeric kernels (numba): one decorator, :data:`kernel`.

Every kernel of the world (``sitl_stub``) and of the companion's control loop is compiled with

- ``cache=True``: compiled once per machine, kept beside the source (``__pycache__``), reused by
  every process, the campaign's workers included;
- ``error_model="numpy"``: a float division is the IEEE division, with no zero-divisor check.
  numba's default (``"python"``) tests every divisor and raises ``ZeroDivisionError``; that test
  cost the flight loop about a sixth of its time, and an exception raised inside a compiled loop
  would end the flight instead of letting the loop's own checks judge the step. With
  ``"numpy"`` a division by zero gives ``inf`` or ``nan``, which the kernels' finiteness checks
  (the setpoint, the DOB's input, the estimate) already turn into a refused step. For any
  non-zero divisor the results are the same, bit for bit.

Use it as ``@kernel`` on a function, or ``kernel(f)`` to compile a plain-Python function that
is also called uncompiled.
"""

from numba import njit

__all__ = ["kernel"]

#: The decorator every compiled kernel of the project uses (see the module docstring).
kernel = njit(cache=True, error_model="numpy")
