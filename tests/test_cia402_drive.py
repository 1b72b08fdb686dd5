"""The emulated CiA 402 drive (firmware/profiles/cia402/driver.py) frame by frame, on a recording bus
and a stepped clock: NMT and boot-up, heartbeats, SDO, the PDO engine (SYNC, remapping on start),
the power state machine, quick stop, faults and EMCY, the heartbeat consumer. Every frame it sends
is checked as a CANopen master would read it."""

from __future__ import annotations

import struct
import threading

import pytest

from holocart.firmware.errors import ProtocolError
from holocart.firmware.profiles.cia402 import objects as o
from holocart.firmware.profiles.cia402.driver import NoThreadsNetwork
from holocart.firmware.profiles.cia402.objects import State

from rigs import CIA402_EMCY as EMCY
from rigs import CIA402_HB as HB
from rigs import CIA402_RPDO1 as RPDO1
from rigs import CIA402_TPDO1 as TPDO1
from rigs import CIA402_TPDO2 as TPDO2
from rigs import Cia402DriveRig as Rig
from rigs import can_frame as msg



def test_exactly_one_boot_up_then_pre_operational_heartbeats_at_the_producer_time():
    r = Rig()
    r.step(n=350)
    hb = r.sent(HB)
    assert [bytes(m.data) for m in hb] == [b"\x00", b"\x7f", b"\x7f", b"\x7f"]
    assert [round(m.timestamp, 3) for m in hb] == [0.0, 0.1, 0.2, 0.3]
    assert r.wire.nmt == o.NMT_PREOP


def test_nmt_reset_node_and_reset_communication_each_give_one_boot_up_and_the_eds_values_back():
    r = Rig()
    r.step(n=5)
    assert r.sdo_write(o.PRODUCER_HB, 0, struct.pack("<H", 50))[0] == 0x60
    r.start()
    r.step(n=120)
    assert bytes(r.sent(HB)[-1].data) == b"\x05"
    for cs in (0x82, 0x81):
        r.log.clear()
        r.step(msg(0, bytes((cs, 0))), n=250)         # node 0: every node
        assert [bytes(m.data) for m in r.sent(HB)] == [b"\x00", b"\x7f", b"\x7f"]   # 100 ms again: the EDS value
        assert r.wire.nmt == o.NMT_PREOP and r.sent(TPDO1) == []


def test_malformed_nmt_is_counted_not_raised_and_other_nodes_commands_are_ignored():
    r = Rig()
    r.step(msg(0, b"\x01"), msg(0, bytes((0x01, 7))), n=3)
    assert r.drv.rejected["bad_dlc"] == 1 and r.drv.rejected["handler_error"] == 0
    assert r.wire.nmt == o.NMT_PREOP


def test_no_thread_is_started_and_canopens_periodic_send_is_refused():
    before = threading.active_count()
    r = Rig()
    r.step(n=5)
    r.sdo_write(o.PRODUCER_HB, 0, struct.pack("<H", 20))      # canopen would start a heartbeat thread here
    r.start()
    r.sync(3)
    r.step(n=100)
    assert threading.active_count() == before
    assert isinstance(r.wire.net, NoThreadsNetwork)
    with pytest.raises(RuntimeError, match="periodic"):
        r.wire.net.send_periodic(0x701, b"\x05", 0.1)
    assert len(r.sent(HB)) >= 5    # the heartbeats came from the tick instead


def test_identity_supported_modes_and_an_unsupported_mode_over_sdo():
    r = Rig()
    r.step(n=2)
    assert r.sdo_read(o.DEVICE_TYPE) == 0x00020192
    assert r.sdo_read(o.IDENTITY, 1) == 0x484C4354
    assert r.sdo_read(o.SUPPORTED) == (1 << 2) | (1 << 8)          # PV (3) and CSV (9), nothing else
    answer = r.sdo_write(o.MODE, 0, b"\x01")                          # profile position: not emulated
    assert answer[0] == 0x80 and struct.unpack_from("<I", answer, 4)[0] == 0x06090030
    assert r.sdo_write(o.MODE, 0, b"\x09")[0] == 0x60
    assert r.sdo_read(o.MODE_DISPLAY) & 0xFF == 9


