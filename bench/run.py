"""Run the benchmarks, print one table, write JSON.

Usage::

    python -m bench.run                 # every bench_*.py module
    python -m bench.run stub replay     # only these
    python -m bench.run --quick         # shorter runs (smoke)
    python -m bench.run --json out.json

Each module ``bench/bench_NAME.py`` defines ``run(quick: bool) -> list[bench.common.Row]``.
Results go to ``bench/results/NAME.json`` and to the combined ``--json`` path.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys
from pathlib import Path

from bench.common import Row, print_table, write_json

HERE = Path(__file__).resolve().parent


def available() -> list[str]:
    return sorted(m.name[len("bench_"):] for m in pkgutil.iter_modules([str(HERE)]) if m.name.startswith("bench_"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.run", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("names", nargs="*", help=f"benchmarks to run (default all: {', '.join(available())})")
    parser.add_argument("--quick", action="store_true", help="shorter runs, for smoke tests")
    parser.add_argument("--json", type=Path, default=HERE / "results" / "all.json", help="combined JSON output path")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    names = args.names or available()
    unknown = [n for n in names if n not in available()]
    if unknown:
        print(f"error: unknown benchmark(s) {', '.join(unknown)}; available: {', '.join(available())}", file=sys.stderr)
        return 2
    rows: list[Row] = []
    for name in names:
        module = importlib.import_module(f"bench.bench_{name}")
        got = module.run(quick=args.quick)
        write_json(got, HERE / "results" / f"{name}.json")
        rows.extend(got)
    print_table(rows)
    write_json(rows, args.json)
    return 0 if all(r.ok is not False for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
