"""PDOs as a device runs them, read from its object dictionary (what python `canopen` leaves out).

python `canopen`'s LocalNode keeps received PDOs to itself, sends none on SYNC and never applies a
master's remapping. holocart reads each PDO's communication parameter (0x1400+n / 0x1800+n:
COB-ID, transmission type, inhibit time, event timer) and mapping (0x1600+n / 0x1A00+n) from the
node's current object values (EDS defaults, then whatever SDO wrote), when the node starts
(NMT start), and packs / unpacks them against the object dictionary itself.

`check_write` refuses, as a CiA 301 device does (SDO abort), what would leave the node unable to
start or to hear NMT: a restricted CAN-ID for SYNC, EMCY or a PDO (0x000 is NMT's), a PDO's id
changed while the PDO is on, a PDO switched on without a mapping, a mapping changed while its PDO
is on or without sub-index 0 at 0 first, an entry that is not a mappable object of at least its
length in whole bytes, and more than 64 bits in one PDO.
"""

from __future__ import annotations

from dataclasses import dataclass

from canopen import LocalNode
from canopen.sdo import SdoAbortedError

__all__ = ["Pdo", "read_pdos", "INVALID", "read_u", "restricted", "check_write", "ABORT_UNSUPPORTED_ACCESS",
           "ABORT_NOT_MAPPABLE", "ABORT_MAP_LENGTH", "ABORT_INVALID_VALUE"]

INVALID = 0x80000000          # COB-ID bit 31: the PDO does not exist / is off
_DUMMY_MAX = 0x0007           # mapping indices 1..7: dummy entries (data types), skipped bits
_COB_SYNC, _COB_EMCY = 0x1005, 0x1014
_RPDO_COM, _RPDO_MAP, _TPDO_COM, _TPDO_MAP = 0x1400, 0x1600, 0x1800, 0x1A00

#: SDO abort codes (CiA 301) of check_write
ABORT_UNSUPPORTED_ACCESS = 0x06010000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_MAP_LENGTH = 0x06040042
ABORT_INVALID_VALUE = 0x06090030


def restricted(can_id: int) -> bool:
    """CiA 301's restricted CAN-IDs (NMT, the default SDO and heartbeat ids, reserved ranges): never
    the id of a SYNC, EMCY or PDO."""
    return (can_id <= 0x7F or 0x101 <= can_id <= 0x180 or 0x581 <= can_id <= 0x5FF or 0x601 <= can_id <= 0x67F
            or 0x6E0 <= can_id <= 0x6FF or can_id >= 0x701)


def _u32(data: bytes) -> int:
    return int.from_bytes(bytes(data[:4]).ljust(4, b"\0"), "little")


def check_write(node: LocalNode, index: int, sub: int, data: bytes) -> None:
    """Raise SdoAbortedError if `data` written to index:sub would break the node's communication
    (see the module docstring); other objects pass."""
    if index == _COB_SYNC:      # bit 30 would make this drive the SYNC producer: it only consumes
        v = _u32(data)
        if v & 0x7FFFF800 or restricted(v & 0x7FF):
            raise SdoAbortedError(ABORT_INVALID_VALUE)
    elif index == _COB_EMCY:
        v = _u32(data)
        if v & 0x7FFFF800 or (not v & INVALID and restricted(v & 0x7FF)):
            raise SdoAbortedError(ABORT_INVALID_VALUE)
    elif (_RPDO_COM <= index < _RPDO_MAP or _TPDO_COM <= index < _TPDO_MAP) and sub == 1:
        v = _u32(data)
        now = read_u(node, index, 1, INVALID)
        if v & 0x3FFFF800 or not v & INVALID and (
                restricted(v & 0x7FF)
                or not now & INVALID and now & 0x7FF != v & 0x7FF       # the id changes only while off
                or read_u(node, index + 0x200, 0) == 0):               # on, it needs a mapping
            raise SdoAbortedError(ABORT_INVALID_VALUE)
    elif _RPDO_MAP <= index < _TPDO_COM or _TPDO_MAP <= index < 0x1C00:
        if not read_u(node, index - 0x200, 1, INVALID) & INVALID:
            raise SdoAbortedError(ABORT_UNSUPPORTED_ACCESS)          # the PDO is on: switch it off first
        if sub == 0:
            n = data[0] if data else 0
            if n > 64 or sum(read_u(node, index, s) & 0xFF for s in range(1, n + 1)) > 64:
                raise SdoAbortedError(ABORT_MAP_LENGTH)
        elif read_u(node, index, 0) != 0:
            raise SdoAbortedError(ABORT_UNSUPPORTED_ACCESS)          # entries change with sub-index 0 at 0
        else:
            _check_entry(node, _u32(data))