def test_tpdos_follow_sync_and_a_masters_remapping_in_pre_operational():
    r = Rig()
    r.step(n=2)
    r.sync(2)
    assert r.sent(TPDO1) == []                   # pre-operational: no PDOs
    # remap TPDO2 to statusword + position, every 2nd SYNC (as Lely does from a bus.yml)
    for index, sub, data in ((0x1801, 1, struct.pack("<I", 0x80000000 | TPDO2)), (0x1A01, 0, b"\0"),
                             (0x1A01, 1, struct.pack("<I", 0x60410010)), (0x1A01, 2, struct.pack("<I", 0x60640020)),
                             (0x1A01, 0, b"\x02"), (0x1801, 2, b"\x02"), (0x1801, 1, struct.pack("<I", TPDO2))):
        assert r.sdo_write(index, sub, data)[0] == 0x60
    r.start()
    r.sync(6)
    assert len(r.sent(TPDO1)) == 6 and len(r.sent(TPDO2)) == 3
    assert all(len(m.data) == 6 for m in r.sent(TPDO2))
    sw, pos = struct.unpack("<Hi", r.sent(TPDO2)[-1].data)
    assert o.state_of(sw) == State.SWITCH_ON_DISABLED and pos == 0


def test_the_power_state_machine_to_operation_enabled_and_a_velocity_in_device_units():
    r = Rig("drivers.cia402.mode=profile_velocity")
    r.step(n=2)
    r.start()
    states = []
    for cw in (0x06, 0x07, 0x0F):
        r.rpdo(cw)
        r.sync()
        states.append(o.state_of(r.statusword()))
    assert states == [State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED]
    assert r.drv.enabled
    target = round(5.0 * r.wire.units.vel_per_rad_s)                  # 5 rad/s at the wheel
    assert r.sdo_write(o.MODE, 0, b"\x03")[0] == 0x60
    r.rpdo(0x0F, target)
    for _ in range(150):
        r.step(n=9)
        r.sync()
    sw = r.statusword()
    vel = struct.unpack_from("<i", r.sent(TPDO1)[-1].data, 3)[0]
    assert abs(vel - target) <= 500 and sw & o.TARGET_REACHED         # 0x606D: window 500
    assert abs(r.drv.speed_rad_s - 5.0) < 0.05


def test_quick_stop_option_2_ramps_then_switch_on_disabled_and_option_6_holds_quick_stop_active():
    for option, final in ((2, State.SWITCH_ON_DISABLED), (6, State.QUICK_STOP_ACTIVE)):
        r = Rig(f"drivers.cia402.quick_stop_option={option}")
        r.step(n=2)
        r.start()
        for cw in (0x06, 0x07, 0x0F):
            r.rpdo(cw)
        r.rpdo(0x0F, round(10.0 * r.wire.units.vel_per_rad_s))
        r.step(n=200)
        assert r.drv.speed_rad_s > 9.0
        r.rpdo(0x02, round(10.0 * r.wire.units.vel_per_rad_s))
        r.sync()
        assert o.state_of(r.statusword()) == State.QUICK_STOP_ACTIVE
        # 0x6085 is the drivers' stop ramp: 200 rad/s² stops 10 rad/s in 50 ms (plus the loop's lag)
        r.step(n=80)
        assert abs(r.drv.speed_rad_s) < 0.3
        r.step(n=200)
        r.sync()
        assert o.state_of(r.statusword()) == final
        assert r.drv.enabled == (option == 6)


