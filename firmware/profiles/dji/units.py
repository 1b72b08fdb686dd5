"""What a DJI ESC counts in (rotor angle in 1/8192 turn, rotor rpm, current in A, all in the
motor's own direction) against the wheel's SI quantities, in the wheel convention.

The emulated ESC uses the plant's motor (`motor.gear_ratio`); the controller uses the gearbox its
chassis code believes in (`drivers.dji.gear_ratio`, default the same). The wheel's `inverted`
flag is applied by whoever knows the wheel: the ESC at its port, the controller before it sends.
"""

from __future__ import annotations

import math

from holocart.bus.djiesc import ANGLE_COUNTS
from holocart.firmware.config import RobotConfig

__all__ = ["RotorUnits"]


class RotorUnits:
    """Conversions for wheel slot `slot` of `cfg`; `controller`: with the controller's gear ratio."""

    __slots__ = ("sign", "gear_ratio", "counts_per_wheel_rev", "wheel_rad_s_per_rpm", "rpm_per_wheel_rad_s",
                 "wheel_nm_per_a", "current_limit_a")

    def __init__(self, cfg: RobotConfig, slot: int, controller: bool = False):
        m = cfg.wheel_motor(slot)
        g = cfg.drivers.dji.gear_ratio if controller and cfg.drivers.dji.gear_ratio is not None else m.gear_ratio
        self.sign = -1.0 if cfg.wheels[slot].inverted else 1.0
        self.gear_ratio = float(g)
        #: rotor angle counts per wheel turn (not an integer: 8192 × 3591/187)
        self.counts_per_wheel_rev = ANGLE_COUNTS * self.gear_ratio
        self.wheel_rad_s_per_rpm = 2.0 * math.pi / 60.0 / self.gear_ratio
        self.rpm_per_wheel_rad_s = 1.0 / self.wheel_rad_s_per_rpm
        #: torque at the wheel per amp (through the gearbox and its efficiency)
        self.wheel_nm_per_a = m.torque_constant_nm_per_a * self.gear_ratio * m.gear_efficiency
        self.current_limit_a = float(m.current_limit_a)

    def wheel_rad_s(self, rpm: float) -> float:
        return self.sign * rpm * self.wheel_rad_s_per_rpm

    def rpm(self, wheel_rad_s: float) -> float:
        return self.sign * wheel_rad_s * self.rpm_per_wheel_rad_s

    def motor_a(self, wheel_nm: float) -> float:
        """The ESC current (motor direction) that gives this wheel torque."""
        return self.sign * wheel_nm / self.wheel_nm_per_a

    def wheel_nm(self, motor_a: float) -> float:
        return self.sign * motor_a * self.wheel_nm_per_a
