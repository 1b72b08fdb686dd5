"""Bus factory (bus/factory.py): spec parsing, config defaults, one-line errors."""

from __future__ import annotations

import can
import pytest

from holocart.bus import lockstep
from holocart.bus.factory import BusError, open_bus, parse_bus_spec
from holocart.bus.lockstep import LockstepBus, ManualClock
from holocart.firmware.config import BusConfig


@pytest.fixture(autouse=True)
def _fresh():
    lockstep.close_all()
    yield
    lockstep.close_all()


@pytest.mark.parametrize("spec, expected", [
    ("socketcan:vcan0", ("socketcan", "vcan0", {})),
    ("virtual:holocart", ("virtual", "holocart", {})),
    ("lockstep", ("lockstep", None, {})),
    ("pcan:PCAN_USBBUS1,bitrate=500000", ("pcan", "PCAN_USBBUS1", {"bitrate": 500000})),
    ("lockstep:sim,bitrate=250000,receive_own_messages=true",
     ("lockstep", "sim", {"bitrate": 250000, "receive_own_messages": True})),
    ("slcan:/dev/ttyACM0,tty_baudrate=115200,sleep_after_open=0.5",
     ("slcan", "/dev/ttyACM0", {"tty_baudrate": 115200, "sleep_after_open": 0.5})),
    ("kvaser,fd=false,data_bitrate=none", ("kvaser", None, {"fd": False, "data_bitrate": None})),
])
def test_parse_bus_spec(spec, expected):
    assert parse_bus_spec(spec) == expected


@pytest.mark.parametrize("spec", ["", "   ", ":vcan0", "socketcan:vcan0,bitrate", "pcan:x,1=2"])
def test_bad_specs_are_one_line_value_errors(spec):
    with pytest.raises(BusError) as exc:
        parse_bus_spec(spec)
    assert isinstance(exc.value, ValueError) and "\n" not in str(exc.value)


def test_an_empty_bus_option_is_refused_not_taken_for_the_configs_bus():
    """`--bus ''` (an unset shell variable) must not quietly open the robot config's bus."""
    with pytest.raises(BusError, match="empty bus spec"):
        open_bus(BusConfig(interface="virtual", channel="fac"), spec="")


def test_unknown_interface_is_named():
    with pytest.raises(BusError, match="unknown CAN interface 'nosuchcan'") as exc:
        open_bus(BusConfig(), spec="nosuchcan:x")
    assert "\n" not in str(exc.value) and isinstance(exc.value, ValueError)


def test_config_defaults_open_virtual():
    bus = open_bus(BusConfig(interface="virtual", channel="fac"))
    peer = open_bus(BusConfig(interface="virtual", channel="fac"))
    try:
        assert "virtual" in type(bus).__name__.lower()
        bus.send(can.Message(arbitration_id=1, data=b"", is_extended_id=False))
        assert peer.recv(timeout=0).arbitration_id == 1
    finally:
        bus.shutdown()
        peer.shutdown()


def test_spec_overrides_config_and_passes_clock_and_bitrate_to_lockstep():
    clock = ManualClock()
    cfg = BusConfig(interface="socketcan", channel="can0", bitrate=500_000, options={"fd": True})
    bus = open_bus(cfg, spec="lockstep:bench", clock=clock)
    try:
        assert isinstance(bus, LockstepBus)
        assert bus.channel_name == "bench" and bus.bitrate == 500_000 and bus.clock is clock
    finally:
        bus.shutdown()
    # lockstep without a channel takes the config's; spec kwargs and extras win
    bus = open_bus(BusConfig(channel="holocart"), spec="lockstep,bitrate=250000", clock=clock,
                   receive_own_messages=True)
    try:
        assert bus.channel_name == "holocart" and bus.bitrate == 250_000 and bus.receive_own_messages
    finally:
        bus.shutdown()


def test_open_failure_is_a_one_line_bus_error():
    with pytest.raises(BusError) as exc:
        open_bus(BusConfig(interface="socketcan", channel="nosuchcan9"))
    assert "socketcan channel 'nosuchcan9'" in str(exc.value) and "\n" not in str(exc.value)
