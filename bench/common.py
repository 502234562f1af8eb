"""Shared pieces of the benchmarks: a result row, timing helpers, table and JSON output.

Performance figures here are medians, percentiles or ratios measured side by side in one run:
the machines are shared and noisy, so absolute seconds are reported but goals are checked on
figures that survive noise.
"""

from __future__ import annotations

import json
import platform
import statistics
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterable

__all__ = ["Row", "median_time_s", "percentile", "print_table", "write_json"]


@dataclass(frozen=True)
class Row:
    """One measured figure.

    Attributes
    ----------
    bench : str
        Benchmark module name, e.g. ``"stub"``.
    name : str
        What was measured, e.g. ``"bare real-time factor"``.
    value : float
        The figure.
    unit : str
        Its unit (``"x"``, ``"ms"``, ``"MB"``, ``"msg/s"``...).
    goal : str
        The target as text (``">= 60"``), or ``""`` for information only.
    ok : bool or None
        Whether the goal is met (None when there is no goal).
    """

    bench: str
    name: str
    value: float
    unit: str
    goal: str = ""
    ok: bool | None = None


def median_time_s(fn: Callable[[], object], *, repeats: int = 7, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples)


def percentile(values: Iterable[float], q: float) -> float:
    """The ``q``-th percentile (0..100) by linear interpolation."""
    data = sorted(values)
    if not data:
        return float("nan")
    pos = (len(data) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(data) - 1)
    return data[lo] + (data[hi] - data[lo]) * (pos - lo)


def print_table(rows: list[Row]) -> str:
    """Format rows as a fixed-width table (returned and printed)."""
    header = ("bench", "figure", "value", "unit", "goal", "ok")
    body = [
        (r.bench, r.name, f"{r.value:.4g}", r.unit, r.goal, "" if r.ok is None else ("yes" if r.ok else "NO"))
        for r in rows
    ]
    widths = [max(len(str(x)) for x in col) for col in zip(header, *body)]
    lines = ["  ".join(str(x).ljust(w) for x, w in zip(line, widths)) for line in [header, *body]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    text = "\n".join(lines)
    print(text)
    return text


def write_json(rows: list[Row], path: Path) -> None:
    """Write rows plus machine facts as JSON."""
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "machine": {"python": platform.python_version(), "platform": platform.platform(),
                    "processor": platform.processor()},
        "time_unix_s": time.time(),
        "rows": [asdict(r) for r in rows],
    }
    path.write_text(json.dumps(payload, indent=2))
