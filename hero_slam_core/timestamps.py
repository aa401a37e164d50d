"""Float seconds <-> integer nanoseconds (ROS stamps, rosbag2 times), rounded exactly once."""

from __future__ import annotations

import math
from fractions import Fraction

NS_PER_S = 1_000_000_000


def seconds_to_ns(seconds: float) -> int:
    """Nanoseconds nearest to ``seconds``, from the float's exact value (no 1e9-product rounding)."""
    if not math.isfinite(seconds):
        raise ValueError(f"cannot stamp a non-finite time {seconds}")
    return round(Fraction(seconds) * NS_PER_S)
