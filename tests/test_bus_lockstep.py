"""The lockstep bus (bus/lockstep.py): wire time, arbitration, delivery rules, statistics."""

from __future__ import annotations

import can
import pytest

from holocart.bus import lockstep
from holocart.bus.bits import frame_bits
from holocart.bus.codec import protocol
from holocart.bus.lockstep import LockstepBus, ManualClock, arbitration_key

BITRATE = 1_000_000


@pytest.fixture(autouse=True)
def _fresh_channels():
    lockstep.close_all()
    yield
    lockstep.close_all()


@pytest.fixture
def clock():
    return ManualClock()


def _bus(clock, channel="t", **kw):
    return LockstepBus(channel=channel, clock=clock, bitrate=kw.pop("bitrate", BITRATE), **kw)


def _msg(aid, data=b"\x00" * 8, **kw):
    return can.Message(arbitration_id=aid, data=data, is_extended_id=kw.pop("is_extended_id", False), **kw)


def _drain(bus):
    out = []
    while (m := bus.recv(0)) is not None:
        out.append(m)
    return out


def test_entry_point_opens_a_lockstep_bus(clock):
    bus = can.Bus(interface="lockstep", channel="sim", clock=clock)
    try:
        assert isinstance(bus, LockstepBus)
        assert bus.channel_object is lockstep.get_channel("sim")
    finally:
        bus.shutdown()
    assert lockstep.get_channel("sim") is None  # the last bus took the channel with it


def test_wire_time_is_exact_bits_over_bitrate(clock):
    for bitrate in (1_000_000, 500_000, 125_000):
        lockstep.close_all()
        tx, rx = _bus(clock, bitrate=bitrate), _bus(clock, bitrate=bitrate)
        clock.set(1.0)
        lockstep.get_channel("t").reset()
        data = bytes.fromhex("0fe4d5636e9bc310")
        tx.send(_msg(0x81, data))
        end = 1.0 + frame_bits(0x81, data) / bitrate
        clock.set(end - 1e-9)
        assert rx.recv(0) is None  # not before its end of transmission
        clock.set(end)
        got = rx.recv(0)
        assert got is not None and got.timestamp == pytest.approx(end, abs=1e-12)
        assert bytes(got.data) == data and got.is_rx and got.channel == "t"


def test_arbitration_lowest_id_first_back_to_back(clock):
    tx1, tx2, rx = _bus(clock), _bus(clock), _bus(clock)
    frames = [(tx1, 0x300), (tx2, 0x100), (tx1, 0x010), (tx2, 0x081), (tx1, 0x7FF)]
    for bus, aid in frames:  # all at t = 0 on an idle wire
        bus.send(_msg(aid))
    clock.set(0.01)
    got = _drain(rx) + []
    # rx does not see tx1/tx2 own frames twice; it sees all five, by id
    assert [m.arbitration_id for m in got] == [0x010, 0x081, 0x100, 0x300, 0x7FF]
    t = 0.0
    for m in got:
        t += frame_bits(m.arbitration_id, m.data) / BITRATE
        assert m.timestamp == pytest.approx(t, abs=1e-12)  # back to back, no gaps


def test_frames_sent_while_busy_wait_and_then_arbitrate(clock):
    a, b, rx = _bus(clock), _bus(clock), _bus(clock)
    a.send(_msg(0x700, b"\x01\x02\x03"))
    clock.set(0.000_010)  # the heartbeat started at t=0: it is not preempted
    clock.set(0.000_020)
    a.recv(0)
    b.send(_msg(0x002))
    a.send(_msg(0x001))
    clock.set(0.01)
    got = _drain(rx)
    assert [m.arbitration_id for m in got] == [0x700, 0x001, 0x002]
    first = frame_bits(0x700, b"\x01\x02\x03") / BITRATE
    assert got[1].timestamp == pytest.approx(first + frame_bits(0x001, bytes(8)) / BITRATE)


def test_simultaneous_sends_arbitrate_even_on_an_idle_wire(clock):
    a, b, rx = _bus(clock), _bus(clock), _bus(clock)
    clock.set(0.5)
    a.send(_msg(0x200))  # first call at t=0.5, wire idle ...
    b.send(_msg(0x100))  # ... but this one was sent at the same instant and wins
    clock.set(0.6)
    assert [m.arbitration_id for m in _drain(rx)] == [0x100, 0x200]


