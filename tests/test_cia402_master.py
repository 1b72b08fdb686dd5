"""holocart's CiA 402 master (firmware/profiles/cia402/client.py): against a plain python `canopen`
LocalNode (the library's SDO server and object dictionary, nothing of holocart's), and against
holocart's own emulated drives in a lockstep run, read back from the bus log."""

from __future__ import annotations

import re
import struct

import can
import canopen
from canopen.sdo import SdoAbortedError

from holocart.firmware.config import load_robot
from holocart.firmware.controller.node import MotionController
from holocart.firmware.profiles.cia402.client import pdo_layout
from holocart.sim.cli.main import main

CFG = "configs/mecanum4_cia402.yaml"


class PlainDevice:
    """canopen.LocalNode for node 1 from the shipped EDS, fed by hand from its bus (no notifier
    thread). The library sends no boot-up on a reset communication: the device's application
    (this class) does, once per reset."""

    def __init__(self, channel: str, eds: str):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.net = canopen.Network(self.bus)
        self.node = canopen.LocalNode(1, eds)
        self.node._write_callbacks.remove(self.node.nmt.on_write)    # (no heartbeat thread)
        self.net.add_node(self.node)
        self.frames: list[can.Message] = []

    def poll(self) -> None:
        while (m := self.bus.recv(0.0)) is not None:
            self.frames.append(m)
            self.net.notify(m.arbitration_id, m.data, m.timestamp)
            if m.arbitration_id == 0 and bytes(m.data) in (b"\x82\x01", b"\x81\x01"):
                self.net.send_message(0x701, b"\x00")


def run_master(channel: str, dev: PlainDevice, ticks: int) -> MotionController:
    cfg = load_robot(CFG)
    bus = can.Bus(interface="virtual", channel=channel)
    ctl = MotionController(cfg, bus)
    for k in range(ticks):
        now = k * 0.001
        ctl.poll(now)
        ctl.tick(now)
        dev.poll()
    return ctl


def test_holocarts_master_configures_and_starts_a_plain_canopen_local_node():
    dev = PlainDevice("cia402-plain", "configs/eds/holocart402.eds")
    ctl = run_master("cia402-plain", dev, 80)
    store = dev.node.data_store
    assert struct.unpack("<b", store[0x6060][0])[0] == 9                      # cyclic synchronous velocity
    assert struct.unpack("<h", store[0x605A][0])[0] == 2
    assert struct.unpack("<h", store[0x6007][0])[0] == 3
    assert struct.unpack("<H", store[0x1400][5])[0] == 100                    # RPDO deadline = the watchdog
    assert struct.unpack("<B", store[0x1400][2])[0] == 1                      # synchronous RPDO in CSV
    assert struct.unpack("<I", store[0x1016][1])[0] == (127 << 16) | 300
    assert dev.node.nmt.state == "OPERATIONAL"
    assert ctl.client.counters()["phase"][1] == "run" and ctl.client.sdo_aborts == []
    # the master's cycle: RPDO1 = controlword + target velocity (the EDS map), then SYNC
    ids = [m.arbitration_id for m in dev.frames]
    first = ids.index(0x201)
    assert 0x080 in ids[first:] and all(len(m.data) == 6 for m in dev.frames if m.arbitration_id == 0x201)


def test_an_sdo_abort_fails_the_nodes_boot_with_the_code_as_the_wheels_error():
    dev = PlainDevice("cia402-abort", "configs/eds/holocart402.eds")

    def refuse(index, subindex, od, data):
        if index == 0x6060:
            raise SdoAbortedError(0x06090030)

    dev.node.add_write_callback(refuse)
    ctl = run_master("cia402-abort", dev, 80)
    assert ctl.client.sdo_aborts == [(1, 0x6060, 0, 0x06090030)]
    assert ctl.client.counters()["phase"][1] == "failed"
    slots = [i for i, w in enumerate(ctl.cfg.wheels) if w.node_id == 1]
    assert [ctl.feedback.error[i] for i in slots] == [0x0030]
    assert dev.node.nmt.state != "OPERATIONAL"


