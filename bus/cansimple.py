"""ODrive CAN Simple: the wire of ODrive's motor drives, read from ODrive's own DBCs (bus/odrive/).

Every frame id is ``node_id << 5 | cmd_id`` (11-bit; node ids 0..62, 63 = 0x3F is the broadcast /
unaddressed node of 0.6's address discovery). ODrive's DBCs enumerate axes 0..7 only; holocart
takes their ``Axis0_*`` messages as one template per command and places them at any node id (the
compiled codecs are shared, only the id moves). Firmware ``"0.6"`` is
``odrive-cansimple-0.6.10.dbc``; ``"0.5"`` is ``odrive-cansimple-0.5.6.dbc`` plus
``holocart-cansimple-0.5-additions.dbc`` (the Estop frame the 0.5 firmware handles but ODrive's
DBC does not list). RxSdo / TxSdo (0.6's endpoint access, multiplexed by endpoint id) are left
out: no profile needs them.
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Iterable
from pathlib import Path

import cantools

from holocart.bus.codec import MessageCodec, Protocol
from holocart.firmware.errors import ProtocolError

__all__ = ["FIRMWARES", "FIRMWARE_VERSION", "BROADCAST_NODE", "MAX_NODE_ID", "DBC_DIR", "frame_id", "split_id",
           "block", "templates", "node_codecs", "axis_protocol", "from_odrive", "dbc_paths", "CYCLIC", "padded"]

DBC_DIR = Path(__file__).with_name("odrive")
#: firmware line -> the DBC files that define its wire (the first is ODrive's own)
FIRMWARES: dict[str, tuple[str, ...]] = {
    "0.5": ("odrive-cansimple-0.5.6.dbc", "holocart-cansimple-0.5-additions.dbc"),
    "0.6": ("odrive-cansimple-0.6.10.dbc",),
}
#: what the emulated axis reports as its firmware (major, minor, revision)
FIRMWARE_VERSION = {"0.5": (0, 5, 6), "0.6": (0, 6, 10)}
BROADCAST_NODE = 0x3F
MAX_NODE_ID = 0x3E
CMD_BITS = 5
CMD_MASK = (1 << CMD_BITS) - 1
_TEMPLATE = "Axis0_"

#: per firmware: command -> the `drivers.odrive` field holding its cyclic period (ms, 0 = off);
#: every other command the axis sends is sent on request only (RTR, or an empty data frame)
CYCLIC: dict[str, dict[str, str]] = {
    "0.6": {"Heartbeat": "heartbeat_ms", "Get_Encoder_Estimates": "encoder_ms", "Get_Iq": "iq_ms",
            "Get_Torques": "torques_ms", "Get_Error": "error_ms", "Get_Temperature": "temperature_ms",
            "Get_Bus_Voltage_Current": "bus_voltage_ms"},
    "0.5": {"Heartbeat": "heartbeat_ms", "Get_Encoder_Estimates": "encoder_ms", "Get_Iq": "iq_ms",
            "Get_Motor_Error": "error_ms", "Get_Encoder_Error": "error_ms", "Get_Controller_Error": "error_ms",
            "Get_Bus_Voltage_Current": "bus_voltage_ms"},
}


def frame_id(node: int, cmd: int) -> int:
    return (node << CMD_BITS) | cmd


def split_id(fid: int) -> tuple[int, int]:
    """(node id, command id) of an 11-bit CAN Simple id."""
    return fid >> CMD_BITS, fid & CMD_MASK


def block(node: int) -> tuple[int, int]:
    """The 32 ids of one node (every frame in it is addressed to that node), inclusive."""
    return node << CMD_BITS, (node << CMD_BITS) | CMD_MASK


def dbc_paths(firmware: str) -> tuple[Path, ...]:
    try:
        return tuple(DBC_DIR / f for f in FIRMWARES[firmware])
    except KeyError:
        raise ProtocolError(f"ODrive firmware {firmware!r}: known are {', '.join(FIRMWARES)}") from None


def from_odrive(codec: MessageCodec) -> bool:
    """The axis sends this frame (a Get_*, the heartbeat, Address' answer)."""
    return any(s.startswith("ODrive") for s in codec.senders)


@functools.lru_cache(maxsize=None)
def templates(firmware: str) -> dict[str, MessageCodec]:
    """Command name (e.g. ``Set_Input_Vel``) -> its codec at node 0, for one firmware line."""
    out: dict[str, MessageCodec] = {}
    for path in dbc_paths(firmware):
        db = cantools.database.load_file(str(path), strict=True)
        if not isinstance(db, cantools.database.can.Database):   # pragma: no cover - the vendored files are DBCs
            raise ProtocolError(f"{path}: not a CAN database")
        for c in Protocol(db, skip_multiplexed=True):
            if not c.name.startswith(_TEMPLATE):
                continue
            cmd = c.name[len(_TEMPLATE):]
            if cmd in out:
                raise ProtocolError(f"{path}: {cmd} is defined twice for firmware {firmware}")
            if c.frame_id >> CMD_BITS:
                raise ProtocolError(f"{path}: {c.name} has id 0x{c.frame_id:03X}, not a node-0 command")
            out[cmd] = c.moved(c.frame_id, cmd)
    return dict(sorted(out.items(), key=lambda kv: kv[1].frame_id))


def padded(codec: MessageCodec, length: int = 8) -> MessageCodec:
    """The same frame sent with `length` bytes, zeros after the DBC's payload (what
    odrive_ros2_control sends for Clear_Errors and Estop; a receiver that decodes with the DBC
    ignores the excess, cantools' default)."""
    if codec.length >= length:
        return codec
    c = copy.copy(codec)
    enc = codec.encode_seq_checked
    pad = bytes(length - codec.length)

    def encode_seq_checked(values):  # type: ignore[no-untyped-def]
        data, saturated = enc(values)
        return data + pad, saturated

    c.encode_seq_checked = encode_seq_checked  # type: ignore[method-assign]
    return c


def _per_node(names: Iterable[str], node: int) -> tuple[str, ...]:
    return tuple(n.replace("Axis0", f"Axis{node}") for n in names)


@functools.lru_cache(maxsize=None)
def node_codecs(firmware: str, node: int) -> dict[str, MessageCodec]:
    """Command name -> the codec of that command for `node` (named ``Axis<node>_<cmd>`` as
    ODrive's DBC names axes 0..7)."""
    if not 0 <= node <= BROADCAST_NODE:
        raise ProtocolError(f"ODrive node id {node}: must be 0..{MAX_NODE_ID} (or {BROADCAST_NODE}, broadcast)")
    return {cmd: c.moved(frame_id(node, c.frame_id), f"Axis{node}_{cmd}", _per_node(c.senders, node),
                         _per_node(c.receivers, node))
            for cmd, c in templates(firmware).items()}


@functools.lru_cache(maxsize=None)
def axis_protocol(firmware: str, nodes: tuple[int, ...], extra: Protocol | None = None) -> Protocol:
    """Every command of the given nodes (plus the codecs of `extra`, e.g. the host frames) as one
    Protocol: what a node speaking CAN Simple decodes and classifies refused frames against."""
    codecs = [c for n in nodes for c in node_codecs(firmware, n).values()]
    if extra is not None:
        codecs += list(extra)
    return Protocol.from_codecs(codecs)
