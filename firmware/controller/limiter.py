"""The twist limiter: from the last twist command to the twist the IK turns into wheel speeds.

A fresh twist (received at or after the activation, at most `command_timeout_s` old) is rotated
from the field frame if it is field-centric, scaled as a whole to `max_linear_speed_m_s` and
`max_angular_speed_rad_s` and to the wheel-speed limit (one scale factor each: the direction of
motion is kept, never clipped per wheel), then limited in acceleration (direction kept). A stale
twist is replaced by zero, reached at the stop deceleration.
"""

from __future__ import annotations

import math

from holocart.firmware.config import ControllerConfig
from holocart.firmware.model.kinematics import Kinematics, limit_acceleration

__all__ = ["TwistLimiter"]


class TwistLimiter:
    """`reset()` on every transition; `update(...)` once per ACTIVE tick; read `cmd`, `target`."""

    def __init__(self, kin: Kinematics, cc: ControllerConfig):
        self.kin = kin
        self.max_wheel_speed = float(cc.max_wheel_speed_rad_s)
        self.max_lin = float(cc.max_linear_speed_m_s)
        self.max_ang = float(cc.max_angular_speed_rad_s)
        self.acc_lin = float(cc.max_linear_accel_m_s2)
        self.acc_ang = float(cc.max_angular_accel_rad_s2)
        self.stop_lin = float(cc.stop_linear_decel_m_s2)
        self.stop_ang = float(cc.stop_angular_decel_rad_s2)
        self.cmd_timeout_s = float(cc.command_timeout_s)
        self.target = (0.0, 0.0, 0.0)           # after the speed and wheel limits
        self.vx = self.vy = self.wz = 0.0       # after the acceleration limit: what the IK gets
        self.saturated = False
        self.cmd_timeout = False
        self.saturation_events = 0
        self.saturated_ticks = 0
        self.command_timeouts = 0

    def reset(self) -> None:
        """Outputs zero (every transition): the next motion starts from rest."""
        self.vx = self.vy = self.wz = 0.0
        self.target = (0.0, 0.0, 0.0)

    def idle(self) -> None:
        """A tick outside ACTIVE: zero, no flags."""
        self.vx = self.vy = self.wz = 0.0
        self.target = (0.0, 0.0, 0.0)
        self.cmd_timeout = False
        self.saturated = False

    def update(self, twist: tuple[float, float, float], field: bool, t_twist: float | None, t_active: float,
               heading: float, now: float, dt: float) -> None:
        fresh = False
        if t_twist is not None and t_twist >= t_active:
            age = now - t_twist
            fresh = -self.cmd_timeout_s <= age <= self.cmd_timeout_s  # far future = other time base
        if fresh:
            vx, vy, wz = twist
            if field:
                c = math.cos(heading)
                s = math.sin(heading)
                vx, vy = c * vx + s * vy, -s * vx + c * vy
            scale = 1.0
            lin = math.hypot(vx, vy)
            if lin > self.max_lin:
                scale = self.max_lin / lin
            if abs(wz) * scale > self.max_ang:
                scale = self.max_ang / abs(wz)
            if scale < 1.0:
                vx *= scale
                vy *= scale
                wz *= scale
            vx, vy, wz, ws = self.kin.saturate(vx, vy, wz, self.max_wheel_speed)
            sat = scale < 1.0 or ws < 1.0
            if sat:
                self.saturated_ticks += 1
                if not self.saturated:
                    self.saturation_events += 1
            self.saturated = sat
            if self.cmd_timeout:
                self.cmd_timeout = False
            self.target = (vx, vy, wz)
            self.vx, self.vy, self.wz = limit_acceleration(
                (self.vx, self.vy, self.wz), self.target, dt, self.acc_lin, self.acc_ang)
        else:
            if not self.cmd_timeout:
                self.cmd_timeout = True
                self.command_timeouts += 1
            self.saturated = False
            self.target = (0.0, 0.0, 0.0)
            self.vx, self.vy, self.wz = limit_acceleration(
                (self.vx, self.vy, self.wz), self.target, dt, self.stop_lin, self.stop_ang)