def test_a_fault_goes_through_fault_reaction_to_fault_with_an_emcy_and_a_reset_edge_clears_it():
    r = Rig()
    r.step(n=2)
    r.start()
    for cw in (0x06, 0x07, 0x0F):
        r.rpdo(cw)
    r.drv.estop()                             # a latched driver fault (stop mode: ramp)
    r.step(n=2)
    assert r.wire.state in (State.FAULT_REACTION_ACTIVE, State.FAULT)
    code, register = struct.unpack_from("<HB", r.sent(EMCY)[-1].data)
    assert code == 0x9000 and register & 0x01
    r.step(n=400)
    r.sync()
    assert o.state_of(r.statusword()) == State.FAULT
    assert r.sdo_read(o.ERROR_CODE) & 0xFFFF == 0x9000
    r.rpdo(0x80)                              # the rising edge of bit 7 (after 0x0F)
    assert r.wire.state == State.SWITCH_ON_DISABLED and not r.drv.faulted
    assert struct.unpack_from("<H", r.sent(EMCY)[-1].data)[0] == 0x0000
    r.rpdo(0x80)                              # held high: no second reset, nothing changes
    assert len([m for m in r.sent(EMCY) if m.data[:2] == b"\0\0"]) == 1


def test_master_heartbeat_loss_gives_emcy_8130_and_the_abort_connection_reaction():
    r = Rig("drivers.cia402.abort_connection_option=3")
    r.step(n=2)
    r.sdo_write(o.CONSUMER_HB, 1, struct.pack("<I", (127 << 16) | 50))
    r.start()
    for cw in (0x06, 0x07, 0x0F):
        r.rpdo(cw)
    for _ in range(5):                        # the master's heartbeat every 20 ms: fine
        r.step(msg(0x77F, b"\x05"), n=20)
    assert r.sent(EMCY) == [] and r.wire.state == State.OPERATION_ENABLED
    r.step(n=60)                              # silent for 80 ms > 50 ms
    assert struct.unpack_from("<H", r.sent(EMCY)[-1].data)[0] == 0x8130
    assert r.wire.state in (State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED)


def test_a_short_rpdo_is_dropped_with_emcy_8210_and_feeds_nothing():
    r = Rig()
    r.step(n=2)
    r.start()
    r.step(msg(RPDO1, b"\x06\x00"))
    assert r.wire.state == State.SWITCH_ON_DISABLED
    assert struct.unpack_from("<H", r.sent(EMCY)[-1].data)[0] == 0x8210


def test_an_eds_without_the_velocity_objects_is_refused_in_one_line(tmp_path):
    text = open("configs/eds/holocart402.eds").read()
    bad = tmp_path / "bad.eds"
    bad.write_text(text.replace("[60FF]", "[2FFF]"))
    with pytest.raises(ProtocolError) as e:
        o.load_od(bad, 1)
    assert "0x60FF target velocity" in str(e.value) and "\n" not in str(e.value)
    junk = tmp_path / "junk.eds"
    junk.write_text("[1000]\nObjectType=banana\n")
    with pytest.raises(ProtocolError) as e:
        o.load_od(junk, 1)
    assert str(e.value).startswith(f"{junk}: not a readable EDS") and "\n" not in str(e.value)


def test_event_driven_tpdos_follow_their_event_timer_and_a_statusword_change_within_the_inhibit_time():
    r = Rig()
    r.step(n=2)
    for index, sub, data in ((0x1800, 2, b"\xff"), (0x1800, 5, struct.pack("<H", 20)),      # every 20 ms
                             (0x1800, 3, struct.pack("<H", 50))):                           # >= 5 ms apart
        assert r.sdo_write(index, sub, data)[0] == 0x60
    r.start()
    r.step(n=100)
    times = [round(m.timestamp, 3) for m in r.sent(TPDO1)]
    assert len(times) == 6 and all(abs(b - a - 0.020) < 1e-6 for a, b in zip(times[1:], times[2:]))
    r.log.clear()
    r.step(n=6)                                # past the inhibit time of the last timed one (t = 0.1 s)
    t_change = r.t
    r.rpdo(0x06)                               # the statusword changes: sent at once, no SYNC needed
    first = r.sent(TPDO1)[-1]
    assert o.state_of(struct.unpack_from("<H", first.data)[0]) == State.READY_TO_SWITCH_ON
    assert round(first.timestamp, 6) == round(t_change, 6)
    r.rpdo(0x07)                               # changes again 1 ms later: held back by the inhibit time
    r.step(n=10)
    second = [m.timestamp for m in r.sent(TPDO1) if struct.unpack_from("<H", m.data)[0] & 0x6F == 0x23][0]
    assert round(second - first.timestamp, 6) == 0.005


