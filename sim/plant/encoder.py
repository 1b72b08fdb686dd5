"""Quadrature encoder of one wheel, read through a hardware counter of `bits` width.

The count is the floor of the accumulated shaft angle times counts per revolution, in the MOTOR
frame (an inverted wheel counts down when it turns positively), at the motor shaft
(`encoder_at: motor`, cpr x gear ratio counts per wheel turn) or at the wheel. It is evaluated
lazily from the plant's wheel angle when the counter is read, so an encoder costs nothing per
plant step.

Faults (deterministic: every random draw comes from this encoder's own seeded generator):
- 'dead': the counter freezes; when the fault clears it counts on from the frozen value;
- 'noise': each read is off by round(gauss(0, level)) counts (jitter, not accumulated);
- 'missed': each count has probability `level` of being lost (lost counts accumulate).
`noise_counts` (the config's encoder_noise_counts) adds read jitter even without a fault.
"""

from __future__ import annotations

import math
import random

__all__ = ["Encoder", "FAULT_MODES", "DEFAULT_LEVEL"]

FAULT_MODES = (None, "dead", "noise", "missed")
DEFAULT_LEVEL = {"noise": 3.0, "missed": 0.2}
_TWO_PI = 2.0 * math.pi


class Encoder:
    """Counter of one wheel; `read(wheel_angle)` returns the raw, wrapped count."""

    def __init__(self, counts_per_wheel_rev: float, sign: float = 1.0, bits: int = 16,
                 noise_counts: float = 0.0, seed: int = 0):
        if not counts_per_wheel_rev > 0:
            raise ValueError(f"counts_per_wheel_rev must be > 0, got {counts_per_wheel_rev}")
        self.counts_per_wheel_rev = float(counts_per_wheel_rev)
        self.bits = int(bits)
        self.mask = (1 << self.bits) - 1
        self._k = sign * self.counts_per_wheel_rev / _TWO_PI  # counts per wheel rad, motor frame
        self.noise_counts = float(noise_counts)
        self.rng = random.Random(seed)
        self.mode: str | None = None
        self.level = 0.0
        self._offset = 0        # counts lost (missed) or skipped (dead), subtracted from truth
        self._last_true = 0     # true count at the last read (for 'missed')
        self._frozen = 0        # reported count while dead

    @classmethod
    def from_config(cls, m, inverted: bool, bits: int = 16, noise_counts: float = 0.0,
                    seed: int = 0) -> "Encoder":
        """From a firmware.config.MotorConfig: counts at the motor (cpr x gear) or the wheel."""
        cpw = m.encoder_cpr * m.gear_ratio if m.encoder_at == "motor" else m.encoder_cpr
        return cls(cpw, -1.0 if inverted else 1.0, bits, noise_counts, seed)

    def true_count(self, wheel_angle: float) -> int:
        """Unwrapped fault-free count (motor frame) for a wheel angle (rad, wheel frame)."""
        return math.floor(self._k * wheel_angle)

    def set_fault(self, mode: str | None, wheel_angle: float, level: float | None = None) -> None:
        """Start or clear a fault at the current wheel angle (see the module doc)."""
        if mode not in FAULT_MODES:
            raise ValueError(f"encoder fault must be one of {FAULT_MODES}, got {mode!r}")
        true = self.true_count(wheel_angle)
        if self.mode == "dead" and mode != "dead":
            self._offset = true - self._frozen
        elif self.mode == "missed":
            self._account_missed(true)
        if mode == "dead" and self.mode != "dead":
            self._frozen = true - self._offset
        self._last_true = true
        self.mode = mode
        if mode in DEFAULT_LEVEL:
            self.level = float(DEFAULT_LEVEL[mode] if level is None else level)
            if mode == "missed" and not 0.0 <= self.level <= 1.0:
                raise ValueError(f"missed-count probability must be in [0, 1], got {self.level}")
        else:
            self.level = 0.0

    def _account_missed(self, true: int) -> None:
        d = true - self._last_true
        self._last_true = true
        if d == 0 or self.level <= 0.0:
            return
        n = abs(d)
        p = self.level
        rand = self.rng.random
        if n <= 2000:
            lost = sum(1 for _ in range(n) if rand() < p)
        else:  # normal approximation of the binomial for a long gap between reads
            lost = round(n * p + math.sqrt(n * p * (1.0 - p)) * self.rng.gauss(0.0, 1.0))
            lost = min(max(lost, 0), n)
        self._offset += lost if d > 0 else -lost

    def count(self, wheel_angle: float) -> int:
        """Unwrapped reported count (faults applied, no read jitter)."""
        mode = self.mode
        if mode == "dead":
            return self._frozen
        true = math.floor(self._k * wheel_angle)
        if mode == "missed":
            self._account_missed(true)
        return true - self._offset

    def read(self, wheel_angle: float) -> int:
        """What the hardware counter shows: 0 .. 2**bits - 1, wrapping."""
        if self.mode is None and not self.noise_counts > 0.0:  # healthy and noiseless: count() inline
            return (math.floor(self._k * wheel_angle) - self._offset) & self.mask
        c = self.count(wheel_angle)
        if self.mode != "dead":
            sigma = self.noise_counts
            if self.mode == "noise":
                sigma = math.hypot(sigma, self.level)
            if sigma > 0.0:
                c += round(self.rng.gauss(0.0, sigma))
        return c & self.mask
