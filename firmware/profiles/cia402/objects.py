"""CiA 402 drive objects, the power state machine's words, and the drive's EDS as an object dictionary.

The EDS is the user's drive's own (or holocart's minimal one, configs/eds/): python `canopen`
parses it (`import_od`, with `$NODEID` resolved), holocart checks that it has the objects a
velocity wheel drive needs and reads the per-axis layout from it: a per-axis object that is an
ARRAY holds channel n at sub-index n (ZLAC8015D-style dual drives), a VAR serves one axis.
"""

from __future__ import annotations

import functools
import logging
from enum import IntEnum
from pathlib import Path

import canopen
from canopen import objectdictionary as od

from holocart.firmware.errors import ProtocolError

log = logging.getLogger(__name__)

__all__ = ["State", "SW_MASKS", "CW", "state_of", "statusword_of", "decode_controlword", "load_od", "axis_sub",
           "REQUIRED", "SUPPORTED_MODES", "PV", "CSV", "NMT_PREOP", "NMT_OPERATIONAL", "NMT_STOPPED",
           "NMT_BOOTUP", "EMCY_CODES", "MODE_NAMES", "eds_modes", "check_mode"]

# --- objects --------------------------------------------------------------------------------------
DEVICE_TYPE, ERROR_REGISTER, COB_SYNC, COB_EMCY = 0x1000, 0x1001, 0x1005, 0x1014
CONSUMER_HB, PRODUCER_HB, IDENTITY = 0x1016, 0x1017, 0x1018
RPDO_COM, RPDO_MAP, TPDO_COM, TPDO_MAP = 0x1400, 0x1600, 0x1800, 0x1A00
ABORT_OPTION, ERROR_CODE, CONTROLWORD, STATUSWORD = 0x6007, 0x603F, 0x6040, 0x6041
QUICK_STOP_OPTION, MODE, MODE_DISPLAY = 0x605A, 0x6060, 0x6061
POSITION, VELOCITY, VELOCITY_WINDOW, VELOCITY_THRESHOLD = 0x6064, 0x606C, 0x606D, 0x606F
RATED_TORQUE, TORQUE, ACCEL, DECEL, QS_DECEL = 0x6076, 0x6077, 0x6083, 0x6084, 0x6085
TARGET_VELOCITY, SUPPORTED = 0x60FF, 0x6502
#: per-axis objects (a dual-axis node has them as arrays, channel = sub-index)
AXIS_OBJECTS = (POSITION, VELOCITY, TORQUE, TARGET_VELOCITY)
#: what a velocity wheel drive's EDS must define
REQUIRED = {DEVICE_TYPE: "device type", ERROR_REGISTER: "error register", PRODUCER_HB: "producer heartbeat time",
            IDENTITY: "identity", CONTROLWORD: "controlword", STATUSWORD: "statusword", MODE: "modes of operation",
            MODE_DISPLAY: "modes of operation display", POSITION: "position actual value",
            VELOCITY: "velocity actual value", TARGET_VELOCITY: "target velocity",
            RPDO_COM: "RPDO1 communication parameter", RPDO_MAP: "RPDO1 mapping",
            TPDO_COM: "TPDO1 communication parameter", TPDO_MAP: "TPDO1 mapping"}

#: modes of operation (0x6060)
PV, CSV = 3, 9
#: what holocart's drive implements, as 0x6502 bits (bit mode-1)
SUPPORTED_MODES = (1 << (PV - 1)) | (1 << (CSV - 1))

#: NMT states as the heartbeat carries them
NMT_BOOTUP, NMT_STOPPED, NMT_OPERATIONAL, NMT_PREOP = 0x00, 0x04, 0x05, 0x7F


class State(IntEnum):
    """The CiA 402 power state machine's states."""

    NOT_READY = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


#: state -> (statusword mask, value) (CiA 402; as canopen's State402.SW_MASK)
SW_MASKS = {State.NOT_READY: (0x4F, 0x00), State.SWITCH_ON_DISABLED: (0x4F, 0x40),
            State.READY_TO_SWITCH_ON: (0x6F, 0x21), State.SWITCHED_ON: (0x6F, 0x23),
            State.OPERATION_ENABLED: (0x6F, 0x27), State.QUICK_STOP_ACTIVE: (0x6F, 0x07),
            State.FAULT_REACTION_ACTIVE: (0x4F, 0x0F), State.FAULT: (0x4F, 0x08)}
#: statusword bits other than the state's
VOLTAGE_ENABLED, WARNING, REMOTE, TARGET_REACHED, BIT12 = 0x0010, 0x0080, 0x0200, 0x0400, 0x1000


def state_of(statusword: int) -> State | None:
    for s, (mask, value) in SW_MASKS.items():
        if statusword & mask == value:
            return s
    return None


def statusword_of(state: State) -> int:
    """The statusword bits of a state (voltage enabled where the power stage is on, remote)."""
    word = SW_MASKS[state][1] | REMOTE
    if state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE,
                 State.FAULT_REACTION_ACTIVE):
        word |= VOLTAGE_ENABLED
    return word


