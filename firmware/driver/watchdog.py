"""The driver's CAN watchdog: fed by what the wire profile says feeds it, checked once per tick."""

from __future__ import annotations

import math

__all__ = ["Watchdog"]


class Watchdog:
    """`feed(now)` and `expired(now)` are the only two places that touch it (as ODrive's
    `watchdog_feed()` / `watchdog_check()`)."""

    __slots__ = ("timeout_s", "fed_s")

    def __init__(self, timeout_s: float):
        self.timeout_s = float(timeout_s)
        self.fed_s = -math.inf

    def feed(self, now: float) -> None:
        self.fed_s = now

    def expired(self, now: float) -> bool:
        return now - self.fed_s > self.timeout_s
