"""Exact frame lengths (bus/bits.py): CRC-15, stuffing, hand-worked frames and known bounds."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from holocart.bus.bits import (crc15, crc15_bits, frame_bits, frame_bits_uncached, frame_bitstring,
                      stuffed_bounds, unstuffed_bits)


def _polymod_crc(bitstring: str) -> int:
    """CRC-15 by long division (independent of the shift register): M(x)*x^15 mod P(x)."""
    m = int(bitstring, 2) << 15 if bitstring else 0
    p = (1 << 15) | 0x4599
    for i in range(m.bit_length() - 1, 14, -1):
        if m >> i & 1:
            m ^= p << (i - 15)
    return m


def _unstuffed(bits_with_marks: str) -> str:
    return bits_with_marks.replace("s", "").replace("S", "")


def test_crc15_catalogue_check_value():
    # CRC-15/CAN in the CRC catalogue: width=15 poly=0x4599 init=0 refin=refout=false xorout=0,
    # check (CRC of ASCII "123456789") = 0x059E.
    assert crc15(b"123456789") == 0x059E
    bits = [(b >> (7 - i)) & 1 for b in b"123456789" for i in range(8)]
    assert crc15_bits(bits) == 0x059E
    assert _polymod_crc("".join(map(str, bits))) == 0x059E


def test_hand_worked_estop_frame():
    # EStop, id 0x000, DLC 1, data 0x00 (source 0). Unstuffed, field by field:
    #   SOF 0 | ID 00000000000 | RTR 0 | IDE 0 | r0 0 | DLC 0001 | data 00000000
    #   = 000000000000000000 1 00000000                          (27 bits: 18 zeros, 1, 8 zeros)
    # CRC-15 of those 27 bits (long division by x^15+x^14+x^10+x^8+x^7+x^4+x^3+1):
    #   100010000100110
    # Stuffing (a complement bit after 5 equal bits; it starts the next run):
    #   00000 S 00000 S 00000 S 000 1 00000 S 000 1 000 1 0000 1 00 11 0
    #   - the 18 leading zeros get a stuff bit after zeros 5, 10 and 15 (3 bits)
    #   - the 8 data zeros get one after their 5th (1 bit)
    #   - the CRC's longest run is 4 (0000): none
    #   = 4 stuff bits, 27 + 15 + 4 = 46 stuffed bits up to the end of the CRC
    # Then CRC delimiter 1, ACK slot + delimiter 11, EOF 1111111, intermission 111 = 13 bits.
    # Total 46 + 13 = 59 = 55 unstuffed (47 + 8*1) + 4.
    assert _polymod_crc("0" * 18 + "1" + "0" * 8) == 0b100010000100110
    expected = "00000S00000S00000S000100000S000" + "100010000100110" + "1" * 13
    assert frame_bitstring(0x000, b"\x00", mark_stuff=True) == expected
    assert frame_bits(0x000, b"\x00") == 59 == len(expected)


def test_hand_worked_controller_enable_frame():
    # ControllerCommand ENABLE: id 0x101 = 001 0000 0001, DLC 1, data 0x01.
    #   SOF 0 | ID 00100000001 | RTR,IDE,r0 000 | DLC 0001 | data 00000001
    #   = 0 001 0000000 1 000000 1 0000000 1                       (27 bits)
    # CRC-15 = 011011011001001 (long division, checked below)
    # Runs: 000 1 | 0000000 -> stuff after 5 -> 00000 S 00 | 1 | 000000 -> 00000 S 0 | 1 |
    #       0000000 -> 00000 S 00 | 1 | CRC 0 11 0 11 0 11 00 1 00 1 (no run of 5): 3 stuff bits
    # Total 27 + 15 + 3 + 13 = 58.
    assert _polymod_crc("0001000000010000001" + "00000001") == 0b011011011001001
    expected = "0001" "00000S00" "1" "00000S0" "1" "00000S00" "1" "011011011001001" + "1" * 13
    assert frame_bitstring(0x101, b"\x01", mark_stuff=True) == expected
    assert frame_bits(0x101, b"\x01") == 58


def test_stuff_bit_counts_toward_next_run():
    # id 0x000, DLC 8 (1000), data 3C 00 ..: after the header's third stuff bit (S) come the DLC's
    # 1 and 000, then the data's 00 (five zeros: stuff S), then 1111: with the stuff bit before
    # them that is a run of five ones, so another (dominant) stuff bit s follows at once.
    s = frame_bitstring(0x000, b"\x3c" + bytes(7), mark_stuff=True)
    assert s.startswith("00000S00000S00000S" "1000" "00S" "1111s" "00")
    # counted as 13 - 1 stuff bits would be wrong: the exact count of this frame
    assert frame_bits(0x000, b"\x3c" + bytes(7)) == len(s) == 111 + s.count("s") + s.count("S")


def _random_frame(rnd: random.Random):
    ext = rnd.random() < 0.3
    rtr = rnd.random() < 0.1
    aid = rnd.getrandbits(29 if ext else 11)
    n = rnd.randint(0, 8)
    if rnd.random() < 0.4:  # long runs: the stuffing-heavy corner
        data = bytes(rnd.choice((0x00, 0xFF, 0x0F, 0xF0, 0x83, 0x7C)) for _ in range(n))
    else:
        data = bytes(rnd.getrandbits(8) for _ in range(n))
    return aid, data, ext, rtr


@settings(max_examples=500, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_fast_path_equals_bit_stream(seed):
    aid, data, ext, rtr = _random_frame(random.Random(seed))
    stream = frame_bitstring(aid, data, ext, rtr, mark_stuff=True)
    n = frame_bits(aid, data, ext, rtr)
    assert n == len(stream) == frame_bits_uncached(aid, bytearray(data), ext, rtr)
    # and the CRC in the stream is the long-division CRC of the unstuffed header+data
    raw = _unstuffed(stream)[:-13]
    assert _polymod_crc(raw[:-15]) == int(raw[-15:], 2)


def test_known_bounds():
    assert stuffed_bounds(8) == (111, 135)
    assert stuffed_bounds(8, extended=True) == (131, 160)
    assert stuffed_bounds(0) == (47, 55)
    assert unstuffed_bits(3) == 71
    for n in range(9):
        best, worst = stuffed_bounds(n)
        assert best == 47 + 8 * n and worst == best + (34 + 8 * n - 1) // 4


def test_exhaustive_ids_and_bytes_stay_within_bounds():
    # every standard id with every 1-byte payload: 524288 frames
    lo, hi = stuffed_bounds(1)
    seen = set()
    for aid in range(0x800):
        for b in range(256):
            n = frame_bits_uncached(aid, bytes((b,)))
            assert lo <= n <= hi
            seen.add(n)
    # some come within 3 bits of the (not tight) analytic bound; none is unstuffed, because
    # RTR, IDE, r0 and the DLC's 000 of a data frame with DLC 1 are six dominant bits in a row
    assert max(seen) >= hi - 3
    assert min(seen) == lo + 1


def test_random_8_byte_frames_within_bounds_and_search_gets_near_worst():
    rnd = random.Random(7)
    lo, hi = stuffed_bounds(8)
    for _ in range(20000):
        n = frame_bits_uncached(rnd.getrandbits(11), rnd.randbytes(8))
        assert lo <= n <= hi
    # a greedy beam search over payloads comes within a few bits of the analytic bound
    best = 0
    beam = [b""]
    for _ in range(8):
        scored = sorted(((len(frame_bitstring(0, d + bytes((v,)) + bytes(7 - len(d)), dlc=8)), d + bytes((v,)))
                         for d in beam for v in range(256)), reverse=True)
        beam = [d for _, d in scored[:8]]
    best = max(frame_bits(0, d) for d in beam)
    assert hi - 6 <= best <= hi


def test_remote_and_extended_frames():
    # a remote frame sends its DLC but no data field
    assert frame_bits(0x123, b"", is_remote_frame=True, dlc=8) == frame_bits(0x123, b"\x00" * 8, is_remote_frame=True)
    assert stuffed_bounds(8, remote=True) == stuffed_bounds(0)
    lo, hi = stuffed_bounds(8, extended=True)
    assert lo <= frame_bits(0x1ABCDEF, bytes(8), is_extended_id=True) <= hi
    with pytest.raises(ValueError):
        frame_bits(0x800, b"")
    with pytest.raises(ValueError):
        frame_bits(0x1, bytes(9))


def test_cache_returns_same_as_uncached_for_bytearray_and_bytes():
    d = bytearray(b"\x01\x02\x03\x04\x05\x06\x07\x08")
    assert frame_bits(0x81, d) == frame_bits(0x81, bytes(d)) == frame_bits_uncached(0x81, d)