def _check_entry(node: LocalNode, v: int) -> None:
    """A mapping entry (index << 16 | sub << 8 | bits): whole bytes (holocart maps no single bits)
    of a dummy type or of a mappable object at least that long."""
    index, sub, bits = v >> 16, (v >> 8) & 0xFF, v & 0xFF
    if not bits or bits % 8:
        raise SdoAbortedError(ABORT_NOT_MAPPABLE)
    if index <= _DUMMY_MAX:
        return
    try:
        var = node.object_dictionary.get_variable(index, sub)
    except (KeyError, TypeError):
        var = None
    if var is None or not getattr(var, "pdo_mappable", False) or bits > len(var):
        raise SdoAbortedError(ABORT_NOT_MAPPABLE)


def read_u(node: LocalNode, index: int, sub: int, default: int = 0) -> int:
    """An unsigned value of the node's object dictionary (its current value), or `default`."""
    try:
        return int.from_bytes(node.get_data(index, sub), "little")
    except (SdoAbortedError, KeyError):
        return default


@dataclass
class Pdo:
    """One PDO as configured: where it goes and what it carries."""

    number: int                                   # 1..
    cob_id: int                                   # 11-bit
    valid: bool
    trans_type: int
    inhibit_s: float
    event_timer_s: float
    entries: tuple[tuple[int, int, int], ...]     # (index, sub-index, bytes); index <= 7: dummy
    length: int                                   # bytes

    @property
    def synchronous(self) -> bool:
        return self.trans_type <= 240

    def objects(self) -> tuple[tuple[int, int], ...]:
        return tuple((i, s) for i, s, _n in self.entries if i > _DUMMY_MAX)

    def pack(self, node: LocalNode) -> bytes:
        out = bytearray()
        for index, sub, n in self.entries:
            out += bytes(n) if index <= _DUMMY_MAX else node.get_data(index, sub)[:n].ljust(n, b"\0")
        return bytes(out)

    def unpack(self, data: bytes) -> list[tuple[int, int, bytes]]:
        out = []
        pos = 0
        for index, sub, n in self.entries:
            if index > _DUMMY_MAX:
                out.append((index, sub, bytes(data[pos:pos + n])))
            pos += n
        return out


def read_pdos(node: LocalNode, com_base: int, map_base: int) -> list[Pdo]:
    """Every PDO the object dictionary defines at com_base + n / map_base + n (n = 0..511)."""
    d = node.object_dictionary
    out = []
    for k in range(512):
        com, mp = com_base + k, map_base + k
        if com not in d or mp not in d:
            break
        cob = read_u(node, com, 1, INVALID)
        count = read_u(node, mp, 0)
        entries = []
        length = 0
        for s in range(1, min(count, 64) + 1):
            raw = read_u(node, mp, s)
            index, sub, bits = raw >> 16, (raw >> 8) & 0xFF, raw & 0xFF
            if bits % 8 or not bits:
                raise ValueError(f"0x{mp:04X}:{s}: a mapping of {bits} bits (holocart maps whole bytes)")
            entries.append((index, sub, bits // 8))
            length += bits // 8
        valid = not cob & INVALID and length <= 8
        out.append(Pdo(number=k + 1, cob_id=cob & 0x7FF, valid=valid, trans_type=read_u(node, com, 2, 255),
                       inhibit_s=read_u(node, com, 3) * 1e-4, event_timer_s=read_u(node, com, 5) * 1e-3,
                       entries=tuple(entries), length=length))
    return out