_LINE = re.compile(r"\((\d+\.\d+)\) \S+ ([0-9A-F]{3})#([0-9A-F]*)")


def test_a_lockstep_run_boots_enables_estops_and_recovers_the_drives_as_a_canopen_master(tmp_path):
    out = tmp_path / "run"
    assert main(["run", CFG, "--scenario", "configs/scenarios/estop_recover.yaml", "--out", str(out),
                 "--no-plot", "--seed", "0"]) == 0
    frames = []
    t0 = None
    for line in (out / "bus.log").read_text().splitlines():
        m = _LINE.match(line)
        assert m, line
        t = float(m.group(1))
        t0 = t if t0 is None else t0
        frames.append((round(t - t0, 6), int(m.group(2), 16), bytes.fromhex(m.group(3))))
    cfg = load_robot(CFG)
    for plan in pdo_layout(cfg):
        n = plan.node_id
        mine = [(t, i, d) for t, i, d in frames if i in (0x000, 0x700 + n, 0x600 + n, 0x580 + n, 0x200 + n, 0x180 + n)
                and (i != 0 or d[1:] == bytes((n,)))]
        kinds = [(i, d) for _t, i, d in mine]
        # boot: reset communication, boot-up, SDO transfers each answered (no abort), NMT start
        reset = kinds.index((0x000, bytes((0x82, n))))
        start = kinds.index((0x000, bytes((0x01, n))))
        boot = kinds.index((0x700 + n, b"\x00"), reset)
        assert reset < boot < start
        sdo = [d for i, d in kinds[boot:start] if i in (0x600 + n, 0x580 + n)]
        assert sdo and all(d[0] != 0x80 for d in sdo) and len(sdo) % 2 == 0
        assert all(i != 0x200 + n for i, _d in kinds[:start])                # no RPDO before the start
        # controlwords, consecutive repeats dropped: enable, e-stop quick stop, reset edge, enable
        cws: list[int] = []
        for t, i, d in mine:
            if i == 0x200 + n:
                cw = struct.unpack_from("<H", d)[0]
                if not cws or cws[-1] != cw:
                    cws.append(cw)
        assert cws == [0x00, 0x06, 0x07, 0x0F, 0x02, 0x00, 0x80, 0x06, 0x07, 0x0F], cws
        # the drive answers on every SYNC; OPERATION ENABLED within 100 ms of the start
        t_start = mine[start][0]
        oe = next(t for t, i, d in mine if i == 0x180 + n and struct.unpack_from("<H", d)[0] & 0x6F == 0x27)
        assert oe - t_start < 0.1
    syncs = [t for t, i, _d in frames if i == 0x080]
    gaps = [b - a for a, b in zip(syncs, syncs[1:])]     # wire times: arbitration delays each a little
    assert all(abs(g - 0.01) < 0.0005 for g in gaps) and abs((syncs[-1] - syncs[0]) / len(gaps) - 0.01) < 1e-5


def test_a_device_whose_identity_is_not_the_edss_is_refused(tmp_path):
    other = tmp_path / "other.eds"
    other.write_text(open("configs/eds/holocart402.eds").read().replace(
        "ParameterName=Product code\nObjectType=0x7\nDataType=0x0007\nAccessType=ro\nDefaultValue=0x00000402",
        "ParameterName=Product code\nObjectType=0x7\nDataType=0x0007\nAccessType=ro\nDefaultValue=0x00000999"))
    dev = PlainDevice("cia402-identity", str(other))
    ctl = run_master("cia402-identity", dev, 80)
    assert ctl.client.counters()["phase"][1] == "failed"
    assert dev.node.nmt.state != "OPERATIONAL" and 0x6060 not in dev.node.data_store
