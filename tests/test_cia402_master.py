"""holocart's CiA 402 master (firmware/profiles/cia402/client.py): against a plain python `canopen`
LocalNode (the library's SDO server and object dictionary, nothing of holocart's), and against
holocart's own emulated drives in a lockstep run, read back from the bus log."""

from __future__ import annotations

import csv
import math
import re
import struct

import pytest
from canopen.sdo import SdoAbortedError
from rigs import Cia402MasterRig, PlainCia402Device

from holocart.firmware.config import load_robot
from holocart.firmware.driver.lifecycle import DriverState
from holocart.firmware.profiles.cia402.client import pdo_layout
from holocart.sim.cli.main import main

CFG = "configs/mecanum4_cia402.yaml"


def _u(dev: PlainCia402Device, index: int, sub: int = 0, fmt: str = "<I") -> int:
    """The device's current value of an object (what the master wrote, else the EDS's)."""
    return struct.unpack(fmt, dev.node.get_data(index, sub))[0]


def test_holocarts_master_configures_and_starts_a_plain_canopen_local_node():
    with Cia402MasterRig(nodes=(1,)) as r:
        r.run(0.08)
        dev = r.devices[1]
        assert _u(dev, 0x6060, 0, "<b") == 9                                     # cyclic synchronous velocity
        assert _u(dev, 0x605A, 0, "<h") == 2
        assert _u(dev, 0x6007, 0, "<h") == 3
        assert _u(dev, 0x1400, 5, "<H") == 100                                  # RPDO deadline = the watchdog
        assert _u(dev, 0x1400, 2, "<B") == 1                                    # synchronous RPDO in CSV
        assert _u(dev, 0x1016, 1) == (127 << 16) | 300
        assert dev.node.nmt.state == "OPERATIONAL"
        assert r.ctl.client.counters()["phase"][1] == "run" and r.ctl.client.sdo_aborts == []
        # the master's cycle: RPDO1 = controlword + target velocity (the EDS map), then SYNC
        ids = [m.arbitration_id for m in dev.frames]
        first = ids.index(0x201)
        assert 0x080 in ids[first:] and all(len(m.data) == 6 for m in dev.frames if m.arbitration_id == 0x201)


def test_an_sdo_abort_fails_the_nodes_boot_with_the_code_as_the_wheels_error():
    with Cia402MasterRig(nodes=(1,)) as r:
        dev = r.devices[1]

        def refuse(index, subindex, od, data):
            if index == 0x6060:
                raise SdoAbortedError(0x06090030)

        dev.node.add_write_callback(refuse)
        r.run(0.08)
        ctl = r.ctl
        assert ctl.client.sdo_aborts == [(1, 0x6060, 0, 0x06090030)]
        assert ctl.client.counters()["phase"][1] == "failed"
        slots = [i for i, w in enumerate(ctl.cfg.wheels) if w.node_id == 1]
        assert [ctl.feedback.error[i] for i in slots] == [0x0030]
        assert dev.node.nmt.state != "OPERATIONAL"


# --- the whole master against plain devices: ENABLE, a twist, the e-stop, a fault and RESET ---------

def _oe(r: Cia402MasterRig) -> bool:
    return all(d.state == "OPERATION ENABLED" for d in r.devices.values())


def _enabled(r: Cia402MasterRig) -> float:
    """Boot, then ENABLE: the time every device is OPERATION ENABLED."""
    r.run_until("the master's boot of every node", r.booted, 1.0)
    r.command("ENABLE")
    return r.run_until("every device OPERATION ENABLED", lambda: _oe(r), 0.5)


def _changes(values: list[int]) -> list[int]:
    return [v for k, v in enumerate(values) if k == 0 or values[k - 1] != v]


def test_enable_brings_every_plain_device_to_operation_enabled():
    with Cia402MasterRig() as r:
        r.run_until("the master's boot of every node", r.booted, 1.0)
        r.run(0.05)
        assert r.ctl.state_name == "INACTIVE"
        assert {d.state for d in r.devices.values()} == {"READY TO SWITCH ON"}     # shutdown: no torque yet
        t0 = r.t
        r.command("ENABLE")
        r.run(0.3)
        assert r.ctl.state_name == "ACTIVE" and r.ctl.faults == ()
        for n, dev in r.devices.items():
            assert dev.state == "OPERATION ENABLED", (n, dev.states)
            assert [s for t, s in dev.states if t >= t0] == ["SWITCHED ON", "OPERATION ENABLED"]
            assert _changes([cw for _t, cw in dev.controlwords]) == [0x06, 0x07, 0x0F]
            assert _changes([cw for t, cw in dev.controlwords if t >= t0]) == [0x07, 0x0F]    # ENABLE's
            # what the master read: the device's TPDO1 statusword, OPERATION ENABLED (0x0027 of 0x006F)
            tpdo = r.sent(0x180 + n, after=r.t - 0.02)
            assert tpdo and all(struct.unpack_from("<H", d)[0] & 0x006F == 0x0027 for _t, d in tpdo)
        assert r.ctl.driver_states == (int(DriverState.ENABLED),) * 4


