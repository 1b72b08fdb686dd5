"""Exact length on the wire of classic CAN frames, from their real bit stream.

A classic (CAN 2.0) data frame is, in transmission order::

    SOF(0) | ID[10..0] | RTR | IDE(0) | r0(0) | DLC[3..0] | data (MSB first) | CRC[14..0]
         | CRC delimiter(1) | ACK slot | ACK delimiter(1) | EOF(1 x 7) | intermission(1 x 3)

and for a 29-bit id ``SOF | ID[28..18] | SRR(1) | IDE(1) | ID[17..0] | RTR | r1(0) | r0(0) | DLC
...``. A remote frame has RTR = 1 and no data field (its DLC is still sent). The CRC is CRC-15
(polynomial 0x4599, initial value 0, no reflection) over SOF .. the end of the data field. Bit
stuffing covers SOF .. the last CRC bit: after five equal bits the transmitter inserts one of
the opposite level, and that stuff bit starts the next run (so it counts towards the next five).
Everything from the CRC delimiter on has a fixed form and is never stuffed.

Unstuffed lengths are ``47 + 8n`` bits (standard id) and ``67 + 8n`` (extended); the worst case
stuffing adds at most ``floor((34 + 8n - 1) / 4)`` / ``floor((54 + 8n - 1) / 4)`` bits, hence the
well-known 111 / 135 bits for an 8-byte standard frame (160 with a 29-bit id).

Speed: the lockstep bus calls :func:`frame_bits` for every frame, so it is table driven. The
header (SOF .. DLC) is processed once per (id, flags, DLC) and cached as a (CRC, stuffing state,
stuff bits) triple; data bytes then go through a byte-wise CRC table and a byte-wise stuffing
table (state = last level and run length), and the CRC through the same tables. Results for a
given (id, data) are cached too (bounded), because periodic frames repeat.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

CRC15_POLY = 0x4599
_CRC_MASK = 0x7FFF

#: bits after the CRC: delimiter, ACK slot, ACK delimiter, EOF (7), intermission (3)
TRAILER_BITS = 1 + 2 + 7 + 3
#: stuffable bits (SOF .. last CRC bit) of a frame without data: standard / extended id
HEADER_CRC_BITS = {False: 1 + 11 + 1 + 1 + 1 + 4 + 15, True: 1 + 11 + 1 + 1 + 18 + 1 + 2 + 4 + 15}


# --- CRC-15 --------------------------------------------------------------------------------------

def crc15_bits(bits: Iterable[int], crc: int = 0) -> int:
    """CRC-15/CAN of a bit sequence (reference, one bit at a time)."""
    for b in bits:
        nxt = b ^ (crc >> 14)
        crc = (crc << 1) & _CRC_MASK
        if nxt & 1:
            crc ^= CRC15_POLY
    return crc


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        table.append(crc15_bits(((byte >> (7 - k)) & 1 for k in range(8)), 0))
    return table


_CRC_TABLE = _crc_table()


def crc15(data: bytes, crc: int = 0) -> int:
    """CRC-15/CAN of whole bytes, MSB first (check value of b'123456789' is 0x059E)."""
    t = _CRC_TABLE
    for byte in data:
        crc = ((crc << 8) & _CRC_MASK) ^ t[((crc >> 7) ^ byte) & 0xFF]
    return crc


# --- bit stuffing --------------------------------------------------------------------------------
# Stuffing state: s = level * 5 + (run - 1), level in {0, 1}, run in 1..5 of that level.
# _STUFF[k][s << 8 | v] = stuff_bits << 4 | new_state, for the k-bit chunk v (MSB first).

def _stuff_step(state: int, bits: Iterable[int]) -> tuple[int, int]:
    level, run = divmod(state, 5)
    run += 1
    count = 0
    for b in bits:
        if b == level:
            run += 1
        else:
            level, run = b, 1
        if run >= 5:  # (run 5 is never a resting state; >= keeps the unreachable table rows sane)
            count += 1
            level, run = 1 - level, 1  # the stuff bit, of the opposite level, starts a new run
    return count, level * 5 + run - 1


def _stuff_tables() -> list[list[int]]:
    tables: list[list[int]] = [[]]
    for k in range(1, 9):
        t = [0] * (10 << 8)
        for s in range(10):
            for v in range(1 << k):
                cnt, ns = _stuff_step(s, ((v >> (k - 1 - j)) & 1 for j in range(k)))
                t[s << 8 | v] = cnt << 4 | ns
        tables.append(t)
    return tables


_STUFF = _stuff_tables()
_STUFF8 = _STUFF[8]


def _stuff16_table() -> bytes:
    """_STUFF16[s << 16 | w]: the 8-bit table composed with itself, for 16-bit chunks (built
    with numpy: 655 360 entries, a fifth of a second in plain Python at every import)."""
    t8 = np.array(_STUFF8, dtype=np.uint8).reshape(10, 256)   # [state, byte] -> count << 4 | state
    # the high byte from state s, then the low byte from the state it leaves: counts add up
    out = (t8 & 0xF0)[:, :, None] + t8[t8 & 15, :]
    return out.astype(np.uint8).tobytes()


def _crc16_table() -> list[int]:
    """_CRC16[w]: CRC-15 of the 16 bits w from 0, the byte table applied twice (numpy)."""
    t = np.array(_CRC_TABLE, dtype=np.int64)
    w = np.arange(1 << 16, dtype=np.int64)
    c = t[w >> 8]                                         # the high byte, from crc 0
    c = ((c << 8) & _CRC_MASK) ^ t[((c >> 7) ^ (w & 0xFF)) & 0xFF]
    return c.tolist()


_STUFF16 = _stuff16_table()
_CRC16 = _crc16_table()  # processing 16 bits from 0
_IDLE = 1 * 5 + 0  # "one recessive bit seen": SOF (dominant) then starts a fresh run


def _header_bits(arbitration_id: int, is_extended_id: bool, is_remote_frame: bool, dlc: int) -> tuple[int, int]:
    """(value, length) of SOF .. DLC as an integer, MSB = SOF."""
    rtr = 1 if is_remote_frame else 0
    if is_extended_id:
        base, ext = arbitration_id >> 18, arbitration_id & 0x3FFFF
        # SOF, ID[28..18], SRR=1, IDE=1, ID[17..0], RTR, r1=0, r0=0, DLC
        v = (base << 1 | 1) << 1 | 1
        v = (v << 18 | ext) << 1 | rtr
        v = (v << 2) << 4 | dlc
        return v, 1 + 11 + 2 + 18 + 1 + 2 + 4
    # SOF, ID[10..0], RTR, IDE=0, r0=0, DLC
    v = ((arbitration_id << 1 | rtr) << 2) << 4 | dlc
    return v, 1 + 11 + 1 + 2 + 4


def _chunks(value: int, length: int) -> list[tuple[int, int]]:
    """Split a length-bit integer (MSB first) into (k, chunk) pieces: a short lead, then bytes."""
    out = []
    lead = length % 8
    if lead:
        out.append((lead, value >> (length - lead)))
    for pos in range(length - lead - 8, -8, -8):
        out.append((8, (value >> pos) & 0xFF))
    return out


def _run_chunks(chunks, crc: int, state: int, stuff: int) -> tuple[int, int, int]:
    for k, v in chunks:
        if k == 8:
            crc = ((crc << 8) & _CRC_MASK) ^ _CRC_TABLE[((crc >> 7) ^ v) & 0xFF]
        else:
            crc = crc15_bits(((v >> (k - 1 - j)) & 1 for j in range(k)), crc)
        e = _STUFF[k][state << 8 | v]
        stuff += e >> 4
        state = e & 15
    return crc, state, stuff


#: (id, extended, remote, dlc) -> (crc, stuff state, stuff bits, fixed bits, {data: bits})
_headers: dict[tuple, tuple[int, int, int, int, dict]] = {}
_DATA_CACHE_MAX = 4096  # per header; cleared when full (periodic frames repeat, noisy ones don't)


def _header(arbitration_id: int, is_extended_id: bool, is_remote_frame: bool, dlc: int):
    """The cached state after SOF .. DLC of a frame header (validates the id and DLC)."""
    key = (arbitration_id, is_extended_id, is_remote_frame, dlc)
    h = _headers.get(key)
    if h is None:
        limit = 0x1FFFFFFF if is_extended_id else 0x7FF
        if not 0 <= arbitration_id <= limit:
            raise ValueError(f"arbitration id 0x{arbitration_id:X} does not fit in "
                             f"{29 if is_extended_id else 11} bits")
        if not 0 <= dlc <= 15:
            raise ValueError(f"DLC {dlc} is not 0..15")
        value, length = _header_bits(arbitration_id, is_extended_id, is_remote_frame, dlc)
        crc, state, stuff = _run_chunks(_chunks(value, length), 0, _IDLE, 0)
        fixed = length + 15 + TRAILER_BITS  # header + CRC + trailer; data bits added per frame
        h = _headers[key] = (crc, state, stuff, fixed, {})
    return h


def frame_bits(arbitration_id: int, data: bytes | bytearray = b"", is_extended_id: bool = False,
               is_remote_frame: bool = False, dlc: int | None = None) -> int:
    """Exact number of bit times the frame occupies the bus, intermission included.

    ``dlc`` defaults to ``len(data)``; remote frames carry no data whatever their DLC. Classic
    CAN only (``data`` at most 8 bytes). Cost: ~0.2 µs for an (id, data) seen recently, ~1.5 µs
    for a new 8-byte payload.
    """
    if dlc is None:
        dlc = len(data)
    h = _headers.get((arbitration_id, is_extended_id, is_remote_frame, dlc))
    if h is None:
        h = _header(arbitration_id, is_extended_id, is_remote_frame, dlc)
    if is_remote_frame:
        data = b""
    elif data.__class__ is not bytes:
        data = bytes(data)
    cache = h[4]
    n = cache.get(data)
    if n is None:
        if len(data) > 8:
            raise ValueError(f"classic CAN carries at most 8 data bytes, got {len(data)}")
        n = _data_bits(h, data)
        if len(cache) >= _DATA_CACHE_MAX:
            cache.clear()
        cache[data] = n
    return n


def _data_bits(h, data: bytes, _c16=_CRC16, _s16=_STUFF16, _s8=_STUFF8, _s7=_STUFF[7]) -> int:
    """Frame length from the header state h and the payload (no cache)."""
    crc, state, stuff, fixed, _ = h
    nd = len(data)
    if nd == 8:  # the common case, unrolled: four 16-bit steps
        w = int.from_bytes(data, "big")
        x = w >> 48
        crc = _c16[((crc << 1) ^ x) & 0xFFFF]
        e = _s16[state << 16 | x]
        stuff += e >> 4
        x = (w >> 32) & 0xFFFF
        crc = _c16[((crc << 1) ^ x) & 0xFFFF]
        e = _s16[(e & 15) << 16 | x]
        stuff += e >> 4
        x = (w >> 16) & 0xFFFF
        crc = _c16[((crc << 1) ^ x) & 0xFFFF]
        e = _s16[(e & 15) << 16 | x]
        stuff += e >> 4
        x = w & 0xFFFF
        crc = _c16[((crc << 1) ^ x) & 0xFFFF]
        e = _s16[(e & 15) << 16 | x]
        stuff += e >> 4
        state = e & 15
    elif nd:
        for i in range(0, nd - 1, 2):
            x = data[i] << 8 | data[i + 1]
            crc = _c16[((crc << 1) ^ x) & 0xFFFF]
            e = _s16[state << 16 | x]
            stuff += e >> 4
            state = e & 15
        if nd & 1:
            x = data[-1]
            crc = ((crc << 8) & _CRC_MASK) ^ _CRC_TABLE[((crc >> 7) ^ x) & 0xFF]
            e = _s8[state << 8 | x]
            stuff += e >> 4
            state = e & 15
    # the 15 CRC bits: a 7-bit chunk, then a byte
    e = _s7[state << 8 | crc >> 8]
    stuff += e >> 4
    e = _s8[(e & 15) << 8 | (crc & 0xFF)]
    return fixed + 8 * nd + stuff + (e >> 4)


def frame_bits_uncached(arbitration_id: int, data: bytes | bytearray = b"", is_extended_id: bool = False,
                        is_remote_frame: bool = False, dlc: int | None = None) -> int:
    """:func:`frame_bits` computed afresh (for benchmarks and tests)."""
    if dlc is None:
        dlc = len(data)
    if len(data) > 8 and not is_remote_frame:
        raise ValueError(f"classic CAN carries at most 8 data bytes, got {len(data)}")
    h = _header(arbitration_id, is_extended_id, is_remote_frame, dlc)
    return _data_bits(h, b"" if is_remote_frame else bytes(data))


def clear_cache() -> None:
    """Forget cached headers and payloads."""
    _headers.clear()


def message_bits(msg) -> int:
    """:func:`frame_bits` of a ``can.Message``."""
    return frame_bits(msg.arbitration_id, msg.data, msg.is_extended_id, msg.is_remote_frame, msg.dlc)


def unstuffed_bits(dlc: int, extended: bool = False, remote: bool = False) -> int:
    """Frame length without stuff bits: 47 + 8n (standard), 67 + 8n (extended)."""
    n = 0 if remote else min(dlc, 8)
    return HEADER_CRC_BITS[extended] + 8 * n + TRAILER_BITS


def stuffed_bounds(dlc: int, extended: bool = False, remote: bool = False) -> tuple[int, int]:
    """(best, worst) frame length in bits: unstuffed, and with the maximum possible stuffing.

    worst = unstuffed + floor((g + 8n - 1) / 4), g = 34 (standard) or 54 (extended) stuffable
    bits besides the data: 135 bits for an 8-byte standard frame, 160 for an extended one.
    """
    n = 0 if remote else min(dlc, 8)
    best = unstuffed_bits(dlc, extended, remote)
    return best, best + (HEADER_CRC_BITS[extended] + 8 * n - 1) // 4


# --- the bit stream itself (for tests, docs and debugging; slow) ----------------------------------

def frame_bitstring(arbitration_id: int, data: bytes | bytearray = b"", is_extended_id: bool = False,
                    is_remote_frame: bool = False, dlc: int | None = None, mark_stuff: bool = False) -> str:
    """The frame as transmitted, '0' dominant / '1' recessive, stuff bits included.

    With ``mark_stuff`` stuff bits are shown as 's' (dominant stuff) / 'S' (recessive stuff).
    The ACK slot is shown recessive, as the transmitter sends it.
    """
    if dlc is None:
        dlc = len(data)
    if is_remote_frame:
        data = b""
    value, length = _header_bits(arbitration_id, is_extended_id, is_remote_frame, dlc)
    bits = [(value >> (length - 1 - i)) & 1 for i in range(length)]
    for byte in data:
        bits += [(byte >> (7 - i)) & 1 for i in range(8)]
    crc = crc15_bits(bits)
    bits += [(crc >> (14 - i)) & 1 for i in range(15)]
    out = []
    level, run = None, 0
    for b in bits:
        out.append(str(b))
        if b == level:
            run += 1
        else:
            level, run = b, 1
        if run == 5:
            level, run = 1 - level, 1
            out.append(("S" if level else "s") if mark_stuff else str(level))
    out.append("1" * TRAILER_BITS)
    return "".join(out)
