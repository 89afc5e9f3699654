"""The allowed range of every config size and rate, checked at load time by each config
dataclass's ``__post_init__`` (the config loader prefixes the key's section)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

MAX_COPIES = 65_536  # env copies (or rollouts) vectorised at once: more would not fit in memory
MAX_COUNT = 10_000_000  # iterations, episodes, evaluations: a run of that many would not finish


@dataclass(frozen=True)
class Range:
    """A closed (or, with ``low_open`` / ``high_open``, half-open) interval of allowed values."""

    low: float
    high: float
    low_open: bool = False
    high_open: bool = False

    def __contains__(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        above = value > self.low if self.low_open else value >= self.low
        below = value < self.high if self.high_open else value <= self.high
        return above and below

    def __str__(self) -> str:
        def num(x: float) -> str:
            return f"{x:,.0f}" if float(x).is_integer() and abs(x) >= 1000 else f"{x:g}"

        return f"{'(' if self.low_open else '['}{num(self.low)}, {num(self.high)}{')' if self.high_open else ']'}"


SIZE = Range(1, MAX_COPIES)  # env copies, batches
COUNT = Range(1, MAX_COUNT)  # at least one
COUNT0 = Range(0, MAX_COUNT)  # 0 = off / none
FRACTION = Range(0, 1)
PROBABILITY = Range(0, 1, low_open=True)
RATE = Range(0, 1, low_open=True)  # learning rates, clip ranges
WEIGHT = Range(0, 1e6)


def check_ranges(obj: Any, ranges: Mapping[str, Range]) -> None:
    """A ValueError naming the first field of ``obj`` outside its range (and the range)."""
    for key, allowed in ranges.items():
        value = getattr(obj, key)
        if value not in allowed:
            raise ValueError(f"{key} must be in {allowed}, got {value!r}")
