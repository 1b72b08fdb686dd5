"""The CiA 402 robot on a real SocketCAN bus (vcan0), both rehearsals of the README:
`holocart drivers` (four emulated drives and the plant) in one process with python `canopen`'s
BaseNode402 as the master in this one; and `holocart drivers` with `holocart controller` (holocart's
CANopen master) as two processes, `holocart twist` as a third, judged from `candump -L`.

Run inside User-Mode Linux: ``.ci/uml-vcan python3 -m pytest -m vcan tests/test_cia402_vcan.py -q``.
Inside UML everything is slow, so the nodes run at 100 Hz (as tests/test_nodes_vcan.py's nodes, a
SYNC every controller tick), supervision and the master's state-change timeouts are raised: the
tests check what the nodes do, not how fast the host is.
"""

from __future__ import annotations

import math
import struct
import subprocess
import threading
import time
from pathlib import Path

import pytest
from vcan_tools import holocart_cmd, read_candump, spawn, start_capture_and_drivers, stop_nodes, stop_all

from holocart.bus.hostframes import host_protocol
from holocart.firmware.config import load_robot
from holocart.firmware.profiles.cia402.units import AxisUnits

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "mecanum4_cia402.yaml"
SETS = ["drivers.loop_rate_hz=100", "plant.step_s=0.005", "motor.encoder_cpr=512",
        "drivers.cia402.mode=profile_velocity"]
NODE_ARGS = ["--spin-us", "0", "--max-gap-ms", "20"]
DEADLINE_S = 30.0
SLOW_S = 20.0


def wait_for(pred, what: str, proc: subprocess.Popen) -> None:
    end = time.monotonic() + DEADLINE_S
    while not pred():
        if proc.poll() is not None:
            pytest.fail(f"holocart drivers exited ({proc.returncode}) while waiting for {what}")
        if time.monotonic() > end:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.05)


def test_a_canopen_master_in_another_process_drives_an_emulated_drive_on_vcan0(vcan_channel, tmp_path):
    canopen = pytest.importorskip("canopen")
    cfg = load_robot(CONFIG, SETS)
    args = [a for s in SETS for a in ("--set", s)] + NODE_ARGS
    procs: dict[str, subprocess.Popen] = {}
    net = canopen.Network()
    stop = threading.Event()

    def sync() -> None:       # the UML kernel has no CAN_BCM: canopen's SyncProducer cannot run there
        while not stop.wait(0.02):
            net.send_message(0x080, b"")

    ticker = threading.Thread(target=sync, daemon=True)
    try:
        _cap, logs = start_capture_and_drivers(vcan_channel, tmp_path, CONFIG, args, procs)
        proc = procs["drivers"]
        net.connect(interface="socketcan", channel=vcan_channel)
        node = canopen.BaseNode402(1, str(cfg.drivers.cia402.eds_path()))
        net.add_node(node)
        for name in ("TIMEOUT_SWITCH_STATE_FINAL", "TIMEOUT_SWITCH_STATE_SINGLE", "TIMEOUT_SWITCH_OP_MODE",
                     "TIMEOUT_CHECK_TPDO", "TIMEOUT_RESET_FAULT"):
            setattr(node, name, SLOW_S)
        node.sdo.RESPONSE_TIMEOUT = SLOW_S
        assert node.nmt.wait_for_heartbeat(DEADLINE_S) == "PRE-OPERATIONAL"
        ticker.start()
        node.nmt.state = "OPERATIONAL"
        wait_for(lambda: node.nmt.state == "OPERATIONAL", "OPERATIONAL heartbeats", proc)
        node.setup_402_state_machine()
        node.op_mode = "PROFILED VELOCITY"
        node.state = "OPERATION ENABLED"
        assert node.state == "OPERATION ENABLED"
        target = AxisUnits(cfg, 0).velocity(5.0)
        node.rpdo_pointers[0x60FF].raw = target
        node.rpdo_pointers[0x60FF].pdo_parent.transmit()
        wait_for(lambda: abs(node.tpdo_values.get(0x606C, 0) - target) <= 0.1 * target
                 and node.statusword & 0x0400, "0x606C at the target with statusword bit 10", proc)
        node.controlword = 0x02
        wait_for(lambda: node.state == "SWITCH ON DISABLED" and abs(node.tpdo_values.get(0x606C, 1)) < 0.1 * target,
                 "the quick stop (0x605A = 2)", proc)
    finally:
        stop.set()
        if ticker.is_alive():
            ticker.join()
        net.disconnect()
        stop_all(procs)
    assert proc.returncode == 0, logs["drivers"].read_text()[-3000:]