def test_arbitration_key_orders_like_the_bits():
    std, ext = arbitration_key(0x123, False, False), arbitration_key(0x123 << 18, True, False)
    assert std < ext  # standard beats extended with the same base id (IDE recessive)
    assert arbitration_key(0x123, False, False) < arbitration_key(0x123, False, True)  # data beats remote
    assert arbitration_key(0x122, False, True) < arbitration_key(0x123, False, False)
    assert arbitration_key((0x122 << 18) | 0x3FFFF, True, True) < arbitration_key(0x123, False, False)


def test_standard_beats_extended_with_same_base_on_the_wire(clock):
    a, b, rx = _bus(clock), _bus(clock), _bus(clock)
    b.send(_msg(0x100 << 18, is_extended_id=True))
    a.send(_msg(0x100, is_remote_frame=True, data=b"", dlc=8))
    a.send(_msg(0x100))
    clock.set(0.01)
    got = _drain(rx)
    assert [(m.arbitration_id, m.is_extended_id, m.is_remote_frame) for m in got] == [
        (0x100, False, False), (0x100, False, True), (0x100 << 18, True, False)]


def _scenario(clock):
    """A busy mixed scenario; returns what the receiver saw."""
    proto = protocol()
    ctl, drv, host, rx = _bus(clock), _bus(clock), _bus(clock), _bus(clock)
    seen = []
    for tick in range(200):
        t = tick * 0.0005
        clock.set(t)
        if tick % 2 == 0:
            for g in range(2):
                ctl.send(proto[f"WheelSetpoints_{g}"].message_seq((tick * 0.01, 0.1, -tick * 0.01, 0.2)))
        if tick % 4 == 1:
            for n in range(1, 5):
                drv.send(proto.node("DriverFeedback", n).message_seq((tick * 37 + n, 0.5, 1.0, 1, 0)))
        if tick % 40 == 3:
            host.send(proto["TwistCommand"].message_seq((0.5, 0.0, 0.1, 0, tick % 256)))
        seen += [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in _drain(rx)]
    return seen


def test_deterministic_run_to_run(clock):
    first = _scenario(clock)
    lockstep.close_all()
    second = _scenario(ManualClock())
    assert first == second and len(first) >= 400


def test_sender_does_not_receive_own_frames_unless_asked(clock):
    quiet, chatty, other = _bus(clock), _bus(clock, receive_own_messages=True), _bus(clock)
    quiet.send(_msg(0x10))
    chatty.send(_msg(0x11))
    clock.set(0.01)
    assert [m.arbitration_id for m in _drain(quiet)] == [0x11]
    own = _drain(chatty)
    assert [m.arbitration_id for m in own] == [0x10, 0x11]
    assert own[0].is_rx and not own[1].is_rx
    assert [m.arbitration_id for m in _drain(other)] == [0x10, 0x11]


def test_can_filters(clock):
    tx = _bus(clock)
    rx = _bus(clock, can_filters=[{"can_id": 0x080, "can_mask": 0x7F0, "extended": False}])
    rx_ext = _bus(clock, can_filters=[{"can_id": 0x5, "can_mask": 0x1FFFFFFF, "extended": True}])
    for aid in (0x010, 0x081, 0x082, 0x100, 0x08F):
        tx.send(_msg(aid))
    tx.send(_msg(0x5, is_extended_id=True))
    clock.set(0.01)
    assert sorted(m.arbitration_id for m in _drain(rx)) == [0x081, 0x082, 0x08F]
    assert [(m.arbitration_id, m.is_extended_id) for m in _drain(rx_ext)] == [(0x5, True)]
    rx.set_filters(None)
    tx.send(_msg(0x100))
    clock.set(0.02)
    assert [m.arbitration_id for m in _drain(rx)] == [0x100]


