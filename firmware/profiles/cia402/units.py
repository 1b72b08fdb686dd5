"""What a CiA 402 drive counts in, against the wheel's SI quantities holocart works in.

Velocities (0x60FF, 0x606C) in device velocity units, positions (0x6064) in device position
units, both per wheel radian (`drivers.cia402.velocity_units_per_rad_s` /
`position_units_per_rad`; default: encoder increments, per second for velocities), torques
(0x6077) in per mille of the motor's rated torque (0x6076, here the wheel's peak torque), all
in the motor's own direction: the wheel's `inverted` flag is applied on the side that knows
the wheel (the emulated drive at its port side, the master before it sends).
"""

from __future__ import annotations

import math

from holocart.firmware.config import RobotConfig

__all__ = ["AxisUnits", "quick_stop_decel"]


class AxisUnits:
    """Conversions for wheel slot `slot` of `cfg`."""

    __slots__ = ("sign", "vel_per_rad_s", "pos_per_rad", "rated_nm")

    def __init__(self, cfg: RobotConfig, slot: int):
        c = cfg.drivers.cia402
        m = cfg.wheel_motor(slot)
        inc_per_rad = m.counts_per_wheel_rev / (2.0 * math.pi)
        self.sign = -1.0 if cfg.wheels[slot].inverted else 1.0
        self.vel_per_rad_s = float(c.velocity_units_per_rad_s or inc_per_rad)
        self.pos_per_rad = float(c.position_units_per_rad or inc_per_rad)
        #: the torque 0x6077's 1000 per mille stand for (N·m at the wheel)
        self.rated_nm = float(m.peak_torque_nm)

    def velocity(self, wheel_rad_s: float) -> int:
        """A wheel speed as the drive's velocity value (int32, rounded)."""
        v = round(self.sign * wheel_rad_s * self.vel_per_rad_s)
        return max(-(1 << 31), min((1 << 31) - 1, v))

    def wheel_rad_s(self, velocity: float) -> float:
        return self.sign * velocity / self.vel_per_rad_s

    def position(self, wheel_rad: float) -> int:
        """A wheel angle as the drive's position value (int32, wrapping like a drive's counter)."""
        p = round(self.sign * wheel_rad * self.pos_per_rad)
        return (p + (1 << 31)) % (1 << 32) - (1 << 31)

    def wheel_rad(self, position: float) -> float:
        return self.sign * position / self.pos_per_rad

    def torque(self, wheel_nm: float) -> int:
        t = round(self.sign * 1000.0 * wheel_nm / self.rated_nm)
        return max(-32768, min(32767, t))

    def wheel_nm(self, torque: float) -> float:
        return self.sign * torque * self.rated_nm / 1000.0


def quick_stop_decel(cfg: RobotConfig, slot: int) -> int:
    """0x6085 for the wheel in `slot`: `drivers.stop_ramp_rad_s2` in device units per second."""
    return max(1, min(0xFFFFFFFF, round(cfg.drivers.stop_ramp_rad_s2 * AxisUnits(cfg, slot).vel_per_rad_s)))
