"""ODrive CAN Simple on a real SocketCAN bus (vcan0, inside User-Mode Linux): `holocart drivers
configs/mecanum4_odrive.yaml --bus socketcan:vcan0` as one process, a python-can client written
the way ODrive's own examples are (struct-packed frames: a 4-byte Set_Axis_State, '<ff'
Set_Input_Vel every 50 ms, an RTR Get_Encoder_Estimates, then silence) as another, and
`candump -L` as a third; every verdict is read from the capture and its kernel timestamps.

Run inside User-Mode Linux: ``.ci/uml-vcan python -m pytest -m vcan tests/test_odrive_vcan.py``.
UML is slow (one CPU for every process, ~270 us per frame), so the emulated axes run their loop
at 100 Hz with a plant step to match and a coarser encoder (as tests/test_nodes_vcan.py does);
every wait polls the capture against a generous deadline.
"""

from __future__ import annotations

import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from odrive_rig import peer_db
from vcan_tools import holocart_cmd, kill_all, read_candump, spawn, start_capture_and_drivers, stop_nodes

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "mecanum4_odrive.yaml"
WATCHDOG_S = 0.5
SETS = ["drivers.loop_rate_hz=100", "plant.step_s=0.005", "motor.encoder_cpr=1024",
        f"drivers.odrive.watchdog_timeout_s={WATCHDOG_S}"]
NODE_ARGS = [a for s in SETS for a in ("--set", s)] + ["--spin-us", "0", "--max-gap-ms", "20"]
DEADLINE_S = 60.0
VEL = 3.0                     # turns/s asked of every axis (negative on the inverted wheels')
#: a `candump -L` line, data or remote frame: "(1700000000.123456) vcan0 123#DEADBEEF" / "123#R"

#: the client: ODrive's can_simple.py way, on the interface named on its command line
CLIENT = r'''
import struct, sys, time
import can
channel, nodes, signs, vel, stream_s = sys.argv[1], [int(n) for n in sys.argv[2].split(",")], \
    [float(s) for s in sys.argv[3].split(",")], float(sys.argv[4]), float(sys.argv[5])
bus = can.Bus(interface="socketcan", channel=channel)
seen = set()
end = time.monotonic() + 60
while seen != set(nodes) and time.monotonic() < end:      # a heartbeat of every axis first
    m = bus.recv(1.0)
    if m is not None and m.arbitration_id & 0x1F == 0x01:
        seen.add(m.arbitration_id >> 5)
for n in nodes:
    bus.send(can.Message(arbitration_id=n << 5 | 0x18, data=b"\x00", is_extended_id=False))
    bus.send(can.Message(arbitration_id=n << 5 | 0x07, data=struct.pack("<I", 8), is_extended_id=False))
armed = set()
while armed != set(nodes) and time.monotonic() < end:     # wait for CLOSED_LOOP_CONTROL
    for n, s in zip(nodes, signs):
        bus.send(can.Message(arbitration_id=n << 5 | 0x0D, data=struct.pack("<ff", s * vel, 0.0),
                             is_extended_id=False))
    t = time.monotonic() + 0.05
    while time.monotonic() < t:
        m = bus.recv(0.01)
        if m is not None and m.arbitration_id & 0x1F == 0x01 and struct.unpack("<IBBB", m.data[:7])[1] == 8:
            armed.add(m.arbitration_id >> 5)
t_end = time.monotonic() + stream_s
while time.monotonic() < t_end:
    for n, s in zip(nodes, signs):
        bus.send(can.Message(arbitration_id=n << 5 | 0x0D, data=struct.pack("<ff", s * vel, 0.0),
                             is_extended_id=False))
    time.sleep(0.05)
bus.send(can.Message(arbitration_id=nodes[0] << 5 | 0x09, is_remote_frame=True, is_extended_id=False))
time.sleep(0.2)
bus.shutdown()
print("done", sorted(armed))
'''


