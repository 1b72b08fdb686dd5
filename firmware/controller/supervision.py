"""Driver supervision: is every driver alive, error-free and doing what the controller asked?

In ACTIVE, a driver silent for longer than `feedback_timeout_s` is FEEDBACK_TIMEOUT; a driver that
reports errors or FAULT is DRIVER_ERROR, and one that reports DISABLED is DRIVER_DISABLED, once
it has been seen ENABLED since the activation or `feedback_timeout_s` after it (until then its
report may predate the controller's CLEAR_ERRORS / ENABLE: reset and enable sent together). In
every state it reports `drivers_ok` (bit k: slot k's feedback is fresh and error-free).

A protocol whose state and errors come in a slower status frame of their own (ODrive's
heartbeat, 100 ms) calls `track_status(timeout_s)`: a status older than that is a
FEEDBACK_TIMEOUT too, only status frames received since the activation are judged, and the
window after an activation stretches to the longer of the two timeouts (a status frame must have
had time to arrive).
"""

from __future__ import annotations

from holocart.firmware.controller.feedback import DriverFeedback
from holocart.firmware.controller.lifecycle import ControllerFault
from holocart.firmware.driver.lifecycle import DriverState

__all__ = ["Supervision"]

_FB = int(ControllerFault.FEEDBACK_TIMEOUT)
_DRV = int(ControllerFault.DRIVER_ERROR)
_DIS = int(ControllerFault.DRIVER_DISABLED)
_ENABLED, _DISABLED, _FAULT = DriverState.ENABLED, DriverState.DISABLED, DriverState.FAULT


class Supervision:
    """`activated()` at each activation; `check(now, active)` once per tick -> fault flags."""

    __slots__ = ("fb", "timeout_s", "status_timeout_s", "settle_s", "t_active", "drivers_ok", "_seen_enabled")

    def __init__(self, fb: DriverFeedback, timeout_s: float):
        self.fb = fb
        self.timeout_s = float(timeout_s)
        self.status_timeout_s: float | None = None
        self.settle_s = self.timeout_s
        self.t_active = 0.0
        self.drivers_ok = 0
        self._seen_enabled = [False] * fb.n

    def track_status(self, timeout_s: float, arm_s: float = 0.0) -> None:
        """State and errors come in their own status frame (fb.status_time), at most this old;
        a driver may take `arm_s` after an activation to report itself enabled."""
        self.status_timeout_s = float(timeout_s)
        self.settle_s = max(self.timeout_s, self.status_timeout_s, float(arm_s))

    def activated(self, t_active: float) -> None:
        self.t_active = t_active
        for i in range(self.fb.n):
            self._seen_enabled[i] = False

    def check(self, now: float, active: bool) -> int:
        to = self.timeout_s
        sto = self.status_timeout_s
        settle = self.settle_s
        t_act = self.t_active
        ok_mask = 0
        fault = 0
        fb = self.fb
        fb_time, fb_error, fb_state, fb_status = fb.time, fb.error, fb.state, fb.status_time
        seen = self._seen_enabled
        for i in range(fb.n):
            t = fb_time[i]
            fresh = t is not None and now - t <= to
            ts = t   # when the state and errors were reported
            if sto is not None:
                ts = fb_status[i]
                if ts is None or now - ts > sto:
                    fresh = False
            st = fb_state[i]
            err = fb_error[i] != 0 or st == _FAULT
            if fresh and not err:
                ok_mask |= 1 << i
            if not active:
                continue
            since = t_act if t is None or t < t_act else t
            if now - since > to:
                fault |= _FB
            if sto is not None:
                since_s = t_act if ts is None or ts < t_act else ts
                if now - since_s > sto:
                    fault |= _FB
            if ts is None or ts < t_act:
                if now - t_act > settle:
                    fault |= _DIS
                continue
            if st == _ENABLED:
                seen[i] = True
            settled = seen[i] or now - t_act > settle
            if err and settled:
                fault |= _DRV
            if st == _DISABLED and settled:
                fault |= _DIS
        self.drivers_ok = ok_mask
        return fault
