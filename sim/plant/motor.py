"""DC motor, power stage and gearbox of one wheel, as the plant sees them.

A brushed (or field-oriented, equivalently) DC motor behind a current-controlled power stage:

- the driver commands a current i_cmd (motor frame) through the port;
- the stage delivers i = clamp(i_cmd, ±I_lim), further limited by what the supply can drive
  against the back-EMF: with |V| <= V_s and V = R i + Ke w_m,
  i in [(-V_s - Ke w_m) / R, (V_s - Ke w_m) / R], Ke = Kt in SI units;
- w_m is the motor shaft speed, = gear * wheel speed, in the motor frame (sign flipped when the
  wheel is mounted `inverted`);
- the torque at the wheel is Kt * i * gear * efficiency (wheel frame: sign flipped again for an
  inverted wheel). The efficiency is applied in both power directions (a simplification:
  a real gearbox loses power in both directions, i.e. divides when back-driven).

The electrical time constant L/R (well under a millisecond for such motors, shorter than the
firmware's 1 kHz current command) is ignored: the current follows the command within a step.
Above free speed the supply limit forces a braking current even for i_cmd = 0 (energy flows
back to the supply through the bridge); an unpowered stage (bridge off) carries no current.

Top speed and the torque-speed curve follow from these numbers: stall torque at the wheel is
min(I_lim, V_s / R) * Kt * gear * eff, free wheel speed V_s / (Kt * gear).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["DCMotor"]


@dataclass
class DCMotor:
    """One wheel's motor, power stage and gearbox. Plain floats; `drive` is on the hot path."""

    kt: float            # torque constant, N m / A (= back-EMF constant, V s / rad)
    r_ohm: float         # winding resistance
    v_supply: float      # supply voltage
    i_limit: float       # driver current limit
    gear: float          # wheel turns 1 for `gear` motor turns
    efficiency: float = 1.0
    sign: float = 1.0    # +1, or -1 for an inverted wheel (motor frame = sign * wheel frame)
    powered: bool = True
    i_cmd: float = 0.0   # last commanded current (motor frame)
    current: float = 0.0  # delivered current (motor frame)
    torque: float = 0.0   # torque at the wheel (wheel frame)

    @classmethod
    def from_config(cls, m, inverted: bool) -> "DCMotor":
        """From a firmware.config.MotorConfig (the wheel's effective motor)."""
        return cls(kt=m.torque_constant_nm_per_a, r_ohm=m.resistance_ohm,
                   v_supply=m.supply_voltage_v, i_limit=m.current_limit_a,
                   gear=m.gear_ratio, efficiency=m.gear_efficiency,
                   sign=-1.0 if inverted else 1.0)

    def __post_init__(self) -> None:
        # torque per amp at the wheel, in the wheel frame, and back-EMF per wheel rad/s
        self.k_torque = self.sign * self.kt * self.gear * self.efficiency
        self.k_emf = self.sign * self.kt * self.gear  # V per (wheel rad/s), motor frame

    def current_limits(self, wheel_speed: float) -> tuple[float, float]:
        """(lowest, highest) current the stage can drive at this wheel speed (motor frame)."""
        emf = self.k_emf * wheel_speed
        lo = (-self.v_supply - emf) / self.r_ohm
        hi = (self.v_supply - emf) / self.r_ohm
        if lo < -self.i_limit:
            lo = -self.i_limit
        if hi > self.i_limit:
            hi = self.i_limit
        return lo, hi

    def drive(self, wheel_speed: float) -> float:
        """Deliver the commanded current at this wheel speed; returns the wheel torque (N m)."""
        if not self.powered:
            self.current = 0.0
            self.torque = 0.0
            return 0.0
        i = self.i_cmd
        lim = self.i_limit
        if i > lim:
            i = lim
        elif i < -lim:
            i = -lim
        emf = self.k_emf * wheel_speed
        r = self.r_ohm
        hi = (self.v_supply - emf) / r
        if i > hi:
            i = hi
        else:
            lo = (-self.v_supply - emf) / r
            if i < lo:
                i = lo
        self.current = i
        t = self.k_torque * i
        self.torque = t
        return t

    @property
    def free_speed(self) -> float:
        """No-load wheel speed (rad/s) at the supply voltage."""
        return self.v_supply / (self.kt * self.gear)

    @property
    def stall_torque(self) -> float:
        """Wheel torque magnitude at zero speed (N m)."""
        return min(self.i_limit, self.v_supply / self.r_ohm) * self.kt * self.gear * self.efficiency
