"""DJI C620 ESCs on a real SocketCAN bus (vcan0, inside User-Mode Linux): `holocart drivers
configs/mecanum4_dji.yaml --bus socketcan:vcan0` as one process (four emulated ESCs and the plant),
a python-can client written the way RoboMaster chassis code talks to its ESCs (struct-packed
big-endian currents in 0x200, ~100 Hz, then silence) as another, and `candump -L` as a third;
every verdict is read from the capture and its kernel timestamps, the feedback decoded with
rm_control's formulas (restated) and with cantools reading bus/dji/dji-c620.dbc.

Run inside User-Mode Linux: ``.ci/uml-vcan python -m pytest -m vcan tests/test_dji_vcan.py``. UML
is slow (one CPU for every process), so the ESCs run their loop and feedback at 100 Hz with a
plant step to match; for 100 Hz to unwrap the rotor angle (`holocart check` refuses less than
half a rotor turn between frames), the motor gets a low supply (a slow wheel) and the controller
limit goes down with it.
"""

from __future__ import annotations

import struct
import subprocess
import sys
import time
from pathlib import Path

import cantools
import pytest
from vcan_tools import kill_all, read_candump, spawn, start_capture_and_drivers, stop_nodes

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "mecanum4_dji.yaml"
SETS = ["drivers.loop_rate_hz=100", "drivers.dji.feedback_hz=100", "plant.step_s=0.005",
        "motor.supply_voltage_v=2.0", "controller.max_wheel_speed_rad_s=5.0"]
NODE_ARGS = [a for s in SETS for a in ("--set", s)] + ["--spin-us", "0", "--max-gap-ms", "20"]
DEADLINE_S = 60.0
AMPS = 3.0                     # asked of ESCs 1 and 2; ESCs 3 and 4 get -AMPS
STREAM_S = 3.0

#: the client: what a chassis program's CAN task does, on the interface named on its command line
CLIENT = r'''
import struct, sys, time
import can
channel, amps, stream_s = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
bus = can.Bus(interface="socketcan", channel=channel)
seen = set()
end = time.monotonic() + 60
while seen != {1, 2, 3, 4} and time.monotonic() < end:     # every ESC's feedback first
    m = bus.recv(1.0)
    if m is not None and 0x201 <= m.arbitration_id <= 0x204:
        seen.add(m.arbitration_id - 0x200)
raw = round(amps * 16384 / 20)
t_end = time.monotonic() + stream_s
while time.monotonic() < t_end:
    bus.send(can.Message(arbitration_id=0x200, data=struct.pack(">hhhh", raw, raw, -raw, -raw), is_extended_id=False))
    time.sleep(0.01)
bus.shutdown()
print("done", sorted(seen))
'''


def test_a_python_can_chassis_client_drives_the_emulated_c620s_on_vcan0(vcan_channel, tmp_path):
    from holocart.firmware.config import load_robot

    load_robot(CONFIG, SETS)                          # (the settings are a valid robot)
    script = tmp_path / "client.py"
    script.write_text(CLIENT)
    procs: dict[str, subprocess.Popen] = {}
    try:
        cap_path, logs = start_capture_and_drivers(vcan_channel, tmp_path, CONFIG, NODE_ARGS, procs)
        spawn(procs, logs, "client", [sys.executable, str(script), vcan_channel, str(AMPS), str(STREAM_S)], tmp_path)
        assert procs["client"].wait(timeout=DEADLINE_S * 2) == 0, logs["client"].read_text()
        assert "done [1, 2, 3, 4]" in logs["client"].read_text()
        t_quiet = time.monotonic()

        def zeroed() -> bool:          # every ESC's torque current back at 0 after the silence
            frames = read_candump(cap_path)
            t_last = max(t for t, fid, _d in frames if fid == 0x200)
            late = {fid: d for t, fid, d in frames if 0x201 <= fid <= 0x204 and t > t_last + 0.3}
            return len(late) == 4 and all(struct.unpack(">h", d[4:6])[0] == 0 for d in late.values())
        while not zeroed():
            assert procs["drivers"].poll() is None, logs["drivers"].read_text()[-3000:]
            assert time.monotonic() - t_quiet < DEADLINE_S, "the ESCs' currents never went back to 0"
            time.sleep(0.2)
        stop_nodes(procs, logs, ("drivers",))
    finally:
        kill_all(procs)

    frames = read_candump(cap_path)
    db = cantools.database.load_file(str(ROOT / "bus" / "dji" / "dji-c620.dbc"), strict=True)
    cmds = [(t, d) for t, fid, d in frames if fid == 0x200]
    assert len(cmds) > 0.5 * STREAM_S * 100 and all(len(d) == 8 for _t, d in cmds)
    t0, t1 = cmds[0][0], cmds[-1][0]
    for esc_id, sign in ((1, 1), (2, 1), (3, -1), (4, -1)):
        fb = [(t, d) for t, fid, d in frames if fid == 0x200 + esc_id]
        assert all(len(d) == 8 for _t, d in fb)
        for _t, d in fb:
            db.get_message_by_frame_id(0x200 + esc_id).decode(d)          # strict: DLC 8, the DBC's layout
        # ~100 Hz while running
        span = [t for t, _d in fb if t0 <= t <= t1]
        assert len(span) > 0.5 * (t1 - t0) * 100, (esc_id, len(span))
        # rm_control's decoding, restated: angle x 2pi/8192 unwrapped by +-4096 jumps, rpm x 2pi/60
        last = None
        rpm_during = []
        moved = 0.0
        for t, d in fb:
            angle, rpm, cur, _temp = struct.unpack(">HhhB", d[:7])
            if last is not None:
                step = angle - last
                step += -8192 if step > 4096 else 8192 if step < -4096 else 0
                if t0 + 0.5 < t <= t1:
                    moved += step / 8192
            last = angle
            if t0 + 0.5 < t <= t1:
                rpm_during.append(rpm)
                assert abs(cur * 20 / 16384) <= AMPS + 0.01
        assert rpm_during and all(r * sign > 0 for r in rpm_during), (esc_id, rpm_during[:5])
        # the unwrapped angle and the rpm agree: the rotor turned the way the current pushes it, and
        # never further than its rpm takes it over the capture's wall time; it may turn less, since
        # `holocart drivers` pauses its world over host stalls (--max-gap-ms: in UML under load the
        # capture's wall time overstates the drivers' time by up to a quarter, measured)
        mean_rps = sum(rpm_during) / len(rpm_during) / 60
        window = (t1 - (t0 + 0.5))
        expect = mean_rps * window * sign
        assert moved * sign > 1.0 and 0.5 * expect <= moved * sign <= 1.15 * expect, (esc_id, moved, mean_rps)