@pytest.mark.parametrize("units", [None, 1000.0])
def test_a_twist_reaches_0x60ff_as_the_controllers_inverse_kinematics_in_device_units(units):
    sets = [] if units is None else [f"drivers.cia402.velocity_units_per_rad_s={units}"]
    with Cia402MasterRig(*sets) as r:
        cfg = r.cfg
        _enabled(r)
        twist = (0.3, 0.2, 0.5)
        r.stream(*twist)
        r.run(0.6)
        assert r.ctl.state_name == "ACTIVE", r.ctl.faults
        ik = cfg.kinematics().ik(*twist)
        for slot, w in enumerate(cfg.wheels):
            per_rad_s = units or cfg.wheel_motor(slot).counts_per_wheel_rev / (2 * math.pi)
            want = round((-1 if w.inverted else 1) * ik[slot] * per_rad_s)
            dev = r.devices[w.node_id]
            assert abs(dev.target) > 1000 and abs(dev.target - want) <= 1, (w.name, dev.target, want)
            assert dev.value(0x60FF) == dev.target
            # the RPDO on the wire carries it after the controlword, and the device echoes it in 0x606C
            _t, rpdo = r.sent(0x200 + w.node_id)[-1]
            assert struct.unpack("<Hi", rpdo) == (0x0F, dev.target)
            assert dev.value(0x606C) == dev.target
            # ... which the master reads back as the wheel's speed
            assert r.ctl.wheel_speeds[slot] == pytest.approx(ik[slot], abs=2 / per_rad_s)
        assert len({math.copysign(1, v) for v in ik}) == 2       # (the twist turns wheels both ways)


@pytest.mark.parametrize("option,final", [(2, ["QUICK STOP ACTIVE", "SWITCH ON DISABLED"]),
                                          (6, ["QUICK STOP ACTIVE"])])
def test_the_estop_is_the_quick_stop_command_and_0x605a_says_where_the_device_stops(option, final):
    with Cia402MasterRig(f"drivers.cia402.quick_stop_option={option}") as r:
        _enabled(r)
        r.stream(0.4, 0.0, 0.0)
        r.run(0.3)
        assert all(d.target != 0 for d in r.devices.values())
        t0 = r.t
        r.estop()
        r.run(0.3)
        assert r.ctl.state_name == "FAULT" and "estop" in r.ctl.faults
        for n, dev in r.devices.items():
            assert dev.value(0x605A, 0, "<h") == option                       # as the master wrote it
            cws = _changes([cw for t, cw in dev.controlwords if t >= t0])
            assert cws == [0x02] and cws[0] & 0x0086 == 0x0002, (n, cws)      # the quick stop command
            assert [s for t, s in dev.states if t >= t0] == final, (n, dev.states)
            assert dev.value(0x606C) == 0
            sw = struct.unpack_from("<H", r.sent(0x180 + n)[-1][1])[0]
            assert (sw & 0x006F == 0x0007) if option == 6 else (sw & 0x004F == 0x0040)


def test_reset_after_a_device_fault_is_a_rising_edge_of_controlword_bit_7_and_brings_the_device_back():
    with Cia402MasterRig() as r:
        _enabled(r)
        r.stream(0.3, 0.0, 0.0)
        r.run(0.2)
        dev = r.devices[3]
        dev.fault(0x2310)                                                     # over-current
        r.run_until("the controller's FAULT", lambda: r.ctl.state_name == "FAULT", 0.2)
        r.run(0.1)
        slot = next(i for i, w in enumerate(r.cfg.wheels) if w.node_id == 3)
        assert "driver_error" in r.ctl.faults and r.ctl.driver_errors[slot] == 0x2310
        assert dev.state == "FAULT"
        r.stop_stream()
        t0 = r.t
        r.command("RESET")
        r.run_until("the device out of FAULT", lambda: dev.state != "FAULT", 0.2)
        cws = [cw for t, cw in dev.controlwords if t >= t0]
        k = next(i for i, cw in enumerate(cws) if cw & 0x80)
        assert k > 0 and not cws[k - 1] & 0x80                               # the rising edge of bit 7
        assert dev.state == "SWITCH ON DISABLED"
        r.run(0.1)
        assert r.ctl.state_name == "INACTIVE" and r.ctl.driver_errors[slot] == 0           # the EMCY error reset
        r.command("ENABLE")
        r.run_until("every device OPERATION ENABLED again", lambda: _oe(r), 0.5)
        r.stream(0.3, 0.0, 0.0)
        r.run(0.3)
        assert r.ctl.state_name == "ACTIVE" and r.ctl.faults == ()
        assert dev.target != 0 and dev.value(0x606C) == dev.target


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
    with Cia402MasterRig(eds=other, nodes=(1,)) as r:
        r.run(0.08)
        dev = r.devices[1]
        assert r.ctl.client.counters()["phase"][1] == "failed"
        assert dev.node.nmt.state != "OPERATIONAL" and 0x6060 not in dev.node.data_store


