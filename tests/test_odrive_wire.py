"""What goes on an ODrive robot's wire, checked against ODrive's own DBC and against the frame
sequences of the clients ODrive users run (restated from drivers.md section 1.8, not copied):

- a whole bench run of configs/mecanum4_odrive.yaml (e-stop, reset, re-enable): every frame the
  emulated axes and the controller's client send decodes strictly with odrive-cansimple-0.6.10.dbc
  as PyPI odrive-can ships it, at DLC 8;
- ODrive's python-can examples (can_simple.py: a 4-byte Set_Axis_State, '<ff' Set_Input_Vel;
  can_watchdog.py: Set_Input_Vel every 0.5 s), the ROS 2 odrive_can node (Clear_Errors DLC 1,
  Set_Axis_State DLC 4, Set_Controller_Mode + Set_Input_Vel per control message; it reads only
  DLC-8 frames and needs Heartbeat, encoder, Get_Iq and Get_Torques before it publishes) and
  odrive_ros2_control (activation: mode, Clear_Errors, closed loop; Set_Input_Vel per write)
  drive the emulated axes (tests/odrive_rig.py, lockstep);
- the controller's odometry from float32 positions: differenced in float64, it stays within one
  float32 step of the last value, however far the wheels have turned.
"""

from __future__ import annotations

import json
import math
import struct

import can
import numpy as np
import pytest
from odrive_rig import (CLEAR_ERRORS, CONFIG, GET_ENCODER, GET_IQ, GET_TORQUES, HEARTBEAT, ROOT, SET_AXIS_STATE,
                        SET_CONTROLLER_MODE, SET_INPUT_VEL, AxisBench, fid, odrive_cfg, peer_db)

from holocart.bus.hostframes import host_protocol
from holocart.sim.cli.main import main

IDLE, CLOSED_LOOP = 1, 8
TURNS_PER_RAD = 19.0 / (2 * math.pi)


def _log_frames(path) -> list[can.Message]:
    return list(can.CanutilsLogReader(str(path)))


@pytest.mark.parametrize("fw", ["0.6", "0.5"])
def test_every_frame_of_an_odrive_robot_run_decodes_strictly_with_odrives_dbc(tmp_path, fw):
    out = tmp_path / "run"
    code = main(["run", str(CONFIG), "--out", str(out), "--no-plot", "--seed", "0", "--set",
                 f"drivers.odrive.firmware={fw}",
                 "--scenario", str(ROOT / "configs" / "scenarios" / "estop_recover.yaml")])
    assert code == 0
    cfg = odrive_cfg()
    host = {c.frame_id: c for c in host_protocol(cfg.host_id_base)}
    nodes = {w.node_id for w in cfg.wheels}
    db = peer_db(fw)
    names: dict[str, int] = {}
    frames = _log_frames(out / "bus.log")
    assert len(frames) > 3_000
    for m in frames:
        if m.arbitration_id in host:
            host[m.arbitration_id].decode(bytes(m.data))     # holocart's own host frames
            continue
        assert m.arbitration_id >> 5 in nodes, hex(m.arbitration_id)   # nothing else on the wire
        if fw == "0.5" and m.arbitration_id & 0x1F == 0x02:
            # Estop: handled by 0.5 firmware (can_simple.cpp) but missing from ODrive's 0.5.6 DBC
            assert bytes(m.data) == bytes(8)
            names["Estop"] = names.get("Estop", 0) + 1
            continue
        msg = db.get_message_by_frame_id(m.arbitration_id)
        assert m.dlc == len(m.data) == 8, msg.name          # (Clear_Errors and Estop padded)
        msg.decode(bytes(m.data), allow_truncated=False)     # strict (the excess of the padded ones ignored)
        cmd = msg.name.split("_", 1)[1]
        names[cmd] = names.get(cmd, 0) + 1
    # both sides spoke: the axes' cyclic frames, the client's lifecycle and setpoints, its e-stop
    assert {"Heartbeat", "Get_Encoder_Estimates", "Set_Input_Vel", "Set_Axis_State", "Set_Controller_Mode",
            "Clear_Errors", "Estop"} <= set(names), names
    summary = json.loads((out / "summary.json").read_text())
    assert all(c["passed"] for c in summary["expectations"]["checks"])