def test_filter_and_membership_changes_apply_to_the_next_frame(clock):
    # who receives what is cached per (sender, id); every change must invalidate that cache
    tx, rx = _bus(clock), _bus(clock)
    tx.send(_msg(0x081))
    clock.set(0.001)
    assert [m.arbitration_id for m in _drain(rx)] == [0x081]
    rx.set_filters([{"can_id": 0x010, "can_mask": 0x7FF, "extended": False}])
    late = _bus(clock)                      # joins after the route was made
    tx.receive_own_messages = True          # now hears itself, too
    tx.send(_msg(0x081))
    tx.send(_msg(0x010))
    clock.set(0.002)
    assert [m.arbitration_id for m in _drain(rx)] == [0x010]
    assert [m.arbitration_id for m in _drain(late)] == [0x010, 0x081]
    assert [(m.arbitration_id, m.is_rx) for m in _drain(tx)] == [(0x010, False), (0x081, False)]
    late.shutdown()
    rx.set_filters(None)
    tx.send(_msg(0x081))
    clock.set(0.003)
    assert [m.arbitration_id for m in _drain(rx)] == [0x081]


def test_a_monitor_hears_every_frame_in_wire_order_and_queues_nothing(clock):
    tx, rx, tap = _bus(clock), _bus(clock), _bus(clock)
    heard = []
    tap.set_monitor(heard.append)
    for aid in (0x300, 0x010, 0x081):       # sent together: they go out by priority
        tx.send(_msg(aid))
    tap.send(_msg(0x7F0))                    # a monitor's own frames are on the wire too
    clock.set(0.01)
    got = rx.recv_frames()
    assert [f[1] for f in heard] == [0x010, 0x081, 0x300, 0x7F0]
    assert [f[1] for f in got] == [0x010, 0x081, 0x300, 0x7F0]
    assert all(a is b for a, b in zip(heard, got))  # the one shared frame tuple
    assert tap.recv(0) is None and tap.pending_rx() == 0
    assert tap.stats.bits == sum(frame_bits(f[1], f[2]) for f in heard)
    tap.set_monitor(None)                    # an ordinary receiver again
    tx.send(_msg(0x020))
    clock.set(0.02)
    assert [m.arbitration_id for m in _drain(tap)] == [0x020] and len(heard) == 4


def test_receivers_share_one_frame_and_recv_hands_each_a_message_of_its_own(clock):
    tx, r1, r2 = _bus(clock), _bus(clock), _bus(clock)
    msg = _msg(0x81, bytearray(b"\x01" * 8))
    tx.send(msg)
    msg.data[0] = 0xFF  # sender reuses its message right away
    msg.timestamp = 99.0
    clock.set(0.01)
    a, b = r1.recv(0), r2.recv(0)
    assert a is not b and a is not msg  # each receiver may keep or change its Message
    assert bytes(a.data) == bytes(b.data) == b"\x01" * 8 and a.timestamp == b.timestamp < 0.01
    assert a.is_rx and a.channel == r1.channel_name and a.dlc == 8 and not a.is_extended_id
    a.data[0] = 0x55                         # changes nothing for the other receiver
    assert b.data[0] == 0x01


def test_frame_tuples_round_trip_and_send_data_is_send(clock):
    tx, rx, own = _bus(clock), _bus(clock), _bus(clock, receive_own_messages=True)
    tx.send(_msg(0x123, b"\x01\x02"))
    tx.send_data(0x124, bytearray(b"\x03\x04\x05"))  # same frame as send(), without a Message
    own.send_data(0x010, b"")
    clock.set(0.01)
    frames = rx.recv_frames()
    assert [(f[1], f[2], f[3], f[4], f[5], f[6]) for f in frames] == [
        (0x010, b"", False, False, 0, True), (0x123, b"\x01\x02", False, False, 2, True),
        (0x124, b"\x03\x04\x05", False, False, 3, True)]
    assert all(type(f[2]) is bytes for f in frames)   # immutable payloads: safe to share
    assert rx.recv_frames() == [] and rx.recv(0) is None
    assert [(f[1], f[6]) for f in own.recv_frames()] == [(0x010, False), (0x123, True), (0x124, True)]
    m = lockstep.message(frames[1], "ch")
    assert (m.arbitration_id, bytes(m.data), m.dlc, m.channel, m.is_rx) == (0x123, b"\x01\x02", 2, "ch", True)
    assert m.timestamp == frames[1][0]
    with pytest.raises(ValueError, match="at most 8 data bytes"):
        tx.send_data(0x125, bytes(9))


