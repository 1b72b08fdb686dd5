"""PDOs as a device runs them, read from its object dictionary (what python `canopen` leaves out).

python `canopen`'s LocalNode keeps received PDOs to itself, sends none on SYNC and never applies a
master's remapping. holocart reads each PDO's communication parameter (0x1400+n / 0x1800+n:
COB-ID, transmission type, inhibit time, event timer) and mapping (0x1600+n / 0x1A00+n) from the
node's current object values (EDS defaults, then whatever SDO wrote), when the node starts
(NMT start), and packs / unpacks them against the object dictionary itself.
"""

from __future__ import annotations

from dataclasses import dataclass

from canopen import LocalNode
from canopen.sdo import SdoAbortedError

__all__ = ["Pdo", "read_pdos", "INVALID", "read_u"]

INVALID = 0x80000000          # COB-ID bit 31: the PDO does not exist / is off
_DUMMY_MAX = 0x0007           # mapping indices 1..7: dummy entries (data types), skipped bits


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