def test_a_python_can_client_drives_the_emulated_odrives_on_vcan0(vcan_channel, tmp_path):
    from holocart.firmware.config import load_robot

    cfg = load_robot(CONFIG, SETS)
    nodes = [w.node_id for w in cfg.wheels]
    signs = [-1.0 if w.inverted else 1.0 for w in cfg.wheels]
    script = tmp_path / "client.py"
    script.write_text(CLIENT)
    procs: dict[str, subprocess.Popen] = {}
    try:
        cap_path, logs = start_capture_and_drivers(vcan_channel, tmp_path, CONFIG, NODE_ARGS, procs)
        spawn(procs, logs, "client", [sys.executable, str(script), vcan_channel, ",".join(map(str, nodes)),
                                      ",".join(map(str, signs)), str(VEL), "3.0"], tmp_path)
        assert procs["client"].wait(timeout=DEADLINE_S * 2) == 0, logs["client"].read_text()
        assert "done [0, 1, 2, 3]" in logs["client"].read_text()
        t_quiet = time.monotonic()
        # silence: wait (polling the capture) for every axis' heartbeat to show the watchdog's IDLE
        def disarmed() -> bool:
            last = {}
            for _t, fid, data in read_candump(cap_path):
                if data is not None and fid & 0x1F == 0x01 and fid >> 5 in nodes:
                    last[fid >> 5] = struct.unpack("<IB", data[:5])
            return len(last) == 4 and all(v == (0x0100_0000, 1) for v in last.values())
        while not disarmed():
            assert procs["drivers"].poll() is None, logs["drivers"].read_text()[-3000:]
            assert time.monotonic() - t_quiet < DEADLINE_S, "no watchdog IDLE in the capture"
            time.sleep(0.1)
        stop_nodes(procs, logs, ("drivers",))
    finally:
        kill_all(procs)

    frames = read_candump(cap_path)
    db = peer_db()
    node_of = lambda fid: fid >> 5   # noqa: E731
    # every frame an axis sent: DLC 8, decodes strictly with ODrive's DBC
    from_axes = [(t, fid, d) for t, fid, d in frames if d is not None and node_of(fid) in nodes
                 and any("ODrive" in s for s in db.get_message_by_frame_id(fid).senders) and fid & 0x1F != 0x06]
    assert len(from_axes) > 100
    for _t, fid, d in from_axes:
        assert len(d) == 8
        db.get_message_by_frame_id(fid).decode(d, allow_truncated=False)
    # the client's frames as it sent them: the 4-byte Set_Axis_State among them
    sas = [d for _t, fid, d in frames if fid & 0x1F == 0x07 and d is not None]
    assert sas and all(len(d) == 4 for d in sas)
    # armed, then tracking: the encoder estimates of the last second of the stream
    last_vel = [t for t, fid, d in frames if d is not None and fid & 0x1F == 0x0D]
    t_stop = max(last_vel)
    for n, s in zip(nodes, signs):
        est = [struct.unpack("<ff", d)[1] for t, fid, d in frames
               if d is not None and fid == (n << 5 | 0x09) and t_stop - 1.0 < t < t_stop]
        assert est, n
        mean = sum(est) / len(est)
        assert mean == pytest.approx(s * VEL, rel=0.1), (n, mean)
    # the RTR request was answered on its id (a data frame after the request)
    rtr = [t for t, fid, d in frames if d is None and fid == (nodes[0] << 5 | 0x09)]
    assert len(rtr) == 1
    after = [t for t, fid, d in frames if d is not None and fid == (nodes[0] << 5 | 0x09) and t > rtr[0]]
    assert after
    # the watchdog: no axis disarmed while fed; each disarmed after the last frame addressed to it,
    # no sooner than watchdog_timeout_s later (kernel timestamps)
    for n in nodes:
        last_fed = max(t for t, fid, d in frames if node_of(fid) == n and
                       (d is None or not any("ODrive" in x for x in db.get_message_by_frame_id(fid).senders)))
        idle = [t for t, fid, d in frames if d is not None and fid == (n << 5 | 0x01) and
                struct.unpack("<IB", d[:5]) == (0x0100_0000, 1)]
        assert idle and min(idle) > last_fed + WATCHDOG_S - 0.02, (n, last_fed, idle[:1])


