"""The motor/encoder port: the only way a driver touches its motor, as PWM and a timer would."""

from __future__ import annotations

from typing import Protocol


class MotorPort(Protocol):
    """One motor's power stage and encoder, in the motor's own frame (before any inversion).

    The plant in sim/ implements it; a real board would implement it with a PWM bridge, a current
    sensor and a timer in encoder mode. The driver applies the config's `inverted` flag itself.
    """

    counter_bits: int
    """Width of the hardware encoder counter: encoder_count() wraps modulo 2**counter_bits."""

    def set_current(self, amps: float) -> None:
        """Command the motor current (A); the power stage delivers what supply voltage allows."""

    def encoder_count(self) -> int:
        """Raw encoder counter, 0 .. 2**counter_bits - 1, wrapping; counts up when the motor turns positively."""

    def measured_current(self) -> float:
        """Current that actually flows in the winding (A), from the current sensor."""
