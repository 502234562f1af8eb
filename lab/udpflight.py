"""Fly the companion against a freshly started SITL stub process (demo, tests, benchmarks).

The stub runs as its own process (``python -m sitl_stub``) on free UDP ports and speaks first
to the companion's listening port, exactly as PX4 SITL does; the companion's flight loop runs
in this process. Nothing here is simulated in-process: the two talk real MAVLink over UDP.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path


from companion.flight import CaptureHook, FlightOptions, FlightResult, fly
from sitl_stub.launch import StubProcess, free_udp_port

__all__ = ["StubSettings", "fly_against_stub"]

_LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class StubSettings:
    """How to start the stub for one flight.

    Attributes
    ----------
    lockstep : bool
        Lockstep clock (repeatable, faster than real time). Default True.
    seed : int
        Sensor-noise and fault seed. Default 0.
    payload_mass_kg : float
        True mass of the box the gripper grabs; 0 for a no-box run. Default 0.5.
    sensor_noise : {"default", "none"}
    params_toml : str
        Stub parameter file (airframe etc.), ``""`` for the defaults.
    extra_args : tuple of str
        Further ``sitl-stub`` flags (faults, ``--tlog``...).
    lockstep_idle_s : float
        Wall time without setpoints after which a lockstep stub advances in real time. Default 5
        (so that a capture pause does not let simulated time run).
    """

    lockstep: bool = True
    seed: int = 0
    payload_mass_kg: float = 0.5
    sensor_noise: str = "default"
    params_toml: str = ""
    extra_args: tuple[str, ...] = ()
    lockstep_idle_s: float = 5.0

    def args(self, bind_port: int, companion_port: int) -> list[str]:
        out = ["--bind", f"127.0.0.1:{bind_port}", "--connect", f"udpout:127.0.0.1:{companion_port}",
               "--seed", str(self.seed), "--payload-mass-kg", repr(float(self.payload_mass_kg)),
               "--sensor-noise", self.sensor_noise]
        if self.lockstep:
            out += ["--lockstep", "--lockstep-idle-s", repr(float(self.lockstep_idle_s))]
        if self.params_toml:
            out += ["--params", self.params_toml]
        return out + list(self.extra_args)


async def fly_against_stub(options: FlightOptions, stub: StubSettings = StubSettings(), *,
                           capture: CaptureHook | None = None,
                           truth_csv: Path | None = None) -> tuple[FlightResult, str]:
    """Start a stub, fly ``options`` against it, stop it.

    ``options.connect_url`` is replaced by the port the stub speaks to. Against a lockstep stub the
    lateness screen is off (``max_sample_lateness_s = 0``): the stub's clock advances only with the
    companion's setpoints (for ``lockstep_idle_s`` of silence), so no sample can queue behind a
    stall, and a loaded machine that slows the lockstep clock to about real time must not let the
    screen's rate guard take it for a real-time one (the flight would then not repeat bit for
    bit). Returns the flight result and the stub's log text.
    """
    bind_port, companion_port = free_udp_port(), free_udp_port()
    args = stub.args(bind_port, companion_port)
    if truth_csv is not None:
        args += ["--truth-csv", str(truth_csv)]
    opts = dataclasses.replace(options, connect_url=f"udpin:127.0.0.1:{companion_port}")
    if stub.lockstep:
        opts = dataclasses.replace(opts, max_sample_lateness_s=0.0)
    proc = StubProcess(args)
    async with proc:
        result = await fly(opts, capture=capture)
        log = proc.stderr_text()
    return result, log