def test_a_synchronous_rpdo_takes_effect_at_the_next_sync():
    r = Rig()
    r.step(n=2)
    assert r.sdo_write(0x1400, 2, b"\x01")[0] == 0x60
    r.start()
    r.rpdo(0x06)
    r.step(n=5)
    assert r.wire.state == State.SWITCH_ON_DISABLED       # received, not yet applied
    r.sync()
    assert r.wire.state == State.READY_TO_SWITCH_ON


def test_profile_velocity_follows_the_profile_acceleration_and_deceleration():
    r = Rig("drivers.cia402.mode=profile_velocity")
    r.step(n=2)
    u = r.wire.units
    accel, decel = round(20.0 * u.vel_per_rad_s), round(50.0 * u.vel_per_rad_s)      # 20 and 50 rad/s²
    assert r.sdo_write(o.ACCEL, 0, struct.pack("<I", accel))[0] == 0x60
    assert r.sdo_write(o.DECEL, 0, struct.pack("<I", decel))[0] == 0x60
    r.start()
    for cw in (0x06, 0x07, 0x0F):
        r.rpdo(cw)
    r.rpdo(0x0F, u.velocity(10.0))
    ax = r.wire.axes()[1]
    r.step(n=249)                                  # 0.25 s at 20 rad/s² from the tick the target came
    assert abs(ax.cmd_rad_s - 5.0) < 0.03
    r.step(n=300)
    assert ax.cmd_rad_s == pytest.approx(10.0, abs=1e-3)        # (the target in whole device units)
    r.rpdo(0x0F, 0)
    r.step(n=99)                                   # 0.1 s at 50 rad/s²
    assert abs(ax.cmd_rad_s - 5.0) < 0.06


def test_a_constant_csv_target_is_reached_with_the_rpdo_deadline_off():
    # the driver's reference must move although its watchdog is off (RPDO1's event timer 0) and
    # the target never changes (it came with the controlword, before OPERATION ENABLED)
    r = Rig("drivers.cia402.mode=cyclic_sync_velocity")
    r.step(n=2)
    r.start()
    target = r.wire.units.velocity(4.0)
    for cw in (0x06, 0x07, 0x0F):
        r.rpdo(cw, target)
    r.step(n=300)
    assert r.drv.watchdog.timeout_s == float("inf") and abs(r.drv.speed_rad_s - 4.0) < 0.1


def test_a_filtered_bus_gets_only_the_drives_own_frames_not_the_other_nodes():
    """Wired as `holocart drivers` wires it on SocketCAN (sim.bench.nodes.accept_only_own_frames),
    the drive re-programs the filters as it (re)binds: NMT, SYNC, its SDO and RPDOs (and the
    heartbeats 0x1016 watches) pass; the other drives' PDOs, SDOs, heartbeats and EMCYs stay in the
    kernel."""
    r = Rig()
    r.bus.set_filters(r.drv.acceptance_filters())
    assert 0x182 in {f["can_id"] for f in r.bus.filters}                  # (at first: what the node handles)
    r.step(msg(0, b"\x82\x01"))                                             # reset communication: rebound
    r.step(n=2)
    r.start()
    passed = {f["can_id"] for f in r.bus.filters}
    assert {0x000, 0x080, 0x601, RPDO1} <= passed
    others = {base + n for n in (2, 3, 4) for base in (0x080, 0x180, 0x200, 0x280, 0x580, 0x600, 0x700)}
    assert not passed & others
    # on a bus that filters nothing the other nodes' frames are still ignored, not rejected
    r.bus.set_filters(None)
    r.step(msg(0x182, bytes(7)), msg(0x702, b"\x05"))
    assert r.drv.rejected_since(0) == 0 and r.drv.rx_ignored >= 2