class CW(IntEnum):
    """Controlword commands (CiA 402; the values a master writes)."""

    DISABLE_VOLTAGE = 0x00
    QUICK_STOP = 0x02
    SHUTDOWN = 0x06
    SWITCH_ON = 0x07
    ENABLE_OPERATION = 0x0F
    FAULT_RESET = 0x80


def decode_controlword(word: int) -> CW:
    """The command a controlword gives (bit 7, the fault reset, is an edge: handled apart)."""
    if not word & 0x02:
        return CW.DISABLE_VOLTAGE
    if not word & 0x04:
        return CW.QUICK_STOP
    if not word & 0x01:
        return CW.SHUTDOWN
    return CW.ENABLE_OPERATION if word & 0x08 else CW.SWITCH_ON


#: driver error flag name -> (EMCY error code, error register bits) (CiA 301 / 402 code groups:
#: 0x23xx output current, 0x73xx sensor, 0x84xx velocity control, 0x82xx protocol, 0x9000
#: external, 0x81xx communication, 0x61xx software)
EMCY_CODES = {"overcurrent": (0x2310, 0x03), "encoder_loss": (0x7305, 0x01), "command_range": (0x8400, 0x01),
              "watchdog": (0x8250, 0x11), "estop": (0x9000, 0x01), "id_clash": (0x8100, 0x11),
              "loop_overrun": (0x6100, 0x01)}
#: heartbeat consumer timeout (CiA 301: life guard / heartbeat error)
EMCY_HEARTBEAT = (0x8130, 0x11)
#: a received PDO shorter than its mapping
EMCY_PDO_LENGTH = (0x8210, 0x11)


# --- the EDS ----------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=32)
def _load(path: str, mtime: float, node_id: int) -> od.ObjectDictionary:
    parser_log = logging.getLogger("canopen.objectdictionary.eds")
    level = parser_log.level
    parser_log.setLevel(logging.ERROR)        # its complaints would come before holocart's one line
    try:
        return canopen.import_od(path, node_id)
    except Exception as exc:   # a user's file: one line, whatever the parser raised
        raise ProtocolError(f"{path}: not a readable EDS: {type(exc).__name__}: {exc}") from None
    finally:
        parser_log.setLevel(level)


def load_od(path: Path, node_id: int, channels: int = 1) -> od.ObjectDictionary:
    """The drive's object dictionary from its EDS, checked for what a velocity wheel drive needs."""
    try:
        mtime = path.stat().st_mtime
    except OSError as exc:
        raise ProtocolError(f"{path}: cannot read the EDS: {exc.strerror or exc}") from None
    d = _load(str(path), mtime, node_id)
    missing = [f"0x{i:04X} {name}" for i, name in REQUIRED.items() if i not in d]
    if missing:
        raise ProtocolError(f"{path}: the EDS lacks {', '.join(missing)} (a CiA 402 velocity drive needs them)")
    for index in AXIS_OBJECTS:
        if index not in d:
            continue
        for ch in range(1, channels + 1):
            try:
                axis_sub(d, index, ch)
            except ProtocolError as exc:
                raise ProtocolError(f"{path}: {exc}") from None
    return d


#: modes of operation (0x6060) by code, as CiA 402 names them
MODE_NAMES = {1: "profile position", 2: "velocity", 3: "profile velocity", 4: "profile torque", 6: "homing",
              7: "interpolated position", 8: "cyclic synchronous position", 9: "cyclic synchronous velocity",
              10: "cyclic synchronous torque"}


def eds_modes(d: od.ObjectDictionary) -> int | None:
    """The EDS's 0x6502 supported drive modes (bit mode - 1), or None if it does not say."""
    obj = d.get(SUPPORTED)
    if not isinstance(obj, od.ODVariable):
        return None
    v = obj.value if obj.value is not None else obj.default
    return int(v) if isinstance(v, int) else None


def check_mode(d: od.ObjectDictionary, path: Path, mode: int) -> None:
    """The mode of operation the config asks for must be one the drive lists in 0x6502."""
    modes = eds_modes(d)
    if modes is None or modes & (1 << (mode - 1)):
        return
    listed = ", ".join(f"{m} {MODE_NAMES.get(m, '(manufacturer)')}" for m in range(1, 33) if modes & (1 << (m - 1)))
    raise ProtocolError(f"{path}: 0x6502 supported drive modes 0x{modes:08X} lacks mode {mode} ({MODE_NAMES[mode]}), "
                        f"which drivers.cia402.mode asks for; the drive has {listed or 'none'}")


def axis_sub(d: od.ObjectDictionary, index: int, channel: int) -> int:
    """The sub-index of a per-axis object for `channel` (1-based): 0 for a VAR (one axis),
    `channel` for an ARRAY / RECORD."""
    obj = d[index]
    if isinstance(obj, od.ODVariable):
        if channel != 1:
            raise ProtocolError(f"0x{index:04X} is a single variable: the drive has one axis, not channel {channel}")
        return 0
    if channel not in obj:
        raise ProtocolError(f"0x{index:04X} has no sub-index {channel} (channel {channel})")
    return channel
