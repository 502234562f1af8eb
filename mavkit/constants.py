"""Physical constants shared by the world and the companion (SI units)."""

#: Standard gravity used by the project's models, m/s^2 (the paper's value).
GRAVITY_M_S2 = 9.81
