"""holocart's emulated CiA 402 drive against masters we did not write: python `canopen`'s
BaseNode402 (NMT, the power state machine, modes 3 and 9, target velocity, quick stop, faults and
EMCY) and its RemoteNode as a Lely-style configuring master (remapping, heartbeats, NMT reset).

The peers block on the wall clock (their own threads and timeouts), so the drive runs here in
real time: a harness thread steps the motor, polls and ticks the driver at 1 kHz of
`time.monotonic()` (the drive itself starts no thread). The peers' state-change timeouts are
raised to a few seconds: these tests check what happens, never how fast the machine is.
"""

from __future__ import annotations

import struct
import threading
import time
import uuid

import can
import canopen
import pytest
from fakes import FirstOrderMotor

from holocart.firmware.config import load_robot
from holocart.firmware.driver.node import MotorDriver

GENEROUS_S = 5.0
MAX_GAP_S = 0.005     # the emulated drive's clock pauses over host stalls longer than this


class RealTimeDrive:
    """An emulated drive (wheel 0) on a python-can virtual channel, stepped by a harness thread."""

    def __init__(self, channel: str, *sets: str, cfg: str = "configs/mecanum4_cia402.yaml", slot: int = 0):
        self.cfg = load_robot(cfg, list(sets))
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.motor = FirstOrderMotor.from_motor(self.cfg.wheel_motor(slot))
        self.drv = MotorDriver(self.cfg, slot, self.bus, self.motor)
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="drive-harness", daemon=True)

    def _run(self) -> None:
        # the drive's clock follows the wall clock but pauses over host stalls (at most MAX_GAP_S
        # per step, as `holocart drivers --max-gap-ms` does): a loaded test host must not look to
        # the drive like a loop that stopped (a loop-overrun fault) or a silent master
        t0 = time.monotonic()
        wall = 0.0
        now = 0.0
        k = 0
        while not self._stop.is_set():
            k += 1
            while time.monotonic() - t0 < k * 0.001:
                time.sleep(0.0002)
            w = time.monotonic() - t0
            step = min(w - wall, MAX_GAP_S)
            wall = w
            k = max(k, int(w / 0.001))
            now += step
            with self.lock:
                self.motor.step(step)
                self.drv.poll(now)
                self.drv.tick(now)

    def __enter__(self) -> RealTimeDrive:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.bus.shutdown()


@pytest.fixture
def channel() -> str:
    return f"cia402-{uuid.uuid4().hex[:8]}"


def master(channel: str, eds: str, node_id: int = 1, profile: bool = True):
    net = canopen.Network()
    net.connect(interface="virtual", channel=channel)
    node = canopen.BaseNode402(node_id, eds) if profile else canopen.RemoteNode(node_id, eds)
    net.add_node(node)
    for name in ("TIMEOUT_SWITCH_STATE_FINAL", "TIMEOUT_SWITCH_STATE_SINGLE", "TIMEOUT_SWITCH_OP_MODE",
                 "TIMEOUT_CHECK_TPDO", "TIMEOUT_RESET_FAULT"):
        if hasattr(node, name):
            setattr(node, name, GENEROUS_S)
    node.sdo.RESPONSE_TIMEOUT = GENEROUS_S
    return net, node


def wait_for(pred, what: str, timeout: float = GENEROUS_S) -> None:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


def wait_at_target(node, d: RealTimeDrive, target: int, rad_s: float, what: str) -> None:
    """0x606C within 2 % of `target` with statusword bit 10 (target reached), then the drive's own
    estimate at the wheel's `rad_s`: the units 0x606C and 0x60FF are in (a wait, not one reading:
    a host stall is up to a 5 ms step of the drive, a blip of speed)."""
    wait_for(lambda: abs(node.tpdo_values.get(0x606C, 0) - target) <= 0.02 * target
             and node.statusword & 0x0400, what)
    wait_for(lambda: abs(d.drv.speed_rad_s - rad_s) < 0.2, f"the wheel at {rad_s:g} rad/s")


