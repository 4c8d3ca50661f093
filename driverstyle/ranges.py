"""Valid ranges of the counts and amounts a user gives: command-line flags, grid keys.

One :class:`Range` per kind of value, so that a flag and the grid key that sets the same thing
are checked alike and their messages state the same valid range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Range:
    """Whole numbers (``integer``) or finite numbers in ``[low, high]``; ``low_open`` excludes ``low``."""

    integer: bool
    low: float | None = None
    high: float | None = None
    low_open: bool = False

    def __post_init__(self) -> None:
        if self.low is not None and self.high is not None and not self.low < self.high:
            raise ValueError(f"empty range [{self.low}, {self.high}]")

    def describe(self) -> str:
        """The range in words, e.g. ``a whole number ≥ 1`` or ``a number > 0``."""
        kind = "a whole number" if self.integer else "a number"
        low, high = (None if x is None else str(int(x)) if self.integer else f"{x:g}" for x in (self.low, self.high))
        if low is not None and high is not None:
            return f"{kind} in {'(' if self.low_open else '['}{low}, {high}]"
        if low is not None:
            return f"{kind} {'>' if self.low_open else '≥'} {low}"
        if high is not None:
            return f"{kind} ≤ {high}"
        return kind

    def contains(self, value) -> bool:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if self.integer and not isinstance(value, int):
            return False
        if not math.isfinite(value):
            return False
        if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
            return False
        return self.high is None or value <= self.high

    def check(self, value, name: str):
        """``value`` if it lies in the range; else ``ValueError`` naming ``name`` and the range."""
        if not self.contains(value):
            raise ValueError(f"{name} must be {self.describe()}, got {value!r}")
        return value

    def parse(self, text: str):
        """The value of a command-line string; ``ValueError`` (the range, the text) if it is not in range."""
        try:
            value = int(text) if self.integer else float(text)
        except ValueError:
            raise ValueError(f"must be {self.describe()}, got {text!r}") from None
        if not self.contains(value):
            raise ValueError(f"must be {self.describe()}, got {text!r}")
        return value


#: A number of things: episodes, drivers, workers, epochs, vehicles.
COUNT = Range(integer=True, low=1)
#: A count that may be zero (history rows, background vehicles).
COUNT_OR_ZERO = Range(integer=True, low=0)
#: A seed: numpy's SeedSequence takes non-negative integers; 32 bits keep it portable.
SEED = Range(integer=True, low=0, high=2**32 - 1)
#: A positive amount: a duration or timeout (s), a learning rate.
POSITIVE = Range(integer=False, low=0.0, low_open=True)
#: A non-negative amount (s, m/s).
NON_NEGATIVE = Range(integer=False, low=0.0)
#: A fraction in [0, 1].
FRACTION = Range(integer=False, low=0.0, high=1.0)