def test_recv_frames_hands_out_at_most_limit_oldest_first(clock):
    tx, rx = _bus(clock), _bus(clock)
    for i in range(5):
        tx.send(_msg(0x100 + i))
    clock.set(0.01)
    assert [f[1] for f in rx.recv_frames(2)] == [0x100, 0x101]
    assert rx.pending_rx() == 3
    assert [f[1] for f in rx.recv_frames(10)] == [0x102, 0x103, 0x104]


def test_channels_are_shared_by_name_and_isolated_otherwise(clock):
    a1, a2, b1 = _bus(clock, "A"), _bus(clock, "A"), _bus(clock, "B")
    a1.send(_msg(0x1))
    clock.set(0.01)
    assert a2.recv(0).arbitration_id == 0x1 and b1.recv(0) is None
    assert set(lockstep.channels()) == {"A", "B"}
    lockstep.reset_channel("A")
    assert a1.stats.frames == 0
    lockstep.close_channel("A")
    assert "A" not in lockstep.channels()
    with pytest.raises(can.CanOperationError):
        a1.send(_msg(0x1))


def test_statistics_are_exact(clock):
    tx, _rx = _bus(clock), _bus(clock)     # (a listener on the channel, as on a real bus)
    proto = protocol()
    sent = []
    for i in range(50):
        clock.set(i * 0.001)
        m = proto.node("DriverFeedback", 1 + i % 4).message_seq((i * 1000, i * 0.1, 0.0, 1, 0))
        tx.send(m)
        sent.append(m)
    clock.set(1.0)
    st = tx.stats
    bits = sum(frame_bits(m.arbitration_id, m.data) for m in sent)
    assert st.frames == 50 and st.bits == bits
    assert st.busy_s == pytest.approx(bits / BITRATE)
    assert st.per_id == {0x81: 13, 0x82: 13, 0x83: 12, 0x84: 12}
    assert sum(st.bits_per_id.values()) == bits
    assert st.load_pct(now=0.05) == pytest.approx(100 * bits / BITRATE / 0.05)


def test_recv_never_blocks_in_simulated_time(clock):
    rx = _bus(clock)
    assert rx.recv(timeout=None) is None
    assert rx.recv(timeout=5.0) is None


def test_clock_going_backwards_is_an_error(clock):
    bus = _bus(clock)
    clock.set(1.0)
    bus.recv(0)
    clock.set(0.5)
    with pytest.raises(ValueError, match="backwards"):
        bus.recv(0)


def test_bitrate_and_clock_must_agree_on_a_channel(clock):
    _bus(clock)
    with pytest.raises(ValueError, match="bit/s"):
        _bus(clock, bitrate=500_000)
    with pytest.raises(ValueError, match="clock"):
        LockstepBus(channel="t", clock=ManualClock())


def test_full_transmit_queue_raises_like_enobufs(clock):
    tx = _bus(clock, tx_queue_len=3)
    for aid in (1, 2, 3):
        tx.send(_msg(aid))
    with pytest.raises(can.CanOperationError, match="queue full"):
        tx.send(_msg(4))
    clock.set(0.01)  # the wire drains the queue
    tx.send(_msg(4))
    assert tx.stats.dropped_tx == 1


def test_classic_frames_only(clock):
    tx = _bus(clock)
    with pytest.raises(ValueError):
        tx.send(can.Message(arbitration_id=1, data=bytes(12), is_fd=True, is_extended_id=False))
    with pytest.raises(ValueError):
        tx.send(can.Message(arbitration_id=1, is_error_frame=True, is_extended_id=False))


def test_default_manual_clock_and_later_real_clock(clock):
    bus = LockstepBus(channel="m")
    assert isinstance(bus.clock, ManualClock)
    other = LockstepBus(channel="m", clock=clock)  # nothing happened yet: the real clock takes over
    assert bus.clock is clock and other.clock is clock


def test_flush_tx_buffer_drops_only_own_waiting_frames(clock):
    a, b, rx = _bus(clock), _bus(clock), _bus(clock)
    a.send(_msg(0x10))
    b.send(_msg(0x20))
    a.send(_msg(0x30))
    clock.set(0.000_001)  # 0x10 is on the wire
    a.recv(0)
    a.flush_tx_buffer()
    clock.set(0.01)
    assert [m.arbitration_id for m in _drain(rx)] == [0x10, 0x20]
