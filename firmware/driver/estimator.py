"""The driver's speed estimator, and the matched reference its velocity PI compares against.

Counts: modular differencing of the hardware counter (a 16-bit timer in encoder mode, extended in
software), in the wheel convention.

Speed: counts over the last M ticks divided by their interval (an "M/T" counts-per-interval
estimator; M = `speed_window_s` in whole ticks, at least one, so the lag stays the same in seconds
at any loop rate), then a first-order low-pass at `speed_filter_hz` (exact discretisation,
α = 1 − exp(−2π·f·dt)). Its error bound is simple and testable: at a constant speed every windowed
sample is within one count per window, 2π/(N·M·dt), of the truth, and a first-order filter is a
convex average, so the estimate is too; under a constant acceleration the windowed sample is
exactly the speed at the window's middle, (M·dt)/2 ago. The window divides the quantization ripple
by M where a lower filter corner (or a PLL at the same bandwidth) would divide it far less for the
same lag, and it has no second state to wind up when the counter dies.

Matched reference: the PI does not compare the lagging estimate with the target itself (during a
ramp that difference is lag × acceleration, which Kp turns into torque on top of the feed-forward,
enough to break traction) but with the same estimator applied to the motion the feed-forward
produces. A new target is reached over a span (the node's choice: the measured setpoint interval,
or one tick); the error is the estimator applied to the reference position minus the counted one.
While the loop is open the reference follows the wheel, so closing it is bumpless.
"""

from __future__ import annotations

import math
from collections import deque

__all__ = ["SpeedEstimator"]

_NO_SEGMENT = (0.0, math.nan, 0.0, 1.0)


class SpeedEstimator:
    """`delta(raw)` -> counts moved; `update(dc, dt, now)`; read `count`, `speed`, `err`; once per
    tick after the loop, `follow(closed, target, now, span)` moves the reference."""

    __slots__ = ("rad_per_count", "window", "period_s", "filter_hz", "_sign", "_cmod", "_cmask", "_chalf",
                 "_raw", "count", "speed", "err", "_alpha", "_alpha_dt", "_hist", "_eps", "_closed",
                 "_ref_v0", "_ref_v1", "_seg")

    def __init__(self, counter_bits: int, counts_per_rev: float, sign: int, window: int, filter_hz: float,
                 period_s: float, raw0: int):
        self.rad_per_count = 2.0 * math.pi / counts_per_rev
        self.window = int(window)
        self.period_s = float(period_s)
        self.filter_hz = float(filter_hz)
        self._sign = sign
        self._cmod = 1 << int(counter_bits)
        self._cmask = self._cmod - 1
        self._chalf = self._cmod >> 1
        self._raw = int(raw0) & self._cmask
        self.count = 0                 # wheel-convention counts since boot, unbounded
        self.speed = 0.0               # estimate, wheel convention
        self.err = 0.0                 # the estimator applied to (reference - counted): the PI's error
        self._alpha = 0.0
        self._alpha_dt = -1.0
        #: (count, time, eps) of the last window + 1 ticks
        self._hist: deque[tuple[int, float, float]] = deque(maxlen=self.window + 1)
        self._eps = 0.0                # reference position minus counted position, rad
        self._closed = False           # the loop ran at the last tick
        self._ref_v0 = self._ref_v1 = 0.0   # the reference speed at the last tick and at this one
        self._seg = _NO_SEGMENT        # its ramp to the target: (from, to, start time, duration)

    @property
    def half_range_rad(self) -> float:
        """The largest move differencing can tell apart: half the counter, in wheel radians."""
        return self._chalf * self.rad_per_count

    def delta(self, raw: int) -> int:
        """Counts moved since the last reading, in the wheel convention (modulo the counter)."""
        dc = (raw - self._raw) & self._cmask
        if dc >= self._chalf:
            dc -= self._cmod
        self._raw = raw
        return -dc if self._sign < 0 else dc

    def resync(self, dc: int, dt: float) -> int:
        """After a gap the counter cannot bridge: the count among those the counter allows that is
        closest to the speed estimate × the gap; the estimate restarts from that mean speed."""
        guess = self.speed * dt / self.rad_per_count
        dc += round((guess - dc) / self._cmod) * self._cmod
        self.speed = dc * self.rad_per_count / dt
        return dc

    def update(self, dc: int, dt: float, now: float) -> None:
        self.count += dc
        hist = self._hist
        if dt > 0.0:
            if abs(dt - self._alpha_dt) > 1e-9:
                self._alpha = 1.0 - math.exp(-2.0 * math.pi * self.filter_hz * dt)
                self._alpha_dt = dt
            a = self._alpha
            rpc = self.rad_per_count
            if self._closed:  # the reference minus the counted position (0 while the loop is open)
                eps = self._eps + (self._ref_v0 + self._ref_v1) * 0.5 * dt - dc * rpc
            else:
                eps = 0.0
            self._eps = eps
            hist.append((self.count, now, eps))
            c0, t0, e0 = hist[0]
            span = now - t0
            self.speed += a * ((self.count - c0) * rpc / span - self.speed)
            self.err += a * ((eps - e0) / span - self.err)
        elif not hist:
            hist.append((self.count, now, 0.0))

    def follow(self, closed: bool, target: float, now: float, span: float) -> None:
        """Move the reference: with the loop closed, towards `target`, reached `span` after it
        changed (interpolated); open, it follows the wheel."""
        if closed:  # the matched reference: where the feed-forward takes the wheel by the next tick
            a, b, t0, sp = self._seg
            if target != b:
                a, b, t0, sp = self._ref_v1, target, now, span
                self._seg = (a, b, t0, sp)
            f = (now + self.period_s - t0) / sp
            self._ref_v0 = self._ref_v1
            self._ref_v1 = b if f >= 1.0 else a + (b - a) * f
        else:
            if self._closed:
                self._hist = deque([(c, t_, 0.0) for c, t_, _ in self._hist], maxlen=self.window + 1)
            self._ref_v1 = self.speed
            self._seg = _NO_SEGMENT
            self.err = 0.0
        self._closed = closed

    def lag_s(self) -> float:
        """Lag behind the wheel under a constant acceleration: half the window plus the filter's
        time constant (1 - α)/α periods."""
        p = self.period_s
        return 0.5 * self.window * p + p * (1.0 / (1.0 - math.exp(-2.0 * math.pi * self.filter_hz * p)) - 1.0)
