"""The companion flown against the world: in-process flights of the companion's real pipeline
on the stub's simulator, stub processes for UDP flights, the demo and the campaign.

The only package (below the CLI) that imports both ``companion`` and ``sitl_stub``.
"""
