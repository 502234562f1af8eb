"""``python -m sitl_stub``: same as the ``sitl-stub`` console script."""

from sitl_stub.cli import console

raise SystemExit(console())
