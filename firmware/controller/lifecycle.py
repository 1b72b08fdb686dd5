"""The motion controller's lifecycle as data: states, fault flags, commands and the transition table.

    state     meaning                                         outputs
    INACTIVE  idle, drivers disabled                          every wheel setpoint exactly 0
    ACTIVE    following twist commands                        limited twist through IK (+ feed-forward)
    FAULT     something failed; latched until RESET           every wheel setpoint exactly 0

    state     event        to        drivers told       notes
    INACTIVE  ENABLE       ACTIVE    ENABLE
    ACTIVE    ENABLE       ACTIVE    ENABLE             again
    FAULT     ENABLE       FAULT     -                  refused (counted)
    ACTIVE    DISABLE      INACTIVE  DISABLE
    INACTIVE  DISABLE      INACTIVE  DISABLE            again
    FAULT     DISABLE      FAULT     DISABLE
    FAULT     RESET        INACTIVE  CLEAR_ERRORS, DISABLE  fault flags and counters cleared
    INACTIVE  RESET        INACTIVE  CLEAR_ERRORS
    ACTIVE    RESET        ACTIVE    -                  refused (counted)
    INACTIVE  TWIST        ACTIVE    ENABLE             only with controller.auto_enable
    FAULT     TWIST        FAULT     -                  refused (counted)
    INACTIVE  FAULT        FAULT     -
    ACTIVE    FAULT        FAULT     -
    FAULT     FAULT        FAULT     -
    INACTIVE  ID_CLASH     FAULT     QUICK_STOP         the first clash only
    ACTIVE    ID_CLASH     FAULT     QUICK_STOP         the first clash only
    FAULT     ID_CLASH     FAULT     QUICK_STOP         the first clash only

FAULT comes with its flags: ESTOP (the EStop frame, latched inside the receive handler; it voids
every command received before it in the same poll), FEEDBACK_TIMEOUT, DRIVER_ERROR,
DRIVER_DISABLED (ACTIVE only: driver supervision), BUS_ERROR (setpoints cannot be sent), ID_CLASH
(another node sends one of the controller's own frames: the drivers are told to QUICK_STOP,
since our setpoints can no longer be told from theirs; like the e-stop it latches in the receive
handler and voids what came before it in the poll). Commands and twists of one poll are applied
in arrival order (a twist before a RESET is refused in FAULT; before a DISABLE it auto-enables first).
"""

from __future__ import annotations

from enum import Enum, IntEnum, IntFlag
from typing import NamedTuple

__all__ = ["ControllerState", "ControllerFault", "ControllerEvent", "DriverCommand", "Transition",
           "TRANSITIONS", "REFUSED"]


class ControllerState(IntEnum):
    """Values as holocart.dbc's ControllerState.state."""

    INACTIVE = 0
    ACTIVE = 1
    FAULT = 2


class ControllerFault(IntFlag):
    """Values as holocart.dbc's ControllerState.fault bits."""

    ESTOP = 1
    FEEDBACK_TIMEOUT = 2
    DRIVER_ERROR = 4
    DRIVER_DISABLED = 8
    BUS_ERROR = 16
    ID_CLASH = 32


class ControllerEvent(Enum):
    ENABLE = "ENABLE"
    DISABLE = "DISABLE"
    RESET = "RESET"
    TWIST = "TWIST"
    FAULT = "FAULT"
    ID_CLASH = "ID_CLASH"


class DriverCommand(Enum):
    """What the controller tells every driver; each driver client says it in its protocol."""

    ENABLE = "ENABLE"
    DISABLE = "DISABLE"
    CLEAR_ERRORS = "CLEAR_ERRORS"
    QUICK_STOP = "QUICK_STOP"


class Transition(NamedTuple):
    to: ControllerState
    drivers: tuple[DriverCommand, ...]
    refused: bool = False


_S, _E, _D = ControllerState, ControllerEvent, DriverCommand
#: (state, event) -> what happens; the module docstring's table, as data
TRANSITIONS: dict[tuple[ControllerState, ControllerEvent], Transition] = {
    (_S.INACTIVE, _E.ENABLE): Transition(_S.ACTIVE, (_D.ENABLE,)),
    (_S.ACTIVE, _E.ENABLE): Transition(_S.ACTIVE, (_D.ENABLE,)),
    (_S.FAULT, _E.ENABLE): Transition(_S.FAULT, (), refused=True),
    (_S.ACTIVE, _E.DISABLE): Transition(_S.INACTIVE, (_D.DISABLE,)),
    (_S.INACTIVE, _E.DISABLE): Transition(_S.INACTIVE, (_D.DISABLE,)),
    (_S.FAULT, _E.DISABLE): Transition(_S.FAULT, (_D.DISABLE,)),
    (_S.FAULT, _E.RESET): Transition(_S.INACTIVE, (_D.CLEAR_ERRORS, _D.DISABLE)),
    (_S.INACTIVE, _E.RESET): Transition(_S.INACTIVE, (_D.CLEAR_ERRORS,)),
    (_S.ACTIVE, _E.RESET): Transition(_S.ACTIVE, (), refused=True),
    (_S.INACTIVE, _E.TWIST): Transition(_S.ACTIVE, (_D.ENABLE,)),
    (_S.FAULT, _E.TWIST): Transition(_S.FAULT, (), refused=True),
    (_S.INACTIVE, _E.FAULT): Transition(_S.FAULT, ()),
    (_S.ACTIVE, _E.FAULT): Transition(_S.FAULT, ()),
    (_S.FAULT, _E.FAULT): Transition(_S.FAULT, ()),
    (_S.INACTIVE, _E.ID_CLASH): Transition(_S.FAULT, (_D.QUICK_STOP,)),
    (_S.ACTIVE, _E.ID_CLASH): Transition(_S.FAULT, (_D.QUICK_STOP,)),
    (_S.FAULT, _E.ID_CLASH): Transition(_S.FAULT, (_D.QUICK_STOP,)),
}
#: the commands a controller in each state refuses (for reports)
REFUSED = {s: tuple(e for (st, e), t in TRANSITIONS.items() if st == s and t.refused) for s in ControllerState}
