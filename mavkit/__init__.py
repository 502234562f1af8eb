"""What the simulated world and the companion both stand on: MAVLink connection URLs, the
``.tlog`` format, the TOML-to-frozen-dataclass configuration reader, physical constants,
the decorator that compiles the numeric kernels.

Imports nothing else of the project.
"""
