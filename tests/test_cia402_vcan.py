"""The emulated CiA 402 robot on a real SocketCAN bus (vcan0): `holocart drivers` (four emulated
drives and the plant) in one process, python `canopen`'s BaseNode402 as the master in this one.

Run inside User-Mode Linux: ``.ci/uml-vcan python3 -m pytest -m vcan tests/test_cia402_vcan.py -q``.
Inside UML everything is slow, so the drives run at 100 Hz (as tests/test_nodes_vcan.py's nodes)
and the master's state-change timeouts are raised: the test checks what the drive does, not how
fast the host is.
"""

from __future__ import annotations

import subprocess
import threading
import time
from pathlib import Path

import pytest
from rigs import holocart_cmd

from holocart.firmware.config import load_robot
from holocart.firmware.profiles.cia402.units import AxisUnits

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "mecanum4_cia402.yaml"
SETS = ["drivers.loop_rate_hz=100", "plant.step_s=0.005", "motor.encoder_cpr=512",
        "drivers.cia402.mode=profile_velocity"]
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


def test_a_canopen_master_in_another_process_drives_an_emulated_drive_on_vcan0():
    canopen = pytest.importorskip("canopen")
    cfg = load_robot(CONFIG, SETS)
    args = [a for s in SETS for a in ("--set", s)]
    proc = subprocess.Popen([*holocart_cmd(), "drivers", str(CONFIG), "--bus", "socketcan:vcan0", *args,
                             "--spin-us", "0", "--max-gap-ms", "20"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    net = canopen.Network()
    stop = threading.Event()

    def sync() -> None:       # the UML kernel has no CAN_BCM: canopen's SyncProducer cannot run there
        while not stop.wait(0.02):
            net.send_message(0x080, b"")

    ticker = threading.Thread(target=sync, daemon=True)
    try:
        net.connect(interface="socketcan", channel="vcan0")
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
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
