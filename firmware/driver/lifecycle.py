"""The motor driver's lifecycle as data: its states, its error flags and its transition table.

Every wire profile maps these onto its own frames (holocart.dbc's VAL_ tables, ODrive's axis
states, CiA 402's statusword); the driver's behaviour is written against them only.

    state     event              to        effect
    DISABLED  ENABLE             ENABLED   close the loop (bumpless: integrator 0)
    ENABLED   ENABLE             ENABLED   a controlled stop in progress is cancelled
    FAULT     ENABLE             FAULT     refused (counted)
    ENABLED   DISABLE            DISABLED  current 0 at once
    DISABLED  DISABLE            DISABLED  -
    FAULT     DISABLE            FAULT     -
    FAULT     CLEAR_ERRORS       DISABLED  every error flag cleared, current 0
    DISABLED  CLEAR_ERRORS       DISABLED  every error flag cleared
    ENABLED   CLEAR_ERRORS       ENABLED   every error flag cleared
    ENABLED   QUICK_STOP         ENABLED   brake along the stop ramp, ignoring setpoints
    DISABLED  QUICK_STOP         DISABLED  -
    FAULT     QUICK_STOP         FAULT     -
    ENABLED   WATCHDOG_EXPIRED   ENABLED   watchdog flag; brake along the stop ramp (stop_mode ramp)
    ENABLED   STOPPED            DISABLED  the stop ramp is done: current 0
    FAULT     STOPPED            FAULT     a fault's stop ramp is done: current 0
    DISABLED  FAULT              FAULT     flag latched; current stays 0
    ENABLED   FAULT              FAULT     flag latched; brake (ramp class) or current 0 (coast)
    FAULT     FAULT              FAULT     flag latched; a ramp in progress goes on unless coast

A watchdog expiry in coast mode disables at once (WATCHDOG_EXPIRED with stop_mode.watchdog
coast goes to DISABLED); `drivers.auto_enable` turns a valid setpoint in DISABLED into ENABLE.
"""

from __future__ import annotations

from enum import Enum, IntEnum, IntFlag

__all__ = ["DriverState", "DriverError", "DriverEvent", "TRANSITIONS", "LATCHED", "HARDWARE", "next_state"]


class DriverState(IntEnum):
    """What the driver does with its motor (values as holocart.dbc's DriverFeedback.state)."""

    DISABLED = 0
    ENABLED = 1
    FAULT = 2


class DriverError(IntFlag):
    """Error flags (values as holocart.dbc's DriverFeedback.error bits)."""

    OVERCURRENT = 1
    ENCODER_LOSS = 2
    COMMAND_RANGE = 4
    WATCHDOG = 8
    ESTOP = 16
    ID_CLASH = 32
    LOOP_OVERRUN = 64


#: flags that latch FAULT (all but the watchdog, which disables)
LATCHED = DriverError(sum(DriverError) & ~DriverError.WATCHDOG)
#: a failed motor path: it always coasts
HARDWARE = DriverError.OVERCURRENT | DriverError.ENCODER_LOSS


class DriverEvent(Enum):
    ENABLE = "ENABLE"
    DISABLE = "DISABLE"
    CLEAR_ERRORS = "CLEAR_ERRORS"
    QUICK_STOP = "QUICK_STOP"
    WATCHDOG_EXPIRED = "WATCHDOG_EXPIRED"
    STOPPED = "STOPPED"
    FAULT = "FAULT"


_S, _E = DriverState, DriverEvent
#: (state, event) -> next state; the module docstring's table, as data
TRANSITIONS: dict[tuple[DriverState, DriverEvent], DriverState] = {
    (_S.DISABLED, _E.ENABLE): _S.ENABLED,
    (_S.ENABLED, _E.ENABLE): _S.ENABLED,
    (_S.FAULT, _E.ENABLE): _S.FAULT,
    (_S.ENABLED, _E.DISABLE): _S.DISABLED,
    (_S.DISABLED, _E.DISABLE): _S.DISABLED,
    (_S.FAULT, _E.DISABLE): _S.FAULT,
    (_S.FAULT, _E.CLEAR_ERRORS): _S.DISABLED,
    (_S.DISABLED, _E.CLEAR_ERRORS): _S.DISABLED,
    (_S.ENABLED, _E.CLEAR_ERRORS): _S.ENABLED,
    (_S.ENABLED, _E.QUICK_STOP): _S.ENABLED,
    (_S.DISABLED, _E.QUICK_STOP): _S.DISABLED,
    (_S.FAULT, _E.QUICK_STOP): _S.FAULT,
    (_S.ENABLED, _E.WATCHDOG_EXPIRED): _S.ENABLED,
    (_S.ENABLED, _E.STOPPED): _S.DISABLED,
    (_S.FAULT, _E.STOPPED): _S.FAULT,
    (_S.DISABLED, _E.FAULT): _S.FAULT,
    (_S.ENABLED, _E.FAULT): _S.FAULT,
    (_S.FAULT, _E.FAULT): _S.FAULT,
}


def next_state(state: DriverState, event: DriverEvent) -> DriverState:
    """The state after `event` in `state`; KeyError for a pair the table does not allow."""
    return TRANSITIONS[(state, event)]