def _abort_code(answer: bytes) -> int | None:
    return struct.unpack_from("<I", answer, 4)[0] if answer[0] == 0x80 else None


def test_a_restricted_or_ill_formed_sync_or_emcy_cob_id_is_refused_and_nmt_still_works():
    """COB-ID SYNC 0x000 is NMT's id: accepted, the drive would take every NMT command for a SYNC
    and could never be reset again. CiA 301 refuses restricted ids (and SYNC generation, bit 30,
    which this drive cannot do) with abort 0x06090030, and nothing changes."""
    r = Rig()
    r.step(n=2)
    for index, value in ((o.COB_SYNC, 0x000), (o.COB_SYNC, 0x701), (o.COB_SYNC, 0x40000080), (o.COB_SYNC, 0x20000080),
                         (o.COB_EMCY, 0x000), (o.COB_EMCY, 0x601)):
        assert _abort_code(r.sdo_write(index, 0, struct.pack("<I", value))) == 0x06090030, hex(value)
    assert r.sdo_read(o.COB_SYNC) == 0x080 and r.sdo_write(o.COB_EMCY, 0, struct.pack("<I", 0x80000000))[0] == 0x60
    r.log.clear()
    r.step(msg(0, b"\x81\x01"), n=150)                          # NMT reset node still resets it
    assert [bytes(m.data) for m in r.sent(HB)] == [b"\x00", b"\x7f"]
    assert r.sdo_write(o.COB_SYNC, 0, struct.pack("<I", 0x090))[0] == 0x60       # a free id is taken
    r.start()
    r.step(msg(0x090), n=2)
    assert len(r.sent(TPDO1)) == 1                              # and SYNC is heard there


def test_pdo_cob_ids_follow_cia_301_restricted_ids_changes_only_while_off_and_a_mapping_first():
    r = Rig()
    r.step(n=2)
    rpdo1 = struct.unpack("<I", struct.pack("<I", RPDO1))[0]
    for value in (0x000, 0x601, 0x702, rpdo1 + 1, 0x1000_0000 | rpdo1):  # restricted; new id while on; bits 11-29
        assert _abort_code(r.sdo_write(o.RPDO_COM, 1, struct.pack("<I", value))) == 0x06090030, hex(value)
    assert _abort_code(r.sdo_write(0x1803, 1, struct.pack("<I", 0x481))) == 0x06090030   # TPDO4: no mapping
    assert r.sdo_write(o.RPDO_COM, 1, struct.pack("<I", 0x80000000 | rpdo1))[0] == 0x60  # off ...
    assert r.sdo_write(o.RPDO_COM, 1, struct.pack("<I", 0x80000000 | 0x000))[0] == 0x60  # (off: any id)
    assert r.sdo_write(o.RPDO_COM, 1, struct.pack("<I", 0x2A0))[0] == 0x60               # ... a new id, on
    r.start()
    assert r.wire.nmt == o.NMT_OPERATIONAL and 0x2A0 in r.drv.raw_handlers and r.drv.raw_handlers[0] == r.wire._on_nmt


