"""Configuration: TOML files -> frozen dataclasses, with unknown keys rejected.

Every parameter set in the project (airframe, controller gains, DOB, link, stub
personality) is a frozen dataclass whose field names carry their unit
(``mass_kg``, ``rate_hz``, ``thrust_norm``). This module is the one place that
turns a mapping (from a TOML file or a command line) into such a dataclass, so
the same validation rules apply everywhere:

* unknown keys are an error that names the key and the accepted ones;
* nested dataclasses are built from nested tables;
* tuples are built from lists;
* numbers are coerced to the annotated ``float``/``int``/``bool`` type with a clear
  error for anything else.

Examples
--------
>>> from dataclasses import dataclass
>>> @dataclass(frozen=True)
... class Gains:
...     kp: float = 1.0
...     kd: float = 1.0
>>> from_mapping(Gains, {"kp": 2})
Gains(kp=2.0, kd=1.0)
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from pathlib import Path
from typing import Any, Mapping, TypeVar

T = TypeVar("T")

__all__ = ["ConfigError", "check_ranges", "describe_fields", "from_mapping", "load_toml", "param", "read_toml",
           "replace_checked", "to_mapping"]


class ConfigError(ValueError):
    """A configuration value or key is invalid (the message says which and why)."""


def _coerce(name: str, annotation: Any, value: Any, base: Any = None) -> Any:
    origin = typing.get_origin(annotation)
    if dataclasses.is_dataclass(annotation) and isinstance(annotation, type):
        if dataclasses.is_dataclass(value):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{name}: expected a table, got {type(value).__name__}")
        return from_mapping(annotation, value, _prefix=f"{name}.", _base=base)
    if origin is tuple:
        args = typing.get_args(annotation)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{name}: expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(f"{name}[{i}]", args[0], v) for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{name}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(f"{name}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value)))
    if origin is typing.Union or origin is getattr(__import__("types"), "UnionType", None):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if value is None:
            return None
        return _coerce(name, args[0], value)
    if origin is typing.Literal:
        allowed = typing.get_args(annotation)
        if value not in allowed:
            raise ConfigError(f"{name}: {value!r} is not one of {', '.join(map(repr, allowed))}")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name}: expected true or false, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{name}: expected a finite number, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name}: expected an integer, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {value!r}")
        return value
    return value


def from_mapping(cls: type[T], mapping: Mapping[str, Any], *, _prefix: str = "", _base: Any = None) -> T:
    """Build the frozen dataclass ``cls`` from ``mapping``.

    Parameters
    ----------
    cls : dataclass type
        The parameter class; fields absent from ``mapping`` keep their defaults. A nested table
        starts from the enclosing field's own default, which may differ from its class's (a
        ``sync: SyncParams = field(default_factory=lambda: SyncParams(threshold=12.0))`` given only
        another key keeps threshold 12).
    mapping : mapping of str to value
        Typically a TOML table.

    Returns
    -------
    instance of ``cls``

    Raises
    ------
    ConfigError
        On an unknown key, a wrong type, or a value the dataclass's own
        ``__post_init__`` validation refuses.
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(mapping) - set(fields))
    if unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join(_prefix + k for k in unknown)} for {cls.__name__}; "
            f"accepted: {', '.join(sorted(fields))}"
        )
    hints = typing.get_type_hints(cls)
    kwargs = {k: _coerce(_prefix + k, hints[k], v, _field_default(fields[k])) for k, v in mapping.items()}
    try:
        return dataclasses.replace(_base, **kwargs) if isinstance(_base, cls) else cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{_prefix or cls.__name__}: {exc}") from None


