"""The driver's velocity PI with feed-forward, torque clamp and conditional-integration anti-windup."""

from __future__ import annotations

import math

__all__ = ["VelocityPI", "INTEGRATOR_BLEED_S"]

#: once a stop ramp holds zero, the integrator decays with this time constant (see `bleed`)
INTEGRATOR_BLEED_S = 0.02


class VelocityPI:
    """torque = ff + kp·err + ∫ki·err dt, clamped to ±limit; the integrator holds while the output
    is clamped in the error's direction, and is itself clamped to ±limit."""

    __slots__ = ("kp", "ki", "limit_nm", "integ", "_bleed_dt", "_bleed_k")

    def __init__(self, kp: float, ki: float, limit_nm: float):
        self.kp = float(kp)
        self.ki = float(ki)
        self.limit_nm = float(limit_nm)
        self.integ = 0.0
        self._bleed_dt = -1.0
        self._bleed_k = 1.0

    def reset(self) -> None:
        self.integ = 0.0

    def step(self, err: float, ff: float, dt: float) -> float:
        """One update: the torque to command (N·m at the wheel)."""
        integ = self.integ
        tmax = self.limit_nm
        tq = ff + self.kp * err + integ
        if tq > tmax:
            tq = tmax
            hold = err > 0.0
        elif tq < -tmax:
            tq = -tmax
            hold = err < 0.0
        else:
            hold = False
        if not hold:
            integ += self.ki * err * dt
            self.integ = tmax if integ > tmax else -tmax if integ < -tmax else integ
        return tq

    def bleed(self, dt: float) -> None:
        """Let the integrator go over dt (a stop ramp holding zero: it wound up against the other
        wheels while each ramped from its own speed; kept, it would hold opposing torques that kick
        the robot when the drivers let go one by one)."""
        if dt != self._bleed_dt:
            self._bleed_dt = dt
            self._bleed_k = math.exp(-dt / INTEGRATOR_BLEED_S)
        self.integ *= self._bleed_k