#: the second rehearsal at 100 Hz (the controller's and the drivers' loops, the plant step) with a
#: SYNC every other controller tick and the host frames at their defaults: in UML one CPU runs both
#: processes and every frame costs a slow syscall in each of them (the controller reads them all),
#: so fewer frames per second keep both near their rate. Supervision, the RPDO deadline and the
#: heartbeats with room for the stalls of one process while the other runs: each pauses its own
#: clock over its own stalls (--max-gap-ms), so a starved drivers process's heartbeat timer runs
#: slow against the controller's clock
TWO_SETS = ["drivers.loop_rate_hz=100", "plant.step_s=0.005", "motor.encoder_cpr=512",
            "controller.loop_rate_hz=100", "drivers.cia402.sync_period_ms=20", "controller.odometry_rate_hz=20",
            "controller.feedback_timeout_s=1.0", "drivers.watchdog_timeout_s=1.0",
            "drivers.cia402.heartbeat_ms=500", "drivers.cia402.heartbeat_consumer_ms=3000"]
TWIST = (0.1, 0.3, 0.0)          # wheels both ways: front_left and rear_right backwards


def test_holocart_controller_is_the_canopen_master_of_holocart_drivers_on_vcan0(vcan_channel, tmp_path):
    """`holocart drivers` and `holocart controller` with configs/mecanum4_cia402.yaml as two
    processes, `holocart twist ... --config` as a third, candump as a fourth: the master boots every
    node (NMT reset communication, boot-up, SDO configuration, NMT start), ENABLE brings each drive
    to OPERATION ENABLED, the RPDOs carry the inverse kinematics' target velocities and 0x606C
    follows them, ControllerState ACTIVE throughout the twist."""
    cfg = load_robot(CONFIG, TWO_SETS)
    args = [a for s in TWO_SETS for a in ("--set", s)] + NODE_ARGS
    nodes = [w.node_id for w in cfg.wheels]
    hp = host_protocol(cfg.host_id_base)
    state, twist_id = hp["ControllerState"], hp["TwistCommand"].frame_id
    bus = f"socketcan:{vcan_channel}"
    procs: dict[str, subprocess.Popen] = {}
    try:
        cap, logs = start_capture_and_drivers(vcan_channel, tmp_path, CONFIG, args, procs)
        end = time.monotonic() + 2 * DEADLINE_S
        while not {0x700 + n for n in nodes} <= {fid for _t, fid, _d in read_candump(cap)}:   # the drives up
            assert procs["drivers"].poll() is None, logs["drivers"].read_text()[-3000:]
            assert time.monotonic() < end, "the drives sent no heartbeat"
            time.sleep(0.1)
        spawn(procs, logs, "controller", holocart_cmd() + ["controller", str(CONFIG), "--bus", bus, *args], tmp_path)
        # both up and the nodes started: every drive's TPDO1 and the controller's state on the wire
        need = {0x180 + n for n in nodes} | {state.frame_id}
        end = time.monotonic() + 2 * DEADLINE_S
        while not need <= {fid for _t, fid, _d in read_candump(cap)}:
            for name in ("drivers", "controller"):
                assert procs[name].poll() is None, logs[name].read_text()[-3000:]
            assert time.monotonic() < end, "the master did not start the drives"
            time.sleep(0.1)
        r = subprocess.run(holocart_cmd() + ["twist", *map(str, TWIST), "--for", "3", "--bus", bus,
                                             "--config", str(CONFIG)],
                           capture_output=True, text=True, timeout=2 * DEADLINE_S, cwd=ROOT)
        assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
        stop_nodes(procs, logs)
    finally:
        stop_all(procs)
    frames = [(t, fid, d) for t, fid, d in read_candump(cap) if d is not None]
    twists = [t for t, fid, _d in frames if fid == twist_id]
    assert twists, "no TwistCommand on the wire"
    t0, t1 = min(twists), max(twists)
    active = [state.decode(d) for t, fid, d in frames if fid == state.frame_id and t0 + 0.5 < t < t1]
    assert active and {v["state"] for v in active} == {1}, (                # ACTIVE throughout the twist
        [v for v in active if v["state"] != 1][:2], logs["controller"].read_text()[-3000:])
    ik = cfg.kinematics().ik(*TWIST)
    for slot, (w, n) in enumerate(zip(cfg.wheels, nodes)):
        mine = [(t, fid, d) for t, fid, d in frames if fid in (0x700 + n, 0x600 + n, 0x580 + n, 0x200 + n, 0x180 + n)
                or (fid == 0 and d[1:] == bytes((n,)))]
        kinds = [(fid, d) for _t, fid, d in mine]
        # the master's boot: NMT reset communication, the boot-up, SDO transfers each answered, NMT start
        reset = kinds.index((0x000, bytes((0x82, n))))
        boot = kinds.index((0x700 + n, b"\x00"), reset)
        start = kinds.index((0x000, bytes((0x01, n))), boot)
        asked = [d for fid, d in kinds[boot:start] if fid == 0x600 + n]
        answered = [d for fid, d in kinds[boot:start] if fid == 0x580 + n]
        assert asked and len(asked) == len(answered) and all(d[0] != 0x80 for d in answered), (n, answered)
        assert (0x2F, 0x6060, 0, 9) in [struct.unpack_from("<BHBb", d) for d in asked]      # cyclic sync velocity
        assert all(fid != 0x200 + n for fid, _d in kinds[:start])            # no RPDO before the start
        # the drive's TPDO1 (statusword, mode display, velocity): OPERATION ENABLED during the twist
        tpdo = [(t, struct.unpack_from("<Hbi", d)) for t, fid, d in mine if fid == 0x180 + n]
        assert any(sw & 0x6F == 0x27 for _t, (sw, _m, _v) in tpdo), n
        assert all(sw & 0x6F == 0x27 for t, (sw, _m, _v) in tpdo if t0 + 0.5 < t < t1), n
        # the RPDOs of the last second: enable operation and the IK's speed in device units, its sign
        want = round((-1 if w.inverted else 1) * ik[slot] * cfg.wheel_motor(slot).counts_per_wheel_rev / (2 * math.pi))
        rpdo = [struct.unpack("<Hi", d) for t, fid, d in mine if fid == 0x200 + n and t1 - 1.0 < t < t1]
        assert rpdo and all(cw == 0x0F and abs(v - want) <= 1 for cw, v in rpdo), (w.name, want, rpdo[:3])
        # 0x606C follows (the drive's velocity loop on the plant)
        vel = [struct.unpack_from("<i", d, 3)[0] for t, fid, d in mine if fid == 0x180 + n and t1 - 1.0 < t < t1]
        assert vel and sum(vel) / len(vel) == pytest.approx(want, rel=0.1), (w.name, want, vel[:5])
    signs = [math.copysign(1, (-1 if w.inverted else 1) * v) for w, v in zip(cfg.wheels, ik)]
    assert signs == [-1, -1, 1, 1]                      # (the twist: the wheels both ways on the wire)
