"""LoadMeter (bus/load.py): sliding-window load, peak and per-id counts of any bus."""

from __future__ import annotations

import can
import pytest

from holocart.bus import lockstep
from holocart.bus.bits import frame_bits
from holocart.bus.load import LoadMeter
from holocart.bus.lockstep import LockstepBus, ManualClock


@pytest.fixture(autouse=True)
def _fresh():
    lockstep.close_all()
    yield
    lockstep.close_all()


def test_meter_on_lockstep_matches_channel_stats():
    clock = ManualClock()
    tx = LoadMeter(LockstepBus(channel="m", clock=clock), window_s=0.01)
    rx = LoadMeter(LockstepBus(channel="m", clock=clock), window_s=0.01)
    assert tx.clock is clock and tx.bitrate == 1_000_000
    for i in range(100):
        clock.set(i * 0.0005)
        tx.send(can.Message(arbitration_id=0x81 + i % 2, data=bytes((i,)) * 8, is_extended_id=False))
        while rx.recv(0) is not None:
            pass
    clock.set(0.06)
    while rx.recv(0) is not None:
        pass
    st = tx.stats  # forwarded to the lockstep bus
    assert tx.frames == rx.frames == st.frames == 100
    assert tx.bits == rx.bits == st.bits
    assert tx.per_id == rx.per_id == {0x81: 50, 0x82: 50}
    # 20 frames per 10 ms window
    sizes = [frame_bits(0x81 + i % 2, bytes((i,)) * 8) for i in range(100)]
    assert 100 * 20 * min(sizes) / 1e4 <= tx.peak_pct <= 100 * 21 * max(sizes) / 1e4
    assert tx.load_pct(now=0.06) < tx.peak_pct
    assert tx.load_pct(now=1.0) == 0.0  # the window slid past every frame


def test_sliding_window_and_peak_by_hand():
    clock = ManualClock()
    bus = LoadMeter(LockstepBus(channel="w", clock=clock, bitrate=100_000), window_s=0.1)
    msg = can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False)
    n = frame_bits(0x100, bytes(8))
    for t in (0.0, 0.01, 0.02):
        clock.set(t)
        bus.send(msg)
    assert bus.load_pct() == pytest.approx(100 * 3 * n / (100_000 * 0.1))
    clock.set(0.105)  # the first frame left the window
    assert bus.load_pct() == pytest.approx(100 * 2 * n / 10_000)
    assert bus.peak_pct == pytest.approx(100 * 3 * n / 10_000)
    assert bus.snapshot()["per_id"] == {0x100: 3}
    bus.reset()
    assert bus.frames == 0 and bus.load_pct() == 0.0


def test_meter_wraps_virtual_and_is_a_bus():
    inner = can.Bus(interface="virtual", channel="lm")
    peer = can.Bus(interface="virtual", channel="lm")
    t = [0.0]
    meter = LoadMeter(inner, window_s=1.0, bitrate=500_000, clock=lambda: t[0])
    assert isinstance(meter, can.BusABC)
    peer.send(can.Message(arbitration_id=0x7, data=b"\x01", is_extended_id=False))
    got = meter.recv(timeout=0)
    assert got.arbitration_id == 0x7 and meter.frames == 1
    assert meter.bits == frame_bits(0x7, b"\x01")
    meter.shutdown()
    peer.shutdown()
    assert inner._is_shutdown