def _field_default(f: dataclasses.Field) -> Any:
    """The field's default value (its factory called), or None without one."""
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def read_toml(path: str | Path, *, tables: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Read a TOML file; with ``tables``, only those top-level tables are accepted.

    Raises
    ------
    ConfigError
        If the file is missing, is not valid TOML, or has a table not in ``tables``.
    """
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except (IsADirectoryError, PermissionError) as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    if tables is not None:
        unknown = sorted(set(data) - set(tables))
        if unknown:
            raise ConfigError(f"{path}: unknown table(s) {', '.join(unknown)}; accepted: {', '.join(tables)}")
        for name in tables:
            if not isinstance(data.get(name, {}), Mapping):
                raise ConfigError(f"{path}: [{name}] is not a table")
    return data


def load_toml(cls: type[T], path: str | Path, *, table: str | None = None) -> T:
    """Load ``cls`` from a TOML file (optionally from one of its tables).

    Raises
    ------
    ConfigError
        If the file is missing, is not valid TOML, or holds invalid values.
    """
    data = read_toml(path)
    if table is not None:
        data = data.get(table, {})
        if not isinstance(data, Mapping):
            raise ConfigError(f"{path}: [{table}] is not a table")
    return from_mapping(cls, data)


def replace_checked(instance: T, **changes: Any) -> T:
    """``dataclasses.replace`` with the same key and type checks as :func:`from_mapping`."""
    merged = {**to_mapping(instance, shallow=True), **changes}
    return from_mapping(type(instance), merged)


def to_mapping(instance: Any, *, shallow: bool = False) -> dict[str, Any]:
    """The dataclass as a plain dict (tuples become lists unless ``shallow``)."""
    if shallow:
        return {f.name: getattr(instance, f.name) for f in dataclasses.fields(instance) if f.init}
    out = dataclasses.asdict(instance)

    def fix(v: Any) -> Any:
        if isinstance(v, tuple):
            return [fix(x) for x in v]
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        return v

    return fix(out)


def param(default: Any, unit: str = "", lo: float | None = None, hi: float | None = None, *,
          lo_open: bool = False, hi_open: bool = False) -> Any:
    """A dataclass field whose range and unit are declared once, in its metadata.

    :func:`check_ranges` validates against it, :func:`describe_fields` writes help text from it.

    Parameters
    ----------
    default : object
        The default value (immutable).
    unit : str, optional
        SI unit (``"m"``, ``"s"``, ``"N"``, ``"1"`` for dimensionless); empty if not a quantity.
    lo, hi : float, optional
        Bounds; ``None`` means unbounded on that side.
    lo_open, hi_open : bool, default False
        Whether the bound itself is excluded.
    """
    return dataclasses.field(default=default, metadata={"unit": unit, "range": (lo, hi),
                                                        "open": (lo_open, hi_open)})


def _range_text(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    if lo is not None and hi is not None:
        return f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo:g}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {hi:g}"
    return ""


def check_ranges(instance: Any, *, prefix: str = "") -> None:
    """Check every field declared with :func:`param` against its range.

    Raises
    ------
    ConfigError
        Naming the first field out of range (or not finite), its value, range and unit.
    """
    for f in dataclasses.fields(instance):
        lo, hi = f.metadata.get("range", (None, None))
        if lo is None and hi is None:
            continue
        lo_open, hi_open = f.metadata.get("open", (False, False))
        value = getattr(instance, f.name)
        if value is None:
            continue
        bad = isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
        if not bad:
            bad = ((lo is not None and (value <= lo if lo_open else value < lo))
                   or (hi is not None and (value >= hi if hi_open else value > hi)))
        if bad:
            unit = f.metadata.get("unit", "")
            raise ConfigError(f"{prefix}{f.name} = {value!r} is out of range "
                              f"{_range_text(lo, hi, lo_open, hi_open)}{' ' + unit if unit else ''}")


def describe_fields(cls: type) -> list[str]:
    """One line per field: ``name = default  [range] unit`` (for ``--help`` and docs)."""
    lines = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        default = f.default if f.default is not dataclasses.MISSING else "(table)"
        lo, hi = f.metadata.get("range", (None, None))
        rng = _range_text(lo, hi, *f.metadata.get("open", (False, False)))
        unit = f.metadata.get("unit", "")
        extra = "  ".join(x for x in (rng, unit) if x)
        lines.append(f"{f.name} = {default!r}{'  ' + extra if extra else ''}")
    return lines