def start_402(net, node, d: RealTimeDrive) -> None:
    """What every BaseNode402 test does after the boot-up: SYNC every 10 ms, NMT start (seen by the
    drive), then the library's own 402 set-up (it reads the TPDO maps)."""
    net.sync.start(0.01)
    node.nmt.state = "OPERATIONAL"
    wait_for(lambda: d.drv.wire.nmt == 0x05, "OPERATIONAL")
    node.setup_402_state_machine()


@pytest.mark.parametrize("mode,code", [("PROFILED VELOCITY", 3), ("CYCLIC SYNCHRONOUS VELOCITY", 9)])
def test_basenode402_brings_the_drive_to_operation_enabled_and_the_target_velocity_is_reached(channel, mode, code):
    with RealTimeDrive(channel, "drivers.cia402.mode=profile_velocity") as d:
        net, node = master(channel, str(d.cfg.drivers.cia402.eds_path()))
        try:
            assert node.nmt.wait_for_heartbeat(GENEROUS_S) == "PRE-OPERATIONAL"
            start_402(net, node, d)
            assert node.is_op_mode_supported(mode) and not node.is_op_mode_supported("PROFILED POSITION")
            node.op_mode = mode
            assert node.op_mode == mode and d.drv.wire.mode == code
            node.state = "OPERATION ENABLED"
            assert node.state == "OPERATION ENABLED" and d.drv.enabled
            target = round(8.0 * d.drv.wire.units.vel_per_rad_s)         # 8 rad/s at the wheel
            node.rpdo_pointers[0x60FF].raw = target
            node.rpdo_pointers[0x60FF].pdo_parent.transmit()
            wait_at_target(node, d, target, 8.0, "0x606C at the target with statusword bit 10")
        finally:
            net.sync.stop()
            net.disconnect()


@pytest.mark.parametrize("option,final", [(2, "SWITCH ON DISABLED"), (6, "QUICK STOP ACTIVE")])
def test_basenode402_quick_stop_honours_0x605a(channel, option, final):
    with RealTimeDrive(channel, f"drivers.cia402.quick_stop_option={option}") as d:
        net, node = master(channel, str(d.cfg.drivers.cia402.eds_path()))
        try:
            node.nmt.wait_for_heartbeat(GENEROUS_S)
            start_402(net, node, d)
            assert node.sdo[0x605A].raw == option
            node.state = "OPERATION ENABLED"
            node.rpdo_pointers[0x60FF].raw = round(10.0 * d.drv.wire.units.vel_per_rad_s)
            node.rpdo_pointers[0x60FF].pdo_parent.transmit()
            wait_for(lambda: d.drv.speed_rad_s > 9.0, "the wheel at speed")
            node.controlword = 0x02                                       # quick stop
            wait_for(lambda: abs(d.drv.speed_rad_s) < 0.2, "the wheel at rest")
            wait_for(lambda: node.state == final, final)
            time.sleep(0.3)                                               # it stays there
            node.check_statusword()
            assert node.state == final and d.drv.enabled == (option == 6)
        finally:
            net.sync.stop()
            net.disconnect()


def test_an_injected_fault_arrives_as_emcy_and_reset_from_fault_works(channel):
    with RealTimeDrive(channel) as d:
        net, node = master(channel, str(d.cfg.drivers.cia402.eds_path()))
        try:
            node.nmt.wait_for_heartbeat(GENEROUS_S)
            start_402(net, node, d)
            node.state = "OPERATION ENABLED"
            with d.lock:
                d.motor.dead_encoder = True                              # the encoder stops counting
                node.rpdo_pointers[0x60FF].raw = round(10.0 * d.drv.wire.units.vel_per_rad_s)
                node.rpdo_pointers[0x60FF].pdo_parent.transmit()
            wait_for(lambda: node.emcy.active, "an EMCY")
            assert node.emcy.active[-1].code == 0x7305                   # encoder
            wait_for(lambda: node.is_faulted(), "FAULT")
            with d.lock:
                d.motor.dead_encoder = False
                node.rpdo_pointers[0x60FF].raw = 0
            node.reset_from_fault()
            assert node.state == "OPERATION ENABLED" and d.drv.enabled
            assert [e.code for e in node.emcy.log][-1] == 0x0000         # the error reset EMCY
        finally:
            net.sync.stop()
            net.disconnect()


