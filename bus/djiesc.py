"""DJI RoboMaster C620 / C610 ESCs: their wire, read from holocart's DBCs of it (bus/dji/).

Classic CAN, 11-bit ids, DLC 8, big-endian. ``Command_0`` (0x200) carries the currents of ESC ids
1-4 (bytes 0-1 = id 1 ... 6-7 = id 4), ``Command_1`` (0x1FF) those of ids 5-8; ESC id n sends
``Feedback_n`` at 0x200 + n: rotor angle (13 bits, one rotor turn), rotor speed (rpm), torque
current, temperature. The two ESC types differ only in the current's scale (``dji-c620.dbc``:
16384 = 20 A; ``dji-c610.dbc``: 10000 = 10 A); the DBC's range saturates a current beyond it.
"""

from __future__ import annotations

import functools
from pathlib import Path

import cantools

from holocart.bus.codec import MessageCodec, Protocol
from holocart.firmware.errors import ProtocolError

__all__ = ["ESC_TYPES", "DBC_DIR", "ESC_IDS", "ANGLE_COUNTS", "dbc_path", "esc_protocol", "command_codec",
           "command_slot", "feedback_codec", "robot_protocol"]

DBC_DIR = Path(__file__).with_name("dji")
#: ESC type -> its DBC file
ESC_TYPES = {"c620": "dji-c620.dbc", "c610": "dji-c610.dbc"}
ESC_IDS = range(1, 9)
#: counts of the rotor angle per rotor turn (13 bits)
ANGLE_COUNTS = 8192


def dbc_path(esc: str) -> Path:
    try:
        return DBC_DIR / ESC_TYPES[esc]
    except KeyError:
        raise ProtocolError(f"DJI ESC type {esc!r}: known are {', '.join(ESC_TYPES)}") from None


@functools.lru_cache(maxsize=None)
def esc_protocol(esc: str) -> Protocol:
    """Every frame of one ESC type (both command frames, the eight feedback frames)."""
    path = dbc_path(esc)
    db = cantools.database.load_file(str(path), strict=True)
    if not isinstance(db, cantools.database.can.Database):   # pragma: no cover - the shipped files are DBCs
        raise ProtocolError(f"{path}: not a CAN database")
    return Protocol(db)


def _check_id(esc_id: int) -> None:
    if esc_id not in ESC_IDS:
        raise ProtocolError(f"DJI ESC id {esc_id}: must be 1..8")


def command_codec(esc: str, esc_id: int) -> MessageCodec:
    """The command frame carrying ESC `esc_id`'s current (0x200 for 1-4, 0x1FF for 5-8)."""
    _check_id(esc_id)
    return esc_protocol(esc)[f"Command_{(esc_id - 1) // 4}"]


def command_slot(esc: str, esc_id: int) -> int:
    """The index of ESC `esc_id`'s current among its command frame's signals."""
    return command_codec(esc, esc_id).signal_names.index(f"current_{esc_id}")


def feedback_codec(esc: str, esc_id: int) -> MessageCodec:
    _check_id(esc_id)
    return esc_protocol(esc)[f"Feedback_{esc_id}"]


@functools.lru_cache(maxsize=None)
def robot_protocol(esc: str, extra: Protocol | None = None) -> Protocol:
    """The ESC frames plus the codecs of `extra` (e.g. the host frames) as one Protocol: what a
    node on a DJI bus decodes and classifies refused frames against."""
    codecs = list(esc_protocol(esc))
    if extra is not None:
        codecs += list(extra)
    return Protocol.from_codecs(codecs)
