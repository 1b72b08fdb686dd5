"""The driver's fault monitors: over-current and encoder loss, from the current sensor and the counter.

- over-current: |measured current| ≥ OVERCURRENT_FRACTION · current_limit held for
  `overcurrent_time_s` (a stalled wheel with the loop saturated).
- encoder loss: no count change for `encoder_loss_time_s` while *driven hard* and *moving by the
  current sensor's evidence*: |commanded current| ≥ DRIVEN_HARD_FRACTION · limit, and the
  measured current falls short of the command by more than CURRENT_SHORTFALL_FRACTION (the power
  stage runs out of voltage against the back-EMF: the rotor is turning, yet the counter says it
  is not). A stalled rotor draws the full commanded current with a frozen counter, so it trips
  over-current, not encoder loss; this is the electrical-vs-mechanical evidence idea of ODrive's
  spin-out detection, with the only electrical signal the port gives (the current sensor).
"""

from __future__ import annotations

from holocart.firmware.driver.lifecycle import DriverError

__all__ = ["FaultMonitors", "OVERCURRENT_FRACTION", "DRIVEN_HARD_FRACTION", "CURRENT_SHORTFALL_FRACTION"]

#: |measured current| at or above this fraction of the limit counts as "at the limit"
#: (a current sensor and a current loop never sit exactly on the number).
OVERCURRENT_FRACTION = 0.98
#: |commanded current| at or above this fraction of the limit is "driven hard".
DRIVEN_HARD_FRACTION = 0.5
#: measured below (1 - this) × commanded = the supply cannot push the command: back-EMF, rotor turning.
CURRENT_SHORTFALL_FRACTION = 0.25


class FaultMonitors:
    """`check(...)` once per tick; returns the flags to latch (0 most of the time)."""

    __slots__ = ("_oc_time", "_oc_thresh", "_enc_time", "_hard_a", "_shortfall", "_oc_since", "_enc_since")

    def __init__(self, current_limit_a: float, overcurrent_time_s: float, encoder_loss_time_s: float):
        self._oc_time = float(overcurrent_time_s)
        self._oc_thresh = OVERCURRENT_FRACTION * current_limit_a
        self._enc_time = float(encoder_loss_time_s)
        self._hard_a = DRIVEN_HARD_FRACTION * current_limit_a
        self._shortfall = 1.0 - CURRENT_SHORTFALL_FRACTION
        self._oc_since = -1.0           # -1: condition not present
        self._enc_since = -1.0

    def reset(self) -> None:
        self._oc_since = self._enc_since = -1.0

    def check(self, i_meas: float, i_cmd: float, dc: int, now: float) -> int:
        """i_meas: this tick's sensor reading; i_cmd: the last tick's command; dc: the counts
        moved since. Both in the wheel convention."""
        out = 0
        if abs(i_meas) >= self._oc_thresh:
            if self._oc_since < 0.0:
                self._oc_since = now
            elif now - self._oc_since >= self._oc_time - 1e-9:
                out |= DriverError.OVERCURRENT
        else:
            self._oc_since = -1.0
        ic = 0.0 if out else abs(i_cmd)   # (an over-current latch has taken the current off)
        if dc == 0 and ic >= self._hard_a and abs(i_meas) < self._shortfall * ic:
            if self._enc_since < 0.0:
                self._enc_since = now
            elif now - self._enc_since >= self._enc_time - 1e-9:
                out |= DriverError.ENCODER_LOSS
        else:
            self._enc_since = -1.0
        return out