def test_a_remote_node_master_remaps_sets_heartbeats_and_the_drive_follows(channel):
    with RealTimeDrive(channel, "drivers.cia402.abort_connection_option=2") as d:
        net, node = master(channel, str(d.cfg.drivers.cia402.eds_path()), profile=False)
        try:
            node.nmt.wait_for_heartbeat(GENEROUS_S)
            # as Lely does from a bus.yml: TPDO1 = statusword + position on every SYNC
            node.tpdo.read()
            tp = node.tpdo[1]
            tp.clear()
            tp.add_variable(0x6041)
            tp.add_variable(0x6064)
            tp.trans_type = 1
            tp.enabled = True
            tp.save()
            # RPDO1 in the other order: target velocity first, then the controlword
            node.rpdo.read()
            rp = node.rpdo[1]
            rp.clear()
            rp.add_variable(0x60FF)
            rp.add_variable(0x6040)
            rp.trans_type = 255
            rp.enabled = True
            rp.save()
            node.sdo[0x1017].raw = 40
            node.sdo[0x1016][1].raw = (100 << 16) | 150                  # watch node 100 (this master), 150 ms
            beats: list[float] = []
            net.subscribe(0x701, lambda _i, data, ts: beats.append(ts) if bytes(data) == b"\x05" else None)
            node.nmt.state = "OPERATIONAL"
            net.sync.start(0.01)
            hb = net.send_periodic(0x764, b"\x05", 0.05)                 # the master's heartbeat
            wait_for(lambda: tp.is_received, "the remapped TPDO1")
            assert len(tp.data) == 6
            sw, _pos = struct.unpack("<Hi", bytes(tp.data))
            assert sw & 0x4F == 0x40                                     # SWITCH ON DISABLED
            wait_for(lambda: len(beats) >= 11, "ten heartbeat periods")
            gaps = sorted(b - a for a, b in zip(beats, beats[1:]))
            assert abs(gaps[len(gaps) // 2] - 0.040) < 0.005             # the median gap: 0x1017 = 40 ms
            # enable through the remapped RPDO1, then lose the master's heartbeat: 0x6007 = 2
            # disables the voltage
            for cw in (0x06, 0x07, 0x0F):
                rp[1].raw = cw
                rp[0].raw = round(4.0 * d.drv.wire.units.vel_per_rad_s)
                rp.transmit()
                wait_for(lambda cw=cw: d.drv.wire._cw == cw, f"controlword 0x{cw:02X} through the new map")
            assert d.drv.enabled
            wait_for(lambda: abs(d.drv.speed_rad_s - 4.0) < 0.2, "the target velocity through the new map")
            emcys: list[int] = []
            net.subscribe(0x081, lambda _i, data, _t: emcys.append(struct.unpack_from("<H", data)[0]))
            hb.stop()
            wait_for(lambda: 0x8130 in emcys, "EMCY 0x8130")
            wait_for(lambda: not d.drv.enabled, "the abort connection reaction")
            assert node.sdo[0x6041].raw & 0x4F == 0x40
            # NMT reset node: exactly one boot-up, then pre-operational heartbeats (0x1017 from the EDS)
            net.sync.stop()
            states: list[bytes] = []
            net.subscribe(0x701, lambda _i, data, _t: states.append(bytes(data)))
            node.nmt.send_command(0x81)
            wait_for(lambda: len(states) >= 4, "heartbeats after the reset")
            assert states[0] == b"\x00" and set(states[1:]) == {b"\x7f"}
        finally:
            net.sync.stop()
            net.disconnect()


def test_the_dual_axis_eds_drives_both_channels_through_one_state_machine(channel):
    cfg = "configs/mecanum4_zlac.yaml"
    with RealTimeDrive(channel, cfg=cfg) as d:
        # wheel 1 (node 1, channel 2) shares the node: its driver is driven through channel 1's
        other_bus = can.Bus(interface="virtual", channel=channel)
        motor2 = FirstOrderMotor.from_motor(d.cfg.wheel_motor(1))
        with d.lock:
            drv2 = MotorDriver(d.cfg, 1, other_bus, motor2)
        net, node = master(channel, str(d.cfg.drivers.cia402.eds_path()))
        try:
            node.nmt.wait_for_heartbeat(GENEROUS_S)
            start_402(net, node, d)
            node.state = "OPERATION ENABLED"
            assert d.drv.enabled and drv2.enabled
            u1, u2 = d.drv.wire.units, drv2.wire.units
            node.sdo[0x60FF][1].raw = u1.velocity(3.0)
            node.sdo[0x60FF][2].raw = u2.velocity(-2.0)
            for _ in range(3000):                      # the second motor is stepped here
                with d.lock:
                    motor2.step(0.001)
                    drv2.tick(d.drv._now)
                if abs(d.drv.speed_rad_s - 3.0) < 0.1 and abs(drv2.speed_rad_s + 2.0) < 0.1:
                    break
                time.sleep(0.001)
            assert abs(node.sdo[0x606C][1].raw - u1.velocity(3.0)) <= 500
            assert abs(node.sdo[0x606C][2].raw - u2.velocity(-2.0)) <= 500
        finally:
            net.sync.stop()
            net.disconnect()
            other_bus.shutdown()


def test_basenode402_enables_an_emulated_drive_built_from_a_vendor_style_eds(channel):
    """tests/data/eds/vendor_style_402.eds: another identity, event-driven default PDOs (RPDO1 =
    controlword + mode, RPDO2 = controlword + target velocity, TPDO1 = statusword + mode display,
    TPDO2 = position + velocity on event timers), heartbeat off until written, modes 1 and 3."""
    eds = "tests/data/eds/vendor_style_402.eds"
    with RealTimeDrive(channel, f"drivers.cia402.eds={eds}", "drivers.cia402.mode=profile_velocity",
                       "drivers.cia402.velocity_units_per_rad_s=1814.3663") as d:
        net, node = master(channel, eds)
        try:
            # as a master boots it: reset communication, the boot-up, then the heartbeat it wants
            node.nmt.send_command(0x82)
            node.nmt.wait_for_bootup(GENEROUS_S)
            assert (node.sdo[0x1018][1].raw, node.sdo[0x1018][2].raw) == (0x000004D2, 0x56440030)
            assert node.sdo[0x1017].raw == 0                              # the EDS's default: no heartbeat
            node.sdo[0x1017].raw = 50
            assert node.nmt.wait_for_heartbeat(GENEROUS_S) == "PRE-OPERATIONAL"
            # of holocart's modes (3, 9) only those the EDS lists (1, 3)
            assert node.sdo[0x6502].raw == 0x00000004
            start_402(net, node, d)
            assert node.is_op_mode_supported("PROFILED VELOCITY")
            assert not node.is_op_mode_supported("CYCLIC SYNCHRONOUS VELOCITY")
            assert 0x6060 in node.rpdo_pointers and node.tpdo[2].trans_type == 255
            node.op_mode = "PROFILED VELOCITY"                            # through RPDO1, as the EDS maps it
            node.state = "OPERATION ENABLED"
            assert node.state == "OPERATION ENABLED" and d.drv.enabled
            target = d.drv.wire.units.velocity(8.0)
            rp2 = node.rpdo_pointers[0x60FF].pdo_parent                   # RPDO2: controlword + target velocity
            rp2[0x6040].raw = 0x0F
            rp2[0x60FF].raw = target
            rp2.transmit()
            wait_at_target(node, d, target, 8.0, "0x606C at the target (TPDO2's event timer)")
        finally:
            net.sync.stop()
            net.disconnect()