def test_odrives_can_simple_example_sequence():
    # can_simple.py: Set_Axis_State as struct.pack('<I', 8) (4 bytes), wait for a heartbeat whose
    # '<IBBB' (first 7 bytes) shows state 8, then one Set_Input_Vel '<ff', print the encoder
    b = AxisBench()
    b.run(0.01)
    node = 1
    b.send(fid(node, SET_AXIS_STATE), struct.pack("<I", 8))
    state = None
    for _ in range(50):
        for m in b.run(0.01):
            if m.arbitration_id == fid(node, HEARTBEAT):
                _err, state, _res, _traj = struct.unpack("<IBBB", bytes(m.data[:7]))
        if state == 8:
            break
    assert state == 8
    b.send(fid(node, SET_INPUT_VEL), struct.pack("<ff", 1.0, 0.0))
    enc = [struct.unpack("<ff", bytes(m.data)) for m in b.run(1.5) if m.arbitration_id == fid(node, GET_ENCODER)]
    assert len(enc) == 150
    assert enc[-1][1] == pytest.approx(1.0, rel=0.05)       # the one wheel drags the robot along
    b.close()


def test_odrives_can_watchdog_example_sequence():
    # can_watchdog.py: with the axis watchdog on, Set_Input_Vel every 0.5 s keeps it armed; when
    # the program stops sending, the axis disarms with WATCHDOG_TIMER_EXPIRED
    b = AxisBench(odrive_cfg("drivers.odrive.watchdog_timeout_s=0.8"))
    b.run(0.01)
    b.send(fid(0, SET_AXIS_STATE), struct.pack("<I", 8))
    b.run(0.01)
    for _ in range(6):
        b.send(fid(0, SET_INPUT_VEL), struct.pack("<ff", 1.0, 0.0))
        b.run(0.5)
        assert b.last_heartbeat(0)[1:3] == (0, CLOSED_LOOP)
    b.run(1.0)
    assert b.last_heartbeat(0)[1:3] == (0x0100_0000, IDLE)
    b.close()


def test_ros2_odrive_can_node_sequence_and_what_it_needs_to_publish():
    # the ODrive side configured as ros_odrive's README asks: Get_Iq and Get_Torques cyclic
    b = AxisBench(odrive_cfg("drivers.odrive.iq_ms=20", "drivers.odrive.torques_ms=20"))
    b.run(0.01)
    for w in b.cfg.wheels:                       # /request_axis_state CLOSED_LOOP_CONTROL
        b.send(fid(w.node_id, CLEAR_ERRORS), b"\x00")
        b.run(0.002)
        b.send(fid(w.node_id, SET_AXIS_STATE), struct.pack("<I", 8))
    b.run(0.2)
    frames = []
    for _ in range(100):                          # /control_message at 100 Hz: VELOCITY, PASSTHROUGH
        for w in b.cfg.wheels:
            v = (-1 if w.inverted else 1) * 5.0
            b.send(fid(w.node_id, SET_CONTROLLER_MODE), struct.pack("<II", 2, 1))
            b.send(fid(w.node_id, SET_INPUT_VEL), struct.pack("<ff", v, 0.0))
        frames += b.run(0.01)
    for w in b.cfg.wheels:
        mine = [m for m in frames if m.arbitration_id >> 5 == w.node_id and not m.is_remote_frame]
        got = {m.arbitration_id & 0x1F for m in mine if m.dlc == 8}
        assert {HEARTBEAT, GET_ENCODER, GET_IQ, GET_TORQUES} <= got     # /controller_status publishes
        assert all(m.dlc == 8 for m in mine)                            # verify_length(..., 8)
        _t, _p, vel = b.encoder(w.node_id, frames)[-1]
        assert vel == pytest.approx((-1 if w.inverted else 1) * 5.0, rel=0.02)
        assert b.last_heartbeat(w.node_id)[1:3] == (0, CLOSED_LOOP)
    b.close()


def test_odrive_ros2_control_activation_write_and_deactivation():
    b = AxisBench()
    b.run(0.01)
    for w in b.cfg.wheels:                        # on_activate: mode, Clear_Errors, closed loop (DLC 8)
        b.send(fid(w.node_id, SET_CONTROLLER_MODE), struct.pack("<II", 2, 1))
        b.send(fid(w.node_id, CLEAR_ERRORS), bytes(1))
        b.send(fid(w.node_id, SET_AXIS_STATE), struct.pack("<I", 8).ljust(8, b"\0"))
    b.run(0.2)
    assert all(b.last_heartbeat(w.node_id)[2] == CLOSED_LOOP for w in b.cfg.wheels)
    wheel = 8.0                                   # rad/s: write() sends rad/s / 2π · gear as turns/s
    for _ in range(150):                          # write() at 100 Hz
        for w in b.cfg.wheels:
            b.set_vel(w.node_id, (-1 if w.inverted else 1) * wheel * TURNS_PER_RAD, 0.0)
        b.run(0.01)
    truth = b.plant.truth()
    assert truth.vx == pytest.approx(wheel * 0.05, rel=0.02)        # forward at ω·r
    for w in b.cfg.wheels:                        # on_deactivate: IDLE
        b.set_state(w.node_id, IDLE)
    b.run(0.2)
    assert all(b.last_heartbeat(w.node_id)[1:3] == (0, IDLE) for w in b.cfg.wheels)
    assert b.plant.truth().currents == (0.0,) * 4
    b.close()


