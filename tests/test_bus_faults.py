"""FaultInjector (bus/faults.py): every fault kind, scheduling, seeded determinism."""

from __future__ import annotations

import can
import pytest

from holocart.bus import lockstep
from holocart.bus.codec import FrameError, protocol
from holocart.bus.faults import Fault, FaultInjector
from holocart.bus.lockstep import LockstepBus, ManualClock


@pytest.fixture(autouse=True)
def _fresh():
    lockstep.close_all()
    yield
    lockstep.close_all()


@pytest.fixture
def rig():
    clock = ManualClock()
    tx = FaultInjector(LockstepBus(channel="f", clock=clock), seed=42)
    rx = LockstepBus(channel="f", clock=clock)
    return clock, tx, rx


def _m(aid, i=0):
    return can.Message(arbitration_id=aid, data=bytes((i & 0xFF,)) * 8, is_extended_id=False)


def _run(clock, tx, rx, n=200, ids=(0x81, 0x82), dt=0.0005):
    """Send n frames (alternating ids, payload = counter) one per dt; return what rx got."""
    got = []
    for i in range(n):
        clock.set(i * dt)
        tx.send(_m(ids[i % len(ids)], i))
        while (m := rx.recv(0)) is not None:
            got.append((m.arbitration_id, m.data[0], m.timestamp))
    clock.set(n * dt + 0.1)
    tx.poll()
    clock.set(n * dt + 0.2)
    while (m := rx.recv(0)) is not None:
        got.append((m.arbitration_id, m.data[0], m.timestamp))
    return got


def test_no_rules_passes_everything(rig):
    clock, tx, rx = rig
    got = _run(clock, tx, rx, n=50)
    assert [g[1] for g in got] == list(range(50))


def test_drop_probability_by_id_is_seeded(rig):
    clock, tx, rx = rig
    tx.add("drop", probability=0.3, ids={0x81})
    got = _run(clock, tx, rx)
    lost = {i for i in range(200) if i % 2 == 0} - {g[1] for g in got if g[0] == 0x81}
    assert 15 <= len(lost) <= 45  # ~30 % of the 100 frames of id 0x81
    assert all(g[0] == 0x82 for g in got if g[1] % 2) and sum(g[0] == 0x82 for g in got) == 100
    assert tx.counts["drop"] == len(lost)
    # same seed, same rules -> the very same frames are lost
    lockstep.close_all()
    clock2 = ManualClock()
    tx2 = FaultInjector(LockstepBus(channel="f", clock=clock2), seed=42)
    rx2 = LockstepBus(channel="f", clock=clock2)
    tx2.add("drop", probability=0.3, ids={0x81})
    assert _run(clock2, tx2, rx2) == got
    # another seed, other frames
    lockstep.close_all()
    clock3 = ManualClock()
    tx3 = FaultInjector(LockstepBus(channel="f", clock=clock3), seed=7)
    rx3 = LockstepBus(channel="f", clock=clock3)
    tx3.add("drop", probability=0.3, ids={0x81})
    assert _run(clock3, tx3, rx3) != got


def test_drop_bursts(rig):
    clock, tx, rx = rig
    tx.add("drop", ids={0x81}, burst=5, limit=1)
    got = _run(clock, tx, rx, n=40)
    seq81 = [g[1] for g in got if g[0] == 0x81]
    assert seq81 == [i for i in range(10, 40, 2)]  # frames 0, 2, .., 8 of id 0x81 lost in one burst


def test_time_window_and_runtime_add_remove(rig):
    clock, tx, rx = rig
    rule = tx.add("drop", start=0.01, end=0.02)  # every id, 10 ms
    got = _run(clock, tx, rx, n=60)  # frames at 0, 0.5, .. 29.5 ms
    assert {g[1] for g in got} == set(range(60)) - set(range(20, 40))
    tx.remove(rule)
    tx.remove(rule)  # idempotent
    assert tx.faults == []


def test_delay(rig):
    clock, tx, rx = rig
    tx.add("delay", ids={0x82}, delay_s=0.005, limit=1)
    got = _run(clock, tx, rx, n=20)
    late = [g for g in got if g[1] == 1][0]
    assert late[2] > 0.0005 + 0.005  # sent 5 ms late ...
    order = [g[1] for g in got]
    assert order.index(1) > order.index(10)  # ... so frames sent after it overtake it


