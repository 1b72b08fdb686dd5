"""A controlled stop (category 1): the velocity target ramps from the wheel's speed to zero, then the
driver waits for the wheel to be really at rest before it takes the torque off."""

from __future__ import annotations

__all__ = ["StopRamp", "STOP_HOLD_MAX_S", "STOP_SETTLE_S"]

#: after a stop ramp reaches zero, wait at most this long for the wheel to stop before letting go
STOP_HOLD_MAX_S = 1.0
#: ... and the wheel must have been within the zero band this long: the chassis may still carry
#: momentum that spins a wheel up again once its torque is off (a diagonal on Mecanum turns only
#: two of the four wheels), so every wheel holds zero until the robot is really at rest.
STOP_SETTLE_S = 0.1


class StopRamp:
    """`start(speed)`, then each tick `step(dt)` -> (target, feed-forward torque); once the target
    is 0, `done(speed, now)` says when the wheel has settled (or the hold has lasted too long)."""

    __slots__ = ("rate", "ff_nm", "zero_band", "target", "_zero_since", "_still_since")

    def __init__(self, rate_rad_s2: float, ff_nm: float, zero_band_rad_s: float):
        """ff_nm: the ramp's own feed-forward torque (the wheel's inertia × the ramp, ODrive's
        `inertia * input_vel_accel`); the chassis' share is left to the PI."""
        self.rate = float(rate_rad_s2)
        self.ff_nm = float(ff_nm)
        self.zero_band = float(zero_band_rad_s)
        self.target = 0.0
        self._zero_since = -1.0
        self._still_since = -1.0

    def start(self, speed: float) -> None:
        self.target = speed
        self._zero_since = self._still_since = -1.0

    def step(self, dt: float) -> tuple[float, float]:
        """Move the target towards zero by rate·dt; (target, feed-forward)."""
        step = self.rate * dt
        t = self.target
        if t > step:
            t -= step
            ff = -self.ff_nm
        elif t < -step:
            t += step
            ff = self.ff_nm
        else:  # the last, partial step, with its share of the feed-forward (then 0)
            ff = -self.ff_nm * t / step if step > 0.0 else 0.0
            t = 0.0
        self.target = t
        return t, ff

    def done(self, speed: float, now: float) -> bool:
        """With the target at zero: has the wheel been within the zero band for STOP_SETTLE_S, or
        the target at zero for STOP_HOLD_MAX_S?"""
        if self._zero_since < 0.0:
            self._zero_since = now
        if abs(speed) > self.zero_band:
            self._still_since = -1.0
        elif self._still_since < 0.0:
            self._still_since = now
        return ((self._still_since >= 0.0 and now - self._still_since >= STOP_SETTLE_S - 1e-9)
                or now - self._zero_since >= STOP_HOLD_MAX_S)