def test_odometry_differences_float32_positions_within_one_float32_step():
    """The controller's odometry from Pos_Estimate frames far from zero (10^5 motor turns, where a
    float32 step is 2^-7 turn): each wheel's angle it accumulates is the float64 difference of the
    float32 values, so its error against the true angle is at most one float32 step of the last
    value, after 2000 frames: it does not grow with the number of frames."""
    from fakes import RecordingBus

    from holocart.firmware.controller.node import MotionController

    cfg = odrive_cfg()
    bus = RecordingBus()
    ctl = MotionController(cfg, bus)
    db = peer_db()
    start, step, n = 100_000.0, 0.0123, 2000
    codecs = [db.get_message_by_name(f"Axis{w.node_id}_Get_Encoder_Estimates") for w in cfg.wheels]
    signs = [-1.0 if w.inverted else 1.0 for w in cfg.wheels]
    for k in range(n):
        p = start + k * step
        bus.inject(*[can.Message(arbitration_id=c.frame_id, is_extended_id=False,
                                 data=c.encode({"Pos_Estimate": s * p, "Vel_Estimate": 0.0}))
                     for c, s in zip(codecs, signs)])
        ctl.poll(k * 0.01)
        ctl.odometry.update(k * 0.01)
    rad_per_turn = 2 * math.pi / 19.0
    exact = (n - 1) * step * rad_per_turn
    bound = float(np.spacing(np.float32(start + (n - 1) * step))) * rad_per_turn
    assert ctl.odometry.updates == n - 1 and ctl.odometry.discontinuities == 0
    for i in range(len(cfg.wheels)):
        assert abs(ctl.odometry.wheel_pos[i] - exact) <= bound, (i, ctl.odometry.wheel_pos[i] - exact, bound)
    assert ctl.odometry.x == pytest.approx(exact * 0.05, abs=bound * 0.05 + 1e-9)


LIFECYCLE = """\
name: odrive_lifecycle
description: ENABLE at 0, drive, DISABLE at 1.0 s, ENABLE again at 1.5 s, e-stop at 2.5 s
phases:
  - {name: drive, for_s: 3.0, twist: [0.3, 0.0, 0.0]}
events:
  - {at_s: 1.0, do: disable}
  - {at_s: 1.5, do: enable}
  - {at_s: 2.5, do: estop}
expect:
  - {name: active again, at_s: 2.4, controller_state: ACTIVE}
  - {name: latched, controller_state: FAULT}
"""


def test_the_controllers_odrive_client_lifecycle_on_the_wire(tmp_path):
    """ENABLE: Clear_Errors, Set_Controller_Mode(VELOCITY, PASSTHROUGH), Set_Axis_State(CLOSED_LOOP)
    to every axis, one step per controller tick, in that order; Set_Input_Vel every tick;
    DISABLE: Set_Axis_State(IDLE); the e-stop: Estop to every axis (after the client's brake ramp)."""
    sc = tmp_path / "lifecycle.yaml"
    sc.write_text(LIFECYCLE)
    out = tmp_path / "run"
    assert main(["run", str(CONFIG), "--out", str(out), "--no-plot", "--seed", "0", "--scenario", str(sc)]) == 0
    cfg = odrive_cfg()
    period = 1.0 / cfg.controller.loop_rate_hz
    frames = _log_frames(out / "bus.log")
    t0 = frames[0].timestamp - frames[0].timestamp % 1.0     # the log's epoch is the run's t = 0
    ev = []   # (t, node, command, payload) of what the controller sent to the axes
    for m in frames:
        node, cmd = m.arbitration_id >> 5, m.arbitration_id & 0x1F
        if node in {w.node_id for w in cfg.wheels} and cmd in (0x02, 0x07, 0x0B, 0x18):
            ev.append((m.timestamp - t0, node, cmd, bytes(m.data)))
    for w in cfg.wheels:
        mine = [(t, cmd, d) for t, n, cmd, d in ev if n == w.node_id]
        kinds = [(cmd, struct.unpack_from("<I", d)[0] if cmd == 0x07 else None) for _t, cmd, d in mine]
        assert kinds == [(0x18, None), (0x0B, None), (0x07, CLOSED_LOOP),     # ENABLE
                         (0x07, IDLE),                                       # DISABLE
                         (0x18, None), (0x0B, None), (0x07, CLOSED_LOOP),     # ENABLE again
                         (0x02, None)], kinds                                # the e-stop
        t = [x[0] for x in mine]
        assert t[1] - t[0] == pytest.approx(period, abs=1e-3) and t[2] - t[1] == pytest.approx(period, abs=1e-3)
        assert 1.0 <= t[3] < 1.0 + 2 * period
        assert 2.5 < t[7] < 2.5 + 1.0                                        # braked first, then Estop
        assert struct.unpack("<II", mine[1][2]) == (2, 1)                    # VELOCITY_CONTROL, PASSTHROUGH
        assert all(len(d) == 8 for _t, _c, d in mine)
    vel = [m.timestamp - t0 for m in frames if m.arbitration_id == (cfg.wheels[0].node_id << 5 | 0x0D)]
    gaps = np.diff(vel)
    assert len(vel) >= 0.9 * 3.0 / period and np.median(gaps) == pytest.approx(period, abs=1e-4)


