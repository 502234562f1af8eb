"""World distributions for campaigns: a TOML file of ranges -> one seeded world per sample.

File schema (every key optional; absent keys keep the matched world: today's stub)::

    [payload]   box_class, mass_offset_kg, onset_delay_s, release_delay_s, transient_s, shape,
                missed_grasp_probability
    [airframe]  mass_scale, thrust_scale, motor_time_constant_s
    [sensors]   noise_scale
    [wind]      gust_peak_m_s, gust_duration_s

A value is a fixed number, a two-number list ``[lo, hi]`` (a uniform range; integers at both
ends draw integers, inclusive), or a list of strings (a uniform choice). Unknown tables or keys
are rejected with an error naming the file and the key. Box class ``k`` weighs ``0.1 k`` kg; the
true mass is that plus ``mass_offset_kg``. The gust starts at a uniform time in the carry
(``[t_grasp, t_release - gust_duration_s]``).

:func:`sample_world` draws sample ``i`` from ``numpy.random.SeedSequence([seed, i])``, so a
sample's world depends on ``(seed, i)`` only, not on which worker draws it or in which order.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from sitl_stub.params import SensorNoise, StubParams

__all__ = ["SHIPPED_WORLDS", "WorldError", "WorldSample", "default_world_path", "load_world", "resolve_world",
           "sample_world", "shipped_world_path", "stub_params_for"]

CLASS_MASS_STEP_KG = 0.1
SHAPES = ("smoothstep", "linear", "exponential", "strap")

#: Accepted keys per table, with the matched-world value used when a key is absent.
SCHEMA: dict[str, dict[str, Any]] = {
    "payload": {"box_class": 5, "mass_offset_kg": 0.0, "onset_delay_s": 0.0, "release_delay_s": 0.0,
                "transient_s": 1.0, "shape": "smoothstep", "missed_grasp_probability": 0.0},
    "airframe": {"mass_scale": 1.0, "thrust_scale": 1.0, "motor_time_constant_s": 0.03},
    "sensors": {"noise_scale": 1.0},
    "wind": {"gust_peak_m_s": 0.0, "gust_duration_s": 1.0},
}
_LIMITS = {"box_class": (1, 5), "mass_offset_kg": (-0.5, 0.5), "onset_delay_s": (0.0, 10.0),
           "release_delay_s": (0.0, 10.0), "transient_s": (0.01, 60.0), "missed_grasp_probability": (0.0, 1.0),
           "mass_scale": (0.5, 2.0), "thrust_scale": (0.5, 2.0), "motor_time_constant_s": (0.0, 0.5),
           "noise_scale": (0.0, 100.0), "gust_peak_m_s": (-20.0, 20.0), "gust_duration_s": (0.05, 10.0)}


class WorldError(ValueError):
    """A world file is missing, malformed, or has an unknown key or a bad value (the message says which)."""


@dataclass(frozen=True)
class WorldSample:
    """One drawn world (the ``world`` record of a campaign flight)."""

    box_class: int
    box_mass_kg: float
    onset_delay_s: float
    release_delay_s: float
    transient_s: float
    shape: str
    missed_grasp: bool
    mass_scale: float
    thrust_scale: float
    motor_time_constant_s: float
    noise_scale: float
    gust_peak_m_s: float
    gust_duration_s: float
    gust_start_s: float

    def to_dict(self) -> dict:
        """As a plain dict (JSON-ready)."""
        return dataclasses.asdict(self)


def default_world_path() -> Path:
    """The shipped default world (``warehouse``)."""
    return shipped_world_path("warehouse")


#: The worlds shipped in ``lab/worlds``: ``warehouse`` (the default: the uncertainty of a real
#: warehouse) and ``matched`` (the world the companion's models assume; only the class is drawn).
SHIPPED_WORLDS = ("warehouse", "matched", "pickup", "heavy", "pickup_loadcell")


def shipped_world_path(name: str) -> Path:
    """The file of a shipped world (:data:`SHIPPED_WORLDS`)."""
    if name not in SHIPPED_WORLDS:
        raise WorldError(f"no shipped world {name!r}; shipped: {', '.join(SHIPPED_WORLDS)}")
    return Path(str(resources.files("lab") / "worlds" / f"{name}.toml"))


def resolve_world(spec: str | Path | None) -> Path:
    """A world file from a path or a shipped world's name (``None``: the default).

    A name of :data:`SHIPPED_WORLDS` that is not also an existing file names the shipped world.
    """
    if spec is None:
        return default_world_path()
    if str(spec) in SHIPPED_WORLDS and not Path(spec).exists():
        return shipped_world_path(str(spec))
    return Path(spec)


def _check_value(where: str, key: str, value: Any) -> Any:
    lo, hi = _LIMITS.get(key, (None, None))

    def num(v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise WorldError(f"{where}: {key} = {value!r}: expected a number, a [lo, hi] range or a list of strings")
        if lo is not None and not (lo <= v <= hi):
            raise WorldError(f"{where}: {key} = {value!r} is outside [{lo}, {hi}]")
        return v

    if key == "shape":
        choices = [value] if isinstance(value, str) else value
        if not isinstance(choices, list) or not choices or not all(isinstance(c, str) for c in choices):
            raise WorldError(f"{where}: shape = {value!r}: expected a shape name or a list of them")
        bad = [c for c in choices if c not in SHAPES]
        if bad:
            raise WorldError(f"{where}: shape {bad[0]!r} is not one of {', '.join(SHAPES)}")
        return list(choices)
    if isinstance(value, list):
        if len(value) != 2 or any(isinstance(v, str) for v in value):
            raise WorldError(f"{where}: {key} = {value!r}: a range is a list of two numbers [lo, hi]")
        a, b = num(value[0]), num(value[1])
        if a > b:
            raise WorldError(f"{where}: {key} = {value!r}: lo > hi")
        if key == "box_class" and not (isinstance(a, int) and isinstance(b, int)):
            raise WorldError(f"{where}: box_class = {value!r}: classes are integers")
        return [a, b]
    v = num(value)
    if key == "box_class" and not isinstance(v, int):
        raise WorldError(f"{where}: box_class = {value!r}: classes are integers")
    return v


def load_world(path: str | Path | None = None) -> dict[str, dict[str, Any]]:
    """Read and check a world file (``None``: the shipped default; a name of :data:`SHIPPED_WORLDS`:
    that shipped world); returns the distribution as read.

    Raises
    ------
    WorldError
        Missing or unreadable file, invalid TOML, an unknown table or key (named with the file),
        or a bad value.
    """
    path = resolve_world(path)
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as exc:
        raise WorldError(f"{path}: cannot read the world file ({exc.strerror or exc}); a shipped world is named "
                         f"by one of: {', '.join(SHIPPED_WORLDS)}") from None
    except tomllib.TOMLDecodeError as exc:
        raise WorldError(f"{path}: invalid TOML ({exc})") from None
    out: dict[str, dict[str, Any]] = {}
    for table, body in raw.items():
        if table not in SCHEMA:
            raise WorldError(f"{path}: unknown table [{table}]; accepted: {', '.join(SCHEMA)}")
        if not isinstance(body, dict):
            raise WorldError(f"{path}: {table} must be a table")
        for key, value in body.items():
            if key not in SCHEMA[table]:
                raise WorldError(f"{path}: unknown key {table}.{key}; accepted: {', '.join(SCHEMA[table])}")
            out.setdefault(table, {})[key] = _check_value(str(path), f"{key}", value)
    return out


def _draw(rng: np.random.Generator, spec: Any) -> Any:
    if isinstance(spec, list) and spec and isinstance(spec[0], str):
        return spec[int(rng.integers(len(spec)))]
    if isinstance(spec, list):
        a, b = spec
        if isinstance(a, int) and isinstance(b, int) and not isinstance(a, bool):
            return int(rng.integers(a, b + 1))
        return float(rng.uniform(a, b))
    return spec


def sample_world(dist: dict[str, dict[str, Any]], seed: int, index: int, *, t_grasp_s: float = 5.0,
                 t_release_s: float = 15.0) -> WorldSample:
    """Draw world ``index`` of a campaign seeded ``seed`` (every key drawn, in a fixed order).

    A range (``[lo, hi]``, or a list of strings) consumes one draw; a fixed number consumes none.
    To change one factor and keep every other draw of every sample (a paired counterfactual),
    write the new value as a degenerate range, ``onset_delay_s = [0.0, 0.0]``: a plain
    ``onset_delay_s = 0.0`` shifts the draws of the keys after it.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))
    v: dict[str, Any] = {}
    for table, keys in SCHEMA.items():  # fixed order: the same draws whatever the file's key order
        for key, default in keys.items():
            v[key] = _draw(rng, dist.get(table, {}).get(key, default))
    missed = bool(rng.uniform() < float(v["missed_grasp_probability"]))
    u_start = float(rng.uniform())
    latest = max(t_grasp_s, t_release_s - float(v["gust_duration_s"]))
    box_class = int(v["box_class"])
    return WorldSample(
        box_class=box_class, box_mass_kg=max(0.0, CLASS_MASS_STEP_KG * box_class + float(v["mass_offset_kg"])),
        onset_delay_s=float(v["onset_delay_s"]), release_delay_s=float(v["release_delay_s"]),
        transient_s=float(v["transient_s"]), shape=str(v["shape"]), missed_grasp=missed,
        mass_scale=float(v["mass_scale"]), thrust_scale=float(v["thrust_scale"]),
        motor_time_constant_s=float(v["motor_time_constant_s"]), noise_scale=float(v["noise_scale"]),
        gust_peak_m_s=float(v["gust_peak_m_s"]), gust_duration_s=float(v["gust_duration_s"]),
        gust_start_s=t_grasp_s + u_start * (latest - t_grasp_s))


def stub_params_for(world: WorldSample, base: StubParams | None = None) -> StubParams:
    """The stub's truth for a world: airframe mismatch, payload, noise scale and gust on ``base``."""
    base = base if base is not None else StubParams()
    a = base.airframe
    airframe = dataclasses.replace(a, mass_kg=a.mass_kg * world.mass_scale,
                                   max_thrust_per_rotor_n=a.max_thrust_per_rotor_n * world.thrust_scale,
                                   motor_time_constant_s=world.motor_time_constant_s)
    payload = dataclasses.replace(base.payload, mass_kg=world.box_mass_kg, transient_s=world.transient_s,
                                  shape=world.shape, onset_delay_s=world.onset_delay_s,
                                  release_delay_s=world.release_delay_s, missed_grasp=world.missed_grasp)
    sensors: SensorNoise = dataclasses.replace(base.sensors, noise_scale=world.noise_scale)
    wind = dataclasses.replace(base.wind, gust_peak_m_s=world.gust_peak_m_s, gust_duration_s=world.gust_duration_s,
                               gust_start_s=world.gust_start_s)
    return dataclasses.replace(base, airframe=airframe, payload=payload, sensors=sensors, wind=wind)