def test_a_mapping_the_drive_cannot_run_is_refused_when_written_and_nmt_start_still_works():
    """The drive maps whole bytes of mappable objects, at most 64 bits per PDO, and a mapping
    changes only with its PDO off and sub-index 0 at 0 (CiA 301): each breach is an SDO abort, so
    no master can leave the drive with maps it fails to start on."""
    r = Rig()
    r.step(n=2)
    tpdo2 = struct.pack("<I", TPDO2)
    assert _abort_code(r.sdo_write(0x1A01, 0, b"\0")) == 0x06010000                   # the PDO is on
    assert r.sdo_write(0x1801, 1, struct.pack("<I", 0x80000000 | TPDO2))[0] == 0x60
    assert _abort_code(r.sdo_write(0x1A01, 1, struct.pack("<I", 0x60410010))) == 0x06010000  # sub 0 not 0
    assert r.sdo_write(0x1A01, 0, b"\0")[0] == 0x60
    for entry in (0x6041000F, 0x60410020, 0x10000020, 0x12340010, 0x60410000):   # 15 bits; too long;
        # (not mappable; no such object; no bits)
        assert _abort_code(r.sdo_write(0x1A01, 1, struct.pack("<I", entry))) == 0x06040041, hex(entry)
    for k, entry in enumerate((0x60640020, 0x606C0020, 0x60410010), start=1):        # 80 bits in all
        assert r.sdo_write(0x1A01, k, struct.pack("<I", entry))[0] == 0x60
    assert _abort_code(r.sdo_write(0x1A01, 0, b"\x03")) == 0x06040042
    assert r.sdo_write(0x1A01, 0, b"\x02")[0] == 0x60 and r.sdo_write(0x1801, 1, tpdo2)[0] == 0x60
    r.start()
    r.sync(2)
    assert r.wire.nmt == o.NMT_OPERATIONAL and [len(m.data) for m in r.sent(TPDO2)] == [8, 8]
    assert r.drv.rejected_since(0) == 0


def test_sdo_segments_without_a_transfer_and_block_downloads_are_aborted_and_counted(caplog):
    """python canopen's server raises (and logs a traceback) on a segment when no transfer is in
    progress: the drive answers those, and block downloads, with abort 0x05040001 itself, counts
    them, and a real segmented download still works."""
    r = Rig()
    r.step(n=2)
    with caplog.at_level("WARNING"):
        for request in (b"\x00" + bytes(7), b"\x60" + bytes(7), struct.pack("<BHB4x", 0xC6, o.PRODUCER_HB, 0)):
            r.step(msg(0x601, request))
            assert _abort_code(bytes(r.sent(0x581)[-1].data)) == 0x05040001, request.hex()
    assert r.drv.rejected["bad_command"] == 3 and not [x for x in caplog.records if x.levelname == "ERROR"]
    r.step(msg(0x601, struct.pack("<BHBI", 0x21, o.PRODUCER_HB, 0, 2)))           # segmented, 2 bytes
    assert bytes(r.sent(0x581)[-1].data)[0] == 0x60
    r.step(msg(0x601, bytes((0x0B, 0x32, 0x00)) + bytes(5)))                       # the last segment
    assert bytes(r.sent(0x581)[-1].data)[0] == 0x20 and r.sdo_read(o.PRODUCER_HB) == 50
    r.step(msg(0x601, b"\x00" + bytes(7)))                                         # that transfer is over
    assert _abort_code(bytes(r.sent(0x581)[-1].data)) == 0x05040001 and r.drv.rejected["bad_command"] == 4


def test_nmt_start_on_maps_it_cannot_run_leaves_the_node_pre_operational_counted():
    """Maps that bypassed the SDO checks (written into the dictionary directly): NMT start is
    refused with a warning and a count, the node stays PRE-OPERATIONAL, nothing raises."""
    r = Rig()
    r.step(n=2)
    r.wire.local.data_store.setdefault(0x1A01, {})[1] = struct.pack("<I", 0x6041000F)
    r.start()
    assert r.wire.nmt == o.NMT_PREOP and r.drv.rejected["bad_value"] == 1 and r.drv.rejected["handler_error"] == 0
    del r.wire.local.data_store[0x1A01][1]
    r.start()
    assert r.wire.nmt == o.NMT_OPERATIONAL