def test_holocart_controller_drives_the_emulated_odrives_on_vcan0(vcan_channel, tmp_path):
    """The second rehearsal on vcan0: `holocart controller` and `holocart drivers` with the ODrive
    robot as two processes, `holocart twist` as a third: the controller arms every axis, streams
    Set_Input_Vel at the inverse kinematics' turns/s and the axes follow."""
    from holocart.bus.hostframes import host_protocol
    from holocart.firmware.config import load_robot

    sets = SETS + ["controller.loop_rate_hz=100", "controller.feedback_timeout_s=0.2",
                   "controller.odometry_rate_hz=50", "controller.state_rate_hz=20"]
    args = [a for s in sets for a in ("--set", s)] + ["--spin-us", "0", "--max-gap-ms", "20"]
    cfg = load_robot(CONFIG, sets)
    nodes = [w.node_id for w in cfg.wheels]
    twist = (0.3, 0.0, 0.0)
    want = [(-1 if w.inverted else 1) * v * cfg.wheel_motor(i).gear_ratio / (2 * 3.141592653589793)
            for i, (w, v) in enumerate(zip(cfg.wheels, cfg.kinematics().ik(*twist)))]
    state = host_protocol(cfg.host_id_base)["ControllerState"]
    procs: dict[str, subprocess.Popen] = {}
    bus = f"socketcan:{vcan_channel}"
    try:
        cap_path, logs = start_capture_and_drivers(vcan_channel, tmp_path, CONFIG, args, procs)
        spawn(procs, logs, "controller", holocart_cmd() + ["controller", str(CONFIG), "--bus", bus] + args, tmp_path)
        # both up: the axes' heartbeats and the controller's state on the wire
        end = time.monotonic() + DEADLINE_S
        while not ({n << 5 | 0x01 for n in nodes} | {state.frame_id}) <= {f for _t, f, _d in read_candump(cap_path)}:
            for name in ("drivers", "controller"):
                assert procs[name].poll() is None, logs[name].read_text()[-3000:]
            assert time.monotonic() < end, "the nodes did not come up"
            time.sleep(0.1)
        r = subprocess.run(holocart_cmd() + ["twist", *map(str, twist), "--for", "3", "--bus", bus, "--config", str(CONFIG)],
                           capture_output=True, text=True, timeout=DEADLINE_S, cwd=ROOT)
        assert r.returncode == 0, r.stderr
        stop_nodes(procs, logs)
    finally:
        kill_all(procs)
    frames = read_candump(cap_path)
    db = peer_db()
    twists = [t for t, fid, d in frames if fid == host_protocol(cfg.host_id_base)["TwistCommand"].frame_id]
    t0, t1 = min(twists), max(twists)
    active = [state.decode(d)["state"] for t, fid, d in frames if fid == state.frame_id and t0 + 0.5 < t < t1]
    assert active and all(s == 1 for s in active), active[:5]          # ACTIVE throughout
    for n, v in zip(nodes, want):
        hb = [struct.unpack("<IB", d[:5]) for t, fid, d in frames if fid == (n << 5 | 0x01) and t0 + 0.5 < t < t1]
        assert hb and all(h == (0, 8) for h in hb), (n, hb[:3])         # armed, no error
        sp = [(t, d) for t, fid, d in frames if fid == (n << 5 | 0x0D) and t1 - 1.0 < t < t1]
        assert sp and all(len(d) == 8 for _t, d in sp)
        for _t, d in sp:
            db.get_message_by_frame_id(n << 5 | 0x0D).decode(d, allow_truncated=False)
            assert struct.unpack("<ff", d)[0] == pytest.approx(v, rel=1e-3)     # the IK's turns/s
        est = [struct.unpack("<ff", d)[1] for t, fid, d in frames if fid == (n << 5 | 0x09) and t1 - 1.0 < t < t1]
        assert est and sum(est) / len(est) == pytest.approx(v, rel=0.1), n
    # what the controller sent the axes: every frame 8 bytes, strict with ODrive's DBC
    for _t, fid, d in frames:
        if d is not None and fid >> 5 in nodes and fid & 0x1F in (0x02, 0x07, 0x0B, 0x0D, 0x18):
            assert len(d) == 8
            db.get_message_by_frame_id(fid).decode(d, allow_truncated=False)