# --- an EDS that is not holocart's (tests/data/eds/vendor_style_402.eds) --------------------------
VENDOR = "tests/data/eds/vendor_style_402.eds"
VENDOR_SETS = (f"drivers.cia402.eds={VENDOR}", "drivers.cia402.mode=profile_velocity",
               "drivers.cia402.velocity_units_per_rad_s=1814.3663")


def test_holocarts_master_boots_and_enables_plain_devices_from_a_vendor_style_eds():
    with Cia402MasterRig(*VENDOR_SETS) as r:
        r.command("ENABLE")                               # at power-up, while the nodes still boot
        r.run_until("every device OPERATION ENABLED", lambda: _oe(r), 1.0)
        assert r.ctl.client.sdo_aborts == [] and r.booted()
        r.stream(0.3, 0.2, 0.5)
        r.run(0.6)
        assert r.ctl.state_name == "ACTIVE" and r.ctl.faults == ()
        ik = r.cfg.kinematics().ik(0.3, 0.2, 0.5)
        for slot, w in enumerate(r.cfg.wheels):
            dev = r.devices[w.node_id]
            assert abs(dev.target - round((-1 if w.inverted else 1) * ik[slot] * 1814.3663)) <= 1
            assert r.ctl.wheel_speeds[slot] == pytest.approx(ik[slot], abs=2 / 1814.3663)
            # what the master wrote: 0x1017 (the EDS's is 0), TPDO1..3 within 2-entry records, on SYNC
            assert _u(dev, 0x1017, 0, "<H") == 100
            maps = [[_u(dev, 0x1A00 + k, s) >> 16 for s in range(1, _u(dev, 0x1A00 + k, 0, "<B") + 1)]
                    for k in range(3)]
            assert maps == [[0x6041, 0x6061], [0x606C, 0x6064], [0x6077]]
            assert [_u(dev, 0x1800 + k, 1) for k in range(4)] == [0x181 + 0x100 * k + w.node_id - 1
                                                                  for k in range(3)] + [0xC0000480 + w.node_id]
            assert [_u(dev, 0x1800 + k, 2, "<B") for k in range(3)] == [1, 1, 1]
            assert _u(dev, 0x1401, 1) & 0x80000000                       # the EDS's RPDO2 switched off
            assert struct.unpack_from("<H", r.sent(0x180 + w.node_id)[-1][1])[0] & 0x6F == 0x27


def test_an_enable_during_the_boot_waits_for_it_and_an_absent_node_still_faults():
    with Cia402MasterRig(*VENDOR_SETS, nodes=(1, 2, 3)) as r:        # node 4 never answers
        r.command("ENABLE")
        r.run(0.5)
        assert r.ctl.state_name == "ACTIVE"                             # (within boot_timeout_s of the ENABLE)
        assert all(d.state == "OPERATION ENABLED" for d in r.devices.values())
        t = r.run_until("the controller's FAULT", lambda: r.ctl.state_name == "FAULT", 1.0)
        assert "feedback_timeout" in r.ctl.faults
        assert r.cfg.drivers.cia402.boot_timeout_s < t <= r.cfg.drivers.cia402.boot_timeout_s + 0.1


def test_a_lockstep_run_of_holocarts_own_drives_from_a_vendor_style_eds_recovers_from_an_estop(tmp_path):
    out = tmp_path / "run"
    args = [a for s in VENDOR_SETS for a in ("--set", s)]
    assert main(["run", CFG, "--scenario", "configs/scenarios/estop_recover.yaml", "--out", str(out),
                 "--no-plot", "--seed", "0", *args]) == 0
    frames = [(int(m.group(2), 16), bytes.fromhex(m.group(3)))
              for m in map(_LINE.match, (out / "bus.log").read_text().splitlines()) if m]
    requests = [struct.unpack_from("<BHB", d) for i, d in frames if 0x601 <= i <= 0x604]
    answers = [d for i, d in frames if 0x581 <= i <= 0x584]
    assert (0x2B, 0x1017, 0) in requests                                  # the heartbeat the EDS lacks, written
    assert not [r for r in requests if r[1:] == (0x1400, 5)]             # no RPDO event timer: not written
    assert answers and not [d for d in answers if d[0] == 0x80]           # no SDO abort
    # ENABLE at 0 s, during the boot (about 55 ms of SDO transfers): ACTIVE from then to the e-stop
    with open(out / "telemetry.csv") as f:
        states = {round(float(row["t"]), 3): row["state"] for row in csv.DictReader(f)}
    assert {v for t, v in states.items() if 0.0 < t < 0.5} == {"1"} and states[1.0] == "2"
