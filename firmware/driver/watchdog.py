"""The driver's CAN watchdog: fed by what the wire profile says feeds it, checked once per tick.
A timeout of 0 switches it off (ODrive's default), as `set_timeout(0)` does at run time."""

from __future__ import annotations

import math

__all__ = ["Watchdog"]


class Watchdog:
    """`feed(now)` and `expired(now)` are the only two places that touch it (as ODrive's
    `watchdog_feed()` / `watchdog_check()`)."""

    __slots__ = ("timeout_s", "fed_s", "enabled")

    def __init__(self, timeout_s: float):
        self.timeout_s = math.inf
        self.fed_s = -math.inf
        self.enabled = False   # (read every tick: an attribute that set_timeout keeps)
        self.set_timeout(timeout_s)

    def set_timeout(self, timeout_s: float) -> None:
        """The new timeout (s); 0 (or less) switches the watchdog off: it never expires."""
        t = float(timeout_s)
        self.timeout_s = t if t > 0.0 else math.inf
        self.enabled = self.timeout_s != math.inf

    def feed(self, now: float) -> None:
        self.fed_s = now

    def expired(self, now: float) -> bool:
        return now - self.fed_s > self.timeout_s
