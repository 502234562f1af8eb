"""Seeded link faults: loss, latency with jitter, duplication and a timed cut, in both directions.

Pure: :meth:`FaultInjector.plan` says what happens to one packet (dropped, delivered once after
some delay, or twice); the server carries it out. Each direction has its own random stream
derived from the seed, so a fault on the uplink does not shift the downlink's draws.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

__all__ = ["FaultConfig", "FaultInjector", "UPLINK", "DOWNLINK"]

UPLINK = 0     #: packets the stub receives
DOWNLINK = 1   #: packets the stub sends


@dataclass(frozen=True)
class FaultConfig:
    """What goes wrong on the link.

    Attributes
    ----------
    loss_prob : float
        Probability that a packet is dropped, each direction. Default 0.0, range [0, 1].
    latency_ms : float
        Fixed one-way delay. Default 0.0, range [0, 10000], ms (wall time).
    jitter_ms : float
        Extra uniform random delay in [0, jitter_ms] per packet. Default 0.0, range [0, 10000], ms.
    duplicate_prob : float
        Probability that a delivered packet is delivered twice. Default 0.0, range [0, 1].
    cut_at_s : float or None
        Simulated time at which the link goes dead (both directions). Default None (never), s.
    cut_for_s : float
        How long the cut lasts. Default 0.0, range [0, 1e6], s (simulated time).
    """

    loss_prob: float = 0.0
    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    duplicate_prob: float = 0.0
    cut_at_s: float | None = None
    cut_for_s: float = 0.0

    def __post_init__(self) -> None:
        for name, lo, hi in (("loss_prob", 0.0, 1.0), ("duplicate_prob", 0.0, 1.0),
                             ("latency_ms", 0.0, 1e4), ("jitter_ms", 0.0, 1e4), ("cut_for_s", 0.0, 1e6)):
            value = getattr(self, name)
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"{name} = {value!r} is outside [{lo}, {hi}]")
        if self.cut_at_s is not None and not (math.isfinite(self.cut_at_s) and self.cut_at_s >= 0.0):
            raise ValueError(f"cut_at_s = {self.cut_at_s!r} must be a time >= 0 s")

    @property
    def active(self) -> bool:
        """Whether any fault is configured."""
        return bool(self.loss_prob or self.latency_ms or self.jitter_ms or self.duplicate_prob
                    or (self.cut_at_s is not None and self.cut_for_s > 0))


class FaultInjector:
    """Decides the fate of each packet.

    Parameters
    ----------
    config : FaultConfig
    seed : int
        Seed of both directions' random streams.
    """

    def __init__(self, config: FaultConfig, seed: int) -> None:
        self.config = config
        self._rng = (random.Random(f"uplink-{seed}"), random.Random(f"downlink-{seed}"))
        self.dropped = [0, 0]
        self.duplicated = [0, 0]

    def cut(self, sim_time_s: float) -> bool:
        """Whether the link is cut at ``sim_time_s``."""
        c = self.config
        return c.cut_at_s is not None and c.cut_at_s <= sim_time_s < c.cut_at_s + c.cut_for_s

    def plan(self, direction: int, sim_time_s: float) -> tuple[float, ...]:
        """Delivery delays in seconds for one packet: ``()`` dropped, one value normal, two duplicated."""
        c = self.config
        if self.cut(sim_time_s):
            self.dropped[direction] += 1
            return ()
        rng = self._rng[direction]
        if c.loss_prob and rng.random() < c.loss_prob:
            self.dropped[direction] += 1
            return ()
        copies = 1
        if c.duplicate_prob and rng.random() < c.duplicate_prob:
            copies = 2
            self.duplicated[direction] += 1
        delays = []
        for _ in range(copies):
            jitter = rng.uniform(0.0, c.jitter_ms) if c.jitter_ms else 0.0
            delays.append((c.latency_ms + jitter) / 1000.0)
        return tuple(delays)
