"""What an ODrive axis counts in, against the wheel's SI quantities holocart works in.

An axis knows only its motor: positions and velocities in turns (of the motor shaft, or of the
wheel with `drivers.odrive.unit: wheel_turns`, an axis whose mapper is scaled by the gear ratio),
torques in N·m at the motor shaft (torque constant × Iq), currents in A, all in the motor's own
direction. holocart's wheel convention (positive = rolling along the wheel's rolling direction)
differs by the wheel's `inverted` flag, which the side that knows the wheel applies: the
emulated axis converts at its port side, the controller's client before it sends.
"""

from __future__ import annotations

import math

from holocart.firmware.config import RobotConfig

__all__ = ["AxisUnits"]


class AxisUnits:
    """Conversions for wheel slot `slot` of `cfg` (multiply to go from the wheel to the axis)."""

    __slots__ = ("sign", "turns_per_rad", "rad_per_turn", "wheel_nm_per_motor_nm", "motor_nm_per_a",
                 "counts_per_turn", "gear_ratio")

    def __init__(self, cfg: RobotConfig, slot: int):
        m = cfg.wheel_motor(slot)
        self.sign = -1.0 if cfg.wheels[slot].inverted else 1.0
        self.gear_ratio = float(m.gear_ratio)
        per_wheel_turn = self.gear_ratio if cfg.drivers.odrive.unit == "motor_turns" else 1.0
        #: axis turns per wheel radian (the direction not included)
        self.turns_per_rad = per_wheel_turn / (2.0 * math.pi)
        self.rad_per_turn = 1.0 / self.turns_per_rad
        #: a torque at the motor shaft, seen at the wheel (through the gearbox and its efficiency)
        self.wheel_nm_per_motor_nm = m.gear_ratio * m.gear_efficiency
        self.motor_nm_per_a = float(m.torque_constant_nm_per_a)
        #: encoder counts per axis turn
        self.counts_per_turn = m.counts_per_wheel_rev / per_wheel_turn

    # wheel (SI, wheel convention) -> axis
    def turns(self, wheel_rad: float) -> float:
        return self.sign * wheel_rad * self.turns_per_rad

    def motor_nm(self, wheel_nm: float) -> float:
        return self.sign * wheel_nm / self.wheel_nm_per_motor_nm

    # axis -> wheel
    def wheel_rad(self, turns: float) -> float:
        return self.sign * turns * self.rad_per_turn

    def wheel_nm(self, motor_nm: float) -> float:
        return self.sign * motor_nm * self.wheel_nm_per_motor_nm

    def wheel_gain(self, motor_nm_per_turn: float) -> float:
        """A gain in motor N·m per axis turn (or per turn/s) as wheel N·m per rad (per rad/s)."""
        return motor_nm_per_turn * self.wheel_nm_per_motor_nm * self.turns_per_rad
