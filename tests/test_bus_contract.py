"""Back-to-back contract, in the spirit of python-can's back2back test: two buses on one
channel, run against python-can's virtual bus and against the lockstep bus. Whatever holds for
virtual must hold for lockstep once simulated time has passed (``settle``)."""

from __future__ import annotations

import itertools

import can
import pytest

from holocart.bus import lockstep
from holocart.bus.lockstep import ManualClock

_names = itertools.count()


@pytest.fixture(params=["virtual", "lockstep"])
def pair(request):
    name = f"contract{next(_names)}"
    if request.param == "virtual":
        b1 = can.Bus(interface="virtual", channel=name, receive_own_messages=False)
        b2 = can.Bus(interface="virtual", channel=name)

        def settle():
            pass
    else:
        clock = ManualClock()
        b1 = can.Bus(interface="lockstep", channel=name, clock=clock)
        b2 = can.Bus(interface="lockstep", channel=name, clock=clock)

        def settle():
            clock.advance(0.05)

    yield b1, b2, settle
    b1.shutdown()
    b2.shutdown()
    lockstep.close_all()


def _roundtrip(pair, msg):
    b1, b2, settle = pair
    b1.send(msg)
    settle()
    got = b2.recv(timeout=0)
    assert got is not None
    assert got.equals(msg, timestamp_delta=None, check_channel=False, check_direction=False)
    assert got.is_rx
    return got


def test_no_message(pair):
    b1, b2, settle = pair
    settle()
    assert b1.recv(timeout=0) is None
    assert b2.recv(timeout=0) is None


@pytest.mark.parametrize("aid", [0x000, 0x001, 0x123, 0x7FF])
def test_standard_ids(pair, aid):
    _roundtrip(pair, can.Message(arbitration_id=aid, data=b"\x11\x22", is_extended_id=False))


@pytest.mark.parametrize("aid", [0x0, 0x800, 0x1ABCDEF0 & 0x1FFFFFFF, 0x1FFFFFFF])
def test_extended_ids(pair, aid):
    _roundtrip(pair, can.Message(arbitration_id=aid, data=b"\x01", is_extended_id=True))


@pytest.mark.parametrize("dlc", range(9))
def test_every_dlc(pair, dlc):
    _roundtrip(pair, can.Message(arbitration_id=0x321, data=bytes(range(dlc)), is_extended_id=False))


def test_remote_frame(pair):
    _roundtrip(pair, can.Message(arbitration_id=0x55, is_remote_frame=True, dlc=4, is_extended_id=False))


def test_min_max_payload(pair):
    _roundtrip(pair, can.Message(arbitration_id=0x10, data=b"\x00" * 8, is_extended_id=False))
    _roundtrip(pair, can.Message(arbitration_id=0x10, data=b"\xff" * 8, is_extended_id=False))


def test_sender_does_not_hear_itself(pair):
    b1, b2, settle = pair
    b1.send(can.Message(arbitration_id=0x42, data=b"\x01", is_extended_id=False))
    settle()
    assert b1.recv(timeout=0) is None
    assert b2.recv(timeout=0) is not None


def test_both_directions(pair):
    b1, b2, settle = pair
    b1.send(can.Message(arbitration_id=0x1, data=b"\x01", is_extended_id=False))
    b2.send(can.Message(arbitration_id=0x2, data=b"\x02", is_extended_id=False))
    settle()
    assert b2.recv(timeout=0).arbitration_id == 0x1
    assert b1.recv(timeout=0).arbitration_id == 0x2


def test_same_id_keeps_order_and_timestamps_increase(pair):
    b1, b2, settle = pair
    for i in range(50):
        b1.send(can.Message(arbitration_id=0x99, data=bytes((i,)), is_extended_id=False))
    settle()
    got = [b2.recv(timeout=0) for _ in range(50)]
    assert [m.data[0] for m in got] == list(range(50))
    assert all(a.timestamp <= b.timestamp for a, b in zip(got, got[1:]))
    assert b2.recv(timeout=0) is None


def test_filters(pair):
    b1, b2, settle = pair
    b2.set_filters([{"can_id": 0x100, "can_mask": 0x700, "extended": False}])
    for aid in (0x050, 0x100, 0x1FF, 0x200):
        b1.send(can.Message(arbitration_id=aid, data=b"", is_extended_id=False))
    settle()
    # BusABC.recv(timeout=0) may return None on a filtered-out frame: poll once per frame sent
    got = [b2.recv(timeout=0) for _ in range(8)]
    assert sorted(m.arbitration_id for m in got if m is not None) == [0x100, 0x1FF]


def test_sender_mutating_after_send_does_not_change_what_was_sent(pair):
    b1, b2, settle = pair
    msg = can.Message(arbitration_id=0x7, data=bytearray(b"\x01\x02"), is_extended_id=False)
    b1.send(msg)
    msg.data[0] = 0xEE
    settle()
    assert bytes(b2.recv(timeout=0).data) == b"\x01\x02"


def test_multiple_shutdown(pair):
    b1, _, _ = pair
    b1.shutdown()
    b1.shutdown()
