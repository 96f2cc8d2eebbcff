"""Service clocks: each service stands for its own workstation with its own clock.

A service's clock is a monotonic source with a configurable offset and drift, so that
nothing in fixlab can silently assume that two services' clocks agree (the paper's three
machines had independent clocks). The source is injectable for tests.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Iterator


class ServiceClock:
    """stamp = source() * (1 + drift_ppm * 1e-6) + offset_s, in seconds."""

    __slots__ = ("_source", "drift_ppm", "offset_s")

    def __init__(
        self,
        *,
        offset_s: float = 0.0,
        drift_ppm: float = 0.0,
        source: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (math.isfinite(offset_s) and math.isfinite(drift_ppm)):
            raise ValueError("clock offset and drift must be finite numbers")
        if abs(drift_ppm) >= 1e6:
            raise ValueError(f"clock drift {drift_ppm} ppm would stop or reverse the clock")
        self.offset_s = offset_s
        self.drift_ppm = drift_ppm
        self._source = source

    def now_s(self) -> float:
        """This service's time now."""
        return self.reading_at(self._source())

    def reading_at(self, source_s: float) -> float:
        """What this clock reads when its source reads `source_s`."""
        return source_s * (1.0 + self.drift_ppm * 1e-6) + self.offset_s

    def source_at(self, reading_s: float) -> float:
        """The source's time when this clock reads `reading_s` (the inverse)."""
        return (reading_s - self.offset_s) / (1.0 + self.drift_ppm * 1e-6)

    def elapsed(self, source_s: float) -> float:
        """How much this clock advances while its source advances `source_s`."""
        return source_s * (1.0 + self.drift_ppm * 1e-6)

    def source_elapsed(self, reading_s: float) -> float:
        """How much the source advances while this clock advances `reading_s` (a period on
        this clock, on the source's time line)."""
        return reading_s / (1.0 + self.drift_ppm * 1e-6)

    def __repr__(self) -> str:
        return f"ServiceClock(offset_s={self.offset_s}, drift_ppm={self.drift_ppm})"


class Stamper:
    """Hands out (stamp_s, seq) for outgoing messages: one sequence per channel, from 0."""

    def __init__(self, clock: ServiceClock) -> None:
        self.clock = clock
        self._sequences: dict[str, Iterator[int]] = {}

    def next(self, channel: str) -> tuple[float, int]:
        sequence = self._sequences.setdefault(channel, itertools.count())
        return self.clock.now_s(), next(sequence)