def test_duplicate(rig):
    clock, tx, rx = rig
    tx.add("duplicate", ids={0x81}, copies=2, limit=3)
    got = _run(clock, tx, rx, n=20)
    assert [g[1] for g in got].count(0) == 3 and [g[1] for g in got].count(2) == 3
    assert [g[1] for g in got].count(6) == 1 and tx.counts["duplicate"] == 3


def test_reorder(rig):
    clock, tx, rx = rig
    tx.add("reorder", limit=1)
    # one id: frames queued at the same instant would otherwise be re-sorted by arbitration
    got = _run(clock, tx, rx, n=10, ids=(0x81,))
    assert [g[1] for g in got] == [1, 0, 2, 3, 4, 5, 6, 7, 8, 9]


def test_corrupt_flips_payload_bits(rig):
    clock, tx, rx = rig
    tx.add("corrupt", ids={0x81}, flip_bits=3, limit=1)
    clock.set(0.0)
    tx.send(can.Message(arbitration_id=0x81, data=bytes(8), is_extended_id=False))
    clock.set(0.01)
    m = rx.recv(0)
    assert sum(bin(b).count("1") for b in m.data) == 3


def test_corrupt_dlc_yields_bad_dlc_frames_receivers_classify(rig):
    clock, tx, rx = rig
    proto = protocol()
    tx.add("corrupt", dlc=5, limit=1)
    tx.send(proto["TwistCommand"].message_seq((0.1, 0.2, 0.3, 0, 1)))
    clock.set(0.01)
    with pytest.raises(FrameError) as exc:
        proto.decode_message(rx.recv(0))
    assert exc.value.reason == "bad_dlc"


def test_error_frames_on_receive_are_classified():
    clock = ManualClock()
    tx = LockstepBus(channel="e", clock=clock)
    rx = FaultInjector(LockstepBus(channel="e", clock=clock), seed=1)
    rx.add("error_frame", direction="rx", limit=1)
    proto = protocol()
    tx.send(proto["TwistCommand"].message_seq((0, 0, 0, 0, 0)))
    tx.send(proto["TwistCommand"].message_seq((0, 0, 0, 0, 1)))
    clock.set(0.01)
    first, second = rx.recv(0), rx.recv(0)
    assert first.is_error_frame and proto.classify(first) == "error_frame"
    assert proto.decode_message(second)[1][4] == 1


def test_bus_off_raises_and_receives_nothing(rig):
    clock, tx, rx = rig
    tx.add("bus_off", start=0.01, end=0.02)
    clock.set(0.005)
    tx.send(_m(0x81))
    clock.set(0.015)
    assert tx.state == can.BusState.ERROR
    with pytest.raises(can.CanOperationError, match="bus off"):
        tx.send(_m(0x81))
    clock.set(0.025)
    assert tx.state == can.BusState.ACTIVE
    tx.send(_m(0x82))
    clock.set(0.03)
    assert [m.arbitration_id for m in iter(lambda: rx.recv(0), None)] == [0x81, 0x82]
    assert tx.counts["bus_off"] == 1


def test_error_passive_drops_sends_silently(rig):
    clock, tx, rx = rig
    tx.add("error_passive", start=0.0, end=0.005)
    got = _run(clock, tx, rx, n=20)
    assert [g[1] for g in got] == list(range(10, 20))
    assert tx.counts["error_passive"] == 10


def test_rx_direction_only_affects_this_node():
    clock = ManualClock()
    tx = LockstepBus(channel="r", clock=clock)
    deaf = FaultInjector(LockstepBus(channel="r", clock=clock), seed=3)
    other = LockstepBus(channel="r", clock=clock)
    deaf.add("drop", direction="rx", ids={0x81})
    tx.send(_m(0x81))
    tx.send(_m(0x82))
    clock.set(0.01)
    assert [m.arbitration_id for m in iter(lambda: deaf.recv(0), None)] == [0x82]
    assert [m.arbitration_id for m in iter(lambda: other.recv(0), None)] == [0x81, 0x82]


def test_bad_rules_are_rejected():
    with pytest.raises(ValueError):
        Fault("explode")
    with pytest.raises(ValueError):
        Fault("drop", probability=2.0)
    with pytest.raises(ValueError):
        Fault("drop", direction="sideways")