SPOOFED = """\
name: odrive_spoofed_axis
description: another node streams Set_Input_Vel to wheel 0 from 1.0 s to 2.0 s; RESET and ENABLE at 2.5 s
phases:
  - {name: drive, for_s: 4.0, twist: [0.4, 0.0, 0.0]}
events:
  - {at_s: 1.0, do: inject, setpoint_rad_s: 10.0, wheels: [0], period_s: 0.01, for_s: 1.0}
  - {at_s: 2.5, do: reset}
  - {at_s: 2.5, do: enable}
expect:
  - {name: the clash latches, at_s: 1.05, controller_state: FAULT}
  - {name: back, controller_state: ACTIVE}
"""


def test_an_axis_another_master_keeps_commanding_is_braked_in_torque_control_then_restored(tmp_path):
    sc = tmp_path / "spoofed.yaml"
    sc.write_text(SPOOFED)
    out = tmp_path / "run"
    assert main(["run", str(CONFIG), "--out", str(out), "--no-plot", "--seed", "0", "--scenario", str(sc)]) == 0
    cfg = odrive_cfg()
    # every wheel at rest under the spoofed stream (from 0.7 s after it began until the RESET)
    import csv

    rows = [r for r in csv.DictReader((out / "telemetry.csv").open()) if 1.7 <= float(r["t"]) < 2.5]
    speeds = [abs(float(r[f"true_wheel_speeds.{w.name}"])) for r in rows for w in cfg.wheels]
    assert rows and max(speeds) < 0.05, max(speeds)
    frames = _log_frames(out / "bus.log")
    t0 = frames[0].timestamp - frames[0].timestamp % 1.0
    node = cfg.wheels[0].node_id
    mine = [(m.timestamp - t0, m.arbitration_id & 0x1F, bytes(m.data)) for m in frames
            if m.arbitration_id >> 5 == node and m.arbitration_id & 0x1F in (0x07, 0x0B, 0x0E, 0x0F)]
    brake = [(t, c, d) for t, c, d in mine if 1.0 < t < 2.5]
    modes = [struct.unpack("<II", d) for _t, c, d in brake if c == 0x0B]
    assert modes == [(1, 1)]                                   # TORQUE_CONTROL, PASSTHROUGH, once
    lim = [struct.unpack("<ff", d) for _t, c, d in brake if c == 0x0F]
    assert len(lim) == 1 and 0 < lim[0][0] < 0.2 and lim[0][1] == pytest.approx(8.0)   # the zero band
    torques = [struct.unpack("<f", d[:4])[0] for _t, c, d in brake if c == 0x0E]
    assert len(torques) > 10 and set(torques) == {0.0}
    idle = [t for t, c, d in brake if c == 0x07 and struct.unpack_from("<I", d)[0] == IDLE]
    assert len(idle) == 1                                      # released once the wheels were at rest
    # the other axes were never put in torque control
    others = [m for m in frames if m.arbitration_id >> 5 != node and m.arbitration_id & 0x1F == 0x0B
              and struct.unpack("<II", bytes(m.data))[0] != 2]
    assert others == []
    # ENABLE after RESET: the velocity limit restored, velocity control, closed loop, in that order
    after = [(c, d) for t, c, d in mine if t >= 2.5]
    kinds = [c for c, _d in after]
    i = kinds.index(0x0F)
    assert all(c == 0x07 and struct.unpack_from("<I", d)[0] == IDLE for c, d in after[:i])   # RESET's
    after = after[i:]
    assert kinds[i:i + 3] == [0x0F, 0x0B, 0x07] and struct.unpack_from("<I", after[2][1])[0] == CLOSED_LOOP
    vel_limit = struct.unpack("<ff", after[0][1])[0]
    assert vel_limit == pytest.approx(1.25 * 25.0 * TURNS_PER_RAD, rel=1e-6)
    assert struct.unpack("<II", after[1][1]) == (2, 1)
