"""Rigid-body feed-forward of a holonomic cart: wheel torques <-> chassis wrench (thesis ch. 3).

F = J^T T (wheel i pushes along l_i with T_i / (r_i cos delta_i)); the feed-forward is the
least-norm T = (J^T)+ B a plus rolling resistance and wheel inertia. For N = 3 this is the
thesis's A^-1 form (eq. 3.10-3.17). Plain floats per call; numpy only at construction.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .kinematics import Kinematics

__all__ = ["Dynamics", "inertial_accel", "default_yaw_inertia"]

STANDARD_GRAVITY = 9.80665


def default_yaw_inertia(mass: float, wheel_positions) -> float:
    """Yaw inertia of a uniform disc, 1/2 M R^2 with R the largest |p_i| (thesis eq. 3.3).

    wheel_positions: (x, y) pairs in metres, or objects with x_m / y_m (WheelGeometry).
    """
    r2 = 0.0
    for p in wheel_positions:
        x, y = (p.x_m, p.y_m) if hasattr(p, "x_m") else (p[0], p[1])
        r2 = max(r2, x * x + y * y)
    return 0.5 * mass * r2


def inertial_accel(vx: float, vy: float, wz: float, dvx: float, dvy: float,
                   dwz: float) -> tuple[float, float, float]:
    """Inertial acceleration expressed in the body frame for a planned body twist derivative.

    d/dt of the world velocity, rotated into the body: (dvx - wz vy, dvy + wz vx, dwz).
    This, not (dvx, dvy, dwz), is what `Dynamics.feedforward` wants as (ax, ay, alpha).
    """
    return dvx - wz * vy, dvy + wz * vx, dwz


class Dynamics:
    """Feed-forward wheel torques for a planned acceleration, and the wrench of given torques."""

    def __init__(self, kin: Kinematics, mass_kg: float, yaw_inertia_kgm2: float | None,
                 rolling_resistance_m: float, wheel_inertia_kgm2, g: float = STANDARD_GRAVITY,
                 rolling_deadband_rad_s: float = 0.0):
        """yaw_inertia_kgm2=None uses default_yaw_inertia. wheel_inertia_kgm2: scalar or
        per-wheel, the inertia seen at the wheel (incl. reflected rotor). Rolling resistance
        torque is (M g / N) eta sign(phi_dot); with rolling_deadband_rad_s = eps > 0 the sign
        is the ramp clamp(phi_dot / eps, -1, 1) instead of the hard sign (0 at phi_dot == 0).
        """
        n = kin.n
        if yaw_inertia_kgm2 is None:
            yaw_inertia_kgm2 = default_yaw_inertia(mass_kg, kin.wheels)
        if not mass_kg > 0.0:
            raise ValueError(f"mass_kg must be > 0, got {mass_kg}")
        if not yaw_inertia_kgm2 > 0.0:
            raise ValueError(f"yaw_inertia_kgm2 must be > 0, got {yaw_inertia_kgm2}")
        if not rolling_resistance_m >= 0.0:
            raise ValueError(f"rolling_resistance_m must be >= 0, got {rolling_resistance_m}")
        if not rolling_deadband_rad_s >= 0.0:
            raise ValueError(f"rolling_deadband_rad_s must be >= 0, got {rolling_deadband_rad_s}")
        if np.ndim(wheel_inertia_kgm2) == 0:
            jw = (float(wheel_inertia_kgm2),) * n
        else:
            jw = tuple(float(v) for v in wheel_inertia_kgm2)
            if len(jw) != n:
                raise ValueError(f"wheel_inertia_kgm2 has {len(jw)} entries for {n} wheels")
        if any(not v >= 0.0 for v in jw):
            raise ValueError(f"wheel_inertia_kgm2 must be >= 0, got {jw}")

        self.kin = kin
        self.mass_kg = float(mass_kg)
        self.yaw_inertia_kgm2 = float(yaw_inertia_kgm2)
        self.rolling_resistance_m = float(rolling_resistance_m)
        self.g = float(g)
        self.wheel_inertia_kgm2 = jw
        self.rolling_deadband_rad_s = float(rolling_deadband_rad_s)
        self.B = np.diag([self.mass_kg, self.mass_kg, self.yaw_inertia_kgm2])
        # (J^T)+ B: least-norm torques for a wrench B a; (J^T)^-1 B when N = 3.
        self.torque_matrix = np.linalg.pinv(kin.jacobian.T) @ self.B
        self.torque_matrix.setflags(write=False)
        self._tm_rows = tuple(tuple(float(v) for v in row) for row in self.torque_matrix)
        self._roll = self.mass_kg * self.g / n * self.rolling_resistance_m
        self._rows = kin.rows

    def rolling_torque(self, wheel_speed: float) -> float:
        """Torque that overcomes rolling resistance at this wheel speed, (M g / N) eta sign."""
        eps = self.rolling_deadband_rad_s
        if eps > 0.0:
            s = wheel_speed / eps
            s = 1.0 if s > 1.0 else (-1.0 if s < -1.0 else s)
        else:
            s = 1.0 if wheel_speed > 0.0 else (-1.0 if wheel_speed < 0.0 else 0.0)
        return self._roll * s

    def feedforward(self, ax: float, ay: float, alpha: float, wheel_speeds: Sequence[float],
                    wheel_accels: Sequence[float] | None = None, out: list | None = None, *,
                    kin_accel: Sequence[float] | None = None) -> list[float]:
        """Wheel torques (N m) T = (J^T)+ B a + T_roll + J_w phi_ddot.

        (ax, ay, alpha): inertial acceleration in body axes (see inertial_accel).
        phi_ddot: wheel_accels if given (rad/s^2); else J kin_accel with kin_accel =
        (dvx, dvy, dwz) the body twist derivative; else J (ax, ay, alpha).
        """
        n = self.kin.n
        if out is None:
            out = [0.0] * n
        roll = self._roll
        eps = self.rolling_deadband_rad_s
        jw = self.wheel_inertia_kgm2
        if wheel_accels is None:
            kx, ky, kz = (ax, ay, alpha) if kin_accel is None else kin_accel
        i = 0
        for (p, q, r), (a, b, c), w in zip(self._tm_rows, self._rows, wheel_speeds):
            t = p * ax + q * ay + r * alpha
            if roll != 0.0:
                if eps > 0.0:
                    s = w / eps
                    t += roll * (1.0 if s > 1.0 else (-1.0 if s < -1.0 else s))
                elif w > 0.0:
                    t += roll
                elif w < 0.0:
                    t -= roll
            j = jw[i]
            if j != 0.0:
                acc = wheel_accels[i] if wheel_accels is not None else a * kx + b * ky + c * kz
                t += j * acc
            out[i] = t
            i += 1
        return out

    def wrench(self, torques: Sequence[float]) -> tuple[float, float, float]:
        """Chassis wrench (Fx N, Fy N, Mz N m) in the body frame from wheel torques: J^T T."""
        fx = fy = mz = 0.0
        for (a, b, c), t in zip(self._rows, torques):
            fx += a * t
            fy += b * t
            mz += c * t
        return fx, fy, mz
