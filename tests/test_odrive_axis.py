"""The emulated ODrive axis (drivers.protocol odrive), as a CAN Simple peer sees it on the wire.

Everything here is driven through frames built by hand with struct (the layouts of ODrive's
docs / DBC, not holocart's codecs), on a lockstep bus in simulated time with the plant behind the
axes (tests/odrive_rig.py), and what the axes send is decoded strictly with ODrive's own DBC as
PyPI odrive-can ships it.
"""

from __future__ import annotations

import math
import struct

import pytest
from odrive_rig import (ADDRESS, BROADCAST, CLEAR_ERRORS, ESTOP, GET_ENCODER, GET_ERROR, GET_IQ, GET_TORQUES,
                        GET_VERSION, HEARTBEAT, REBOOT, SET_CONTROLLER_MODE, SET_INPUT_TORQUE, SET_INPUT_VEL,
                        SET_LIMITS, SET_VEL_GAINS, AxisBench, fid, odrive_cfg, peer_db)

from holocart.bus import cansimple

IDLE, FULL_CAL, CLOSED_LOOP = 1, 3, 8
SUCCESS, BUSY, DISARMED = 0, 1, 3
WATCHDOG_06, ESTOP_06 = 0x0100_0000, 0x0200_0000
WATCHDOG_05, ESTOP_05 = 0x800, 0x4000
GEAR = 19.0            # configs/mecanum4_odrive.yaml: motor turns per wheel turn
TURNS_PER_RAD = GEAR / (2 * math.pi)


def forward(bench: AxisBench, wheel_rad_s: float) -> None:
    """Every axis at the speed that drives the robot straight forward (motor turns/s, the
    inverted wheels' axes negative)."""
    for i, w in enumerate(bench.cfg.wheels):
        sign = -1.0 if w.inverted else 1.0
        bench.set_vel(w.node_id, sign * wheel_rad_s * TURNS_PER_RAD)


def arm_all(bench: AxisBench, dlc: int = 8) -> None:
    for w in bench.cfg.wheels:
        bench.set_state(w.node_id, CLOSED_LOOP, dlc=dlc)
    bench.run(0.01)


@pytest.fixture
def bench():
    b = AxisBench()
    b.run(0.01)
    yield b
    b.close()


@pytest.mark.parametrize("fw", ["0.6", "0.5"])
def test_every_frame_an_axis_sends_is_dlc_8_and_decodes_strictly_with_odrives_dbc(fw):
    sets = [f"drivers.odrive.firmware={fw}", "drivers.odrive.iq_ms=10", "drivers.odrive.error_ms=50",
            "drivers.odrive.bus_voltage_ms=50"] + (["drivers.odrive.torques_ms=10", "drivers.odrive.temperature_ms=50"]
                                                  if fw == "0.6" else [])
    b = AxisBench(odrive_cfg(*sets))
    db = peer_db(fw)
    arm_all(b)
    forward(b, 5.0)
    b.run(0.3)
    gets = [c for c in cansimple.templates(fw).values() if cansimple.from_odrive(c)]
    for c in gets:     # every Get_* on request, RTR and empty data frame
        for rtr in (True, False):
            assert b.request(0, c.frame_id, rtr=rtr), (c.name, rtr)
    sent = [m for m in b.rx if not m.is_remote_frame]
    assert {m.arbitration_id & 0x1F for m in sent} >= {c.frame_id for c in gets}
    for m in sent:
        assert m.dlc == 8 and len(m.data) == 8, m
        msg = db.get_message_by_frame_id(m.arbitration_id)
        assert any("ODrive" in x for x in msg.senders), msg.name   # frames the DBC says an ODrive sends
        msg.decode(m.data, decode_choices=True)  # strict: raises on a wrong size / layout
    b.close()


def test_heartbeat_and_encoder_estimates_are_cyclic_at_the_configured_periods(bench):
    frames = bench.run(1.0)
    hb = [t for t, *_ in bench.heartbeats(2, frames)]
    enc = [t for t, *_ in bench.encoder(2, frames)]
    # (each timestamp is the end of the frame on the wire: arbitration may delay one a little)
    assert len(hb) == 10 and all(abs((b - a) - 0.100) < 0.001 for a, b in zip(hb, hb[1:]))
    assert len(enc) == 100 and all(abs((b - a) - 0.010) < 0.001 for a, b in zip(enc, enc[1:]))


def test_get_requests_are_answered_to_rtr_and_to_an_empty_data_frame_but_not_other_nodes(bench):
    for rtr in (True, False):
        ans = bench.request(1, GET_VERSION, rtr=rtr)
        assert len(ans) == 1
        v = peer_db().get_message_by_frame_id(ans[0].arbitration_id).decode(ans[0].data)
        assert (v["Fw_Version_Major"], v["Fw_Version_Minor"], v["Fw_Version_Revision"]) == (0, 6, 10)
        assert v["Protocol_Version"] == 2
    # a request to a node id no axis has goes unanswered
    assert bench.request(9, GET_VERSION) == []
    # a data frame *with* payload on an id the axis sends is another node using its id: no answer
    bench.send(fid(1, GET_VERSION), bytes(8))
    assert [m for m in bench.run(0.005) if m.arbitration_id == fid(1, GET_VERSION)] == []
    assert bench.axes[1].id_clashes == 1


def test_firmware_0_5_has_no_get_version_and_its_heartbeat_is_0_5s():
    b = AxisBench(odrive_cfg("drivers.odrive.firmware=0.5"))
    b.run(0.01)
    assert b.request(0, GET_VERSION, rtr=False) == []        # 0x000 is CANopen NMT's slot on 0.5
    hb = [m for m in b.run(0.2) if m.arbitration_id == fid(0, HEARTBEAT)]
    v = peer_db("0.5").get_message_by_frame_id(hb[-1].arbitration_id).decode(hb[-1].data)
    assert {"Motor_Error_Flag", "Encoder_Error_Flag", "Controller_Error_Flag"} <= set(v)
    assert str(v["Axis_State"]) == "IDLE"
    b.close()


def test_set_axis_state_accepts_the_4_byte_frame_of_odrives_example_and_refuses_shorter(bench):
    bench.set_state(1, CLOSED_LOOP, dlc=3)    # too short for Axis_Requested_State
    bench.run(0.01)
    assert bench.axes[1].rejected["bad_dlc"] == 1
    bench.set_state(0, CLOSED_LOOP, dlc=4)    # struct.pack('<I', 8), as ODrive's can_simple.py
    bench.set_state(2, CLOSED_LOOP, dlc=8)
    bench.run(0.25)
    assert bench.last_heartbeat(0)[2] == CLOSED_LOOP
    assert bench.last_heartbeat(1)[2] == IDLE
    assert bench.last_heartbeat(2)[2] == CLOSED_LOOP


@pytest.mark.parametrize("dlc", [0, 1, 8])
def test_clear_errors_with_0_1_or_8_bytes_clears_and_leaves_the_state(bench, dlc):
    bench.send(fid(3, ESTOP))
    bench.run(0.25)
    t, err, state, _ = bench.last_heartbeat(3)
    assert err == ESTOP_06 and state == IDLE
    bench.send(fid(3, CLEAR_ERRORS), bytes(dlc))
    bench.run(0.25)
    assert bench.last_heartbeat(3)[1:3] == (0, IDLE)      # cleared, still IDLE (not re-armed)


def test_calibration_runs_for_calibration_s_with_procedure_result_busy_then_success():
    b = AxisBench(odrive_cfg("drivers.odrive.calibration_s=0.5", "drivers.odrive.heartbeat_ms=20"))
    b.run(0.01)
    t0 = b.clock.now()
    b.set_state(0, FULL_CAL, dlc=4)
    b.run(1.0)
    hbs = [(t - t0, s, r) for t, _e, s, r in b.heartbeats(0) if t > t0 + 0.001]
    busy = [t for t, s, r in hbs if (s, r) == (FULL_CAL, BUSY)]
    done = [t for t, s, r in hbs if (s, r) == (IDLE, SUCCESS)]
    assert busy and done and max(busy) < min(done)
    assert max(busy) <= 0.5 + 1e-9 and 0.5 <= min(done) <= 0.5 + 0.02 + 1e-9
    assert {(s, r) for _t, s, r in hbs} == {(FULL_CAL, BUSY), (IDLE, SUCCESS)}
    b.close()


def test_closed_loop_is_refused_while_an_error_is_latched(bench):
    bench.send(fid(0, ESTOP))
    bench.run(0.01)
    bench.set_state(0, CLOSED_LOOP)
    bench.run(0.25)
    _t, err, state, result = bench.last_heartbeat(0)
    assert (err, state, result) == (ESTOP_06, IDLE, DISARMED)
    ans = bench.request(0, GET_ERROR)
    assert struct.unpack("<II", ans[0].data) == (ESTOP_06, ESTOP_06)   # active errors, disarm reason
    bench.send(fid(0, CLEAR_ERRORS), b"\x00")
    bench.run(0.005)   # (sent together, Set_Axis_State's lower id would win arbitration: first)
    bench.set_state(0, CLOSED_LOOP)
    bench.run(0.25)
    assert bench.last_heartbeat(0)[1:4] == (0, CLOSED_LOOP, SUCCESS)


def test_velocity_passthrough_follows_a_single_set_input_vel(bench):
    arm_all(bench)
    forward(bench, 10.0)        # once, as ODrive's can_simple.py does
    bench.run(2.0)
    want = 10.0 * TURNS_PER_RAD
    for w in bench.cfg.wheels:
        sign = -1.0 if w.inverted else 1.0
        _t, pos, vel = bench.encoder(w.node_id)[-1]
        assert vel == pytest.approx(sign * want, rel=0.02)
        assert pos == struct.unpack("<f", struct.pack("<f", pos))[0]   # float32 on the wire


def test_encoder_estimates_come_from_the_plants_encoder_not_from_setpoints(bench):
    # the axes are IDLE (no setpoint at all); the plant turns the wheels
    bench.plant.drive_wheel_speeds([2.0, -2.0, 2.0, -2.0])
    bench.run(1.0)
    for w in bench.cfg.wheels:
        bench.send(fid(w.node_id, GET_ENCODER), rtr=True)
    frames = bench.run(0.002)
    truth = bench.plant.truth()        # within 2 ms of every answer: 0.012 turn at 6 turns/s
    ans = {w.node_id: bench.encoder(w.node_id, frames)[-1][1:] for w in bench.cfg.wheels}
    for i, w in enumerate(bench.cfg.wheels):
        sign = -1.0 if w.inverted else 1.0
        pos, vel = ans[w.node_id]
        assert pos == pytest.approx(sign * truth.wheel_angles[i] * TURNS_PER_RAD, abs=0.05)
        assert vel == pytest.approx(sign * truth.wheel_speeds[i] * TURNS_PER_RAD, rel=0.02)
        assert abs(pos) > 2.0
    assert all(hb[2] == IDLE for hb in bench.heartbeats(0))


def test_any_error_disarms_to_idle_and_the_motor_coasts_in_the_plant(bench):
    arm_all(bench)
    forward(bench, 10.0)
    bench.run(1.0)
    before = bench.plant.truth().wheel_speeds[0]
    bench.send(fid(0, ESTOP))
    bench.run(0.2)
    t = bench.plant.truth()
    _t, err, state, _r = bench.last_heartbeat(0)
    assert (err, state) == (ESTOP_06, IDLE)
    assert t.currents[0] == 0.0                     # no torque: the axis is unpowered
    assert t.wheel_speeds[0] > 0.5 * before         # ... and the wheel rolls on (not braked)
    assert bench.last_heartbeat(1)[2] == CLOSED_LOOP  # the other axes stay armed


def test_the_watchdog_is_fed_by_any_frame_to_the_node_and_expires_to_idle():
    b = AxisBench(odrive_cfg("drivers.odrive.watchdog_timeout_s=0.2"))
    b.run(0.01)
    arm_all(b)
    forward(b, 5.0)
    # node 0: only Get_Version requests every 0.1 s (they feed it); node 1: nothing more
    for _ in range(10):
        b.request(0, GET_VERSION)
        b.run(0.097)
    hb0, hb1 = b.last_heartbeat(0), b.last_heartbeat(1)
    assert hb0[1:3] == (0, CLOSED_LOOP)
    assert hb1[1:3] == (WATCHDOG_06, IDLE)
    assert b.plant.truth().currents[1] == 0.0
    b.close()


def test_watchdog_error_bits_of_firmware_0_5():
    b = AxisBench(odrive_cfg("drivers.odrive.firmware=0.5", "drivers.odrive.watchdog_timeout_s=0.1"))
    b.run(0.01)
    arm_all(b)
    b.run(0.5)
    db = peer_db("0.5")
    m = [m for m in b.rx if m.arbitration_id == fid(0, HEARTBEAT)][-1]
    v = db.get_message_by_frame_id(m.arbitration_id).decode(m.data, decode_choices=False)
    assert v["Axis_Error"] == WATCHDOG_05 and v["Axis_State"] == IDLE
    b.close()


def test_vel_ramp_input_mode_ramps_at_vel_ramp_rate(bench):
    node = 0
    bench.send(fid(node, SET_CONTROLLER_MODE), struct.pack("<II", 2, 2))   # VELOCITY_CONTROL, VEL_RAMP
    bench.set_state(node, CLOSED_LOOP)
    bench.run(0.01)
    # vel_ramp_rate 1 turn/s²: 0.5 s after a 100 turns/s step the axis is near 0.5 turn/s
    bench.set_vel(node, 100.0)
    bench.run(0.5)
    _t, _p, vel = bench.encoder(node)[-1]
    assert 0.2 < vel < 0.7


def test_torque_mode_passthrough_and_get_iq_torques(bench):
    node = 0
    bench.send(fid(node, SET_CONTROLLER_MODE), struct.pack("<II", 1, 1))   # TORQUE_CONTROL, PASSTHROUGH
    bench.set_state(node, CLOSED_LOOP)
    bench.send(fid(node, SET_INPUT_TORQUE), struct.pack("<f", 0.1))        # N·m at the motor
    bench.run(0.05)
    iq = struct.unpack("<ff", bench.request(node, GET_IQ)[0].data)
    tq = struct.unpack("<ff", bench.request(node, GET_TORQUES)[0].data)
    assert iq[0] == pytest.approx(0.1 / 0.0385, rel=1e-3)                 # Iq_Setpoint = τ / Kt
    assert tq[0] == pytest.approx(0.1, rel=1e-3)                          # Torque_Target
    assert bench.plant.truth().wheel_speeds[0] > 0.5                      # the wheel turns


def test_set_limits_clamps_the_velocity(bench):
    node = 0
    bench.send(fid(node, SET_LIMITS), struct.pack("<ff", 5.0, 8.0))        # 5 turns/s, 8 A
    arm_all(bench)
    forward(bench, 10.0)                                                  # 30 turns/s asked
    bench.run(1.0)
    _t, _p, vel = bench.encoder(node)[-1]
    assert vel == pytest.approx(5.0, rel=0.05)
    assert bench.last_heartbeat(node)[1:3] == (0, CLOSED_LOOP)


def test_set_vel_gains_changes_the_emulated_loop(bench):
    node = 0
    bench.send(fid(node, SET_VEL_GAINS), struct.pack("<ff", 0.0, 0.0))    # no gain: no torque
    arm_all(bench)
    forward(bench, 10.0)
    bench.run(0.5)
    iq = struct.unpack("<ff", bench.request(node, GET_IQ)[0].data)
    assert abs(iq[0]) < 1e-6
    iq1 = struct.unpack("<ff", bench.request(1, GET_IQ)[0].data)
    assert abs(iq1[0]) > 0.01                                             # the others do drive


def test_reboot_returns_to_idle_with_defaults(bench):
    arm_all(bench)
    bench.send(fid(0, REBOOT), b"\x00")
    bench.run(0.25)
    assert bench.last_heartbeat(0)[1:3] == (0, IDLE)


def test_address_discovery_on_the_broadcast_node_answers_with_node_id_and_serial(bench):
    bench.send(fid(BROADCAST, ADDRESS), rtr=True)
    ans = [m for m in bench.run(0.01) if m.arbitration_id & 0x1F == ADDRESS]
    db = peer_db()
    got = {}
    for m in ans:
        v = db.get_message_by_frame_id(m.arbitration_id).decode(m.data)
        got[v["Node_ID"]] = v["Serial_Number"]
        assert m.arbitration_id == fid(v["Node_ID"], ADDRESS)
    assert got == {n: 0x3A0000000000 + n for n in range(4)}
    # assign node id 9 to the axis with serial base + 2: it answers there, and no longer on 2
    bench.send(fid(BROADCAST, ADDRESS), struct.pack("<B", 9) + (0x3A0000000002).to_bytes(6, "little") + b"\0")
    bench.run(0.01)
    assert bench.request(9, GET_VERSION) and bench.request(2, GET_VERSION) == []
    assert bench.encoder(9, bench.run(0.05))


def test_frames_of_other_nodes_neither_command_nor_feed_an_axis():
    b = AxisBench(odrive_cfg("drivers.odrive.watchdog_timeout_s=0.1"))
    b.run(0.01)
    b.set_state(0, CLOSED_LOOP)
    for _ in range(5):
        b.set_vel(5, 1.0)      # no such node
        b.send(fid(0, GET_ENCODER) | 0x20)   # node 1's encoder request
        b.run(0.05)
    assert b.last_heartbeat(0)[1:3] == (WATCHDOG_06, IDLE)
    b.close()


def test_wheel_turns_unit_counts_the_wheel_not_the_motor():
    b = AxisBench(odrive_cfg("drivers.odrive.unit=wheel_turns"))
    b.run(0.01)
    arm_all(b)
    for w in b.cfg.wheels:
        b.set_vel(w.node_id, -0.5 if w.inverted else 0.5)      # half a wheel turn per second
    b.run(2.0)
    truth = b.plant.truth()
    for i, w in enumerate(b.cfg.wheels):
        _t, pos, vel = b.encoder(w.node_id)[-1]
        assert vel == pytest.approx(-0.5 if w.inverted else 0.5, rel=0.02)
        assert truth.wheel_speeds[i] == pytest.approx(math.pi, rel=0.02)     # 0.5 turn/s = π rad/s
    b.close()


def test_startup_closed_loop_arms_at_power_up_and_after_a_reboot():
    b = AxisBench(odrive_cfg("drivers.odrive.startup_closed_loop=true"))
    b.run(0.15)
    assert all(b.last_heartbeat(w.node_id)[1:3] == (0, CLOSED_LOOP) for w in b.cfg.wheels)
    b.set_state(0, IDLE)
    b.run(0.15)
    assert b.last_heartbeat(0)[2] == IDLE
    b.send(fid(0, REBOOT), b"\x00")
    b.run(0.15)
    assert b.last_heartbeat(0)[1:3] == (0, CLOSED_LOOP)
    b.close()


def test_a_new_request_cancels_a_running_calibration(bench):
    bench.set_state(0, FULL_CAL)
    bench.run(0.3)
    assert bench.last_heartbeat(0)[2:4] == (FULL_CAL, BUSY)
    bench.set_state(0, IDLE)
    bench.run(0.15)
    assert bench.last_heartbeat(0)[2:4] == (IDLE, 2)              # CANCELLED
    bench.set_state(0, CLOSED_LOOP)
    bench.run(0.15)
    assert bench.last_heartbeat(0)[2:4] == (CLOSED_LOOP, SUCCESS)


@pytest.mark.parametrize("fw", ["0.6", "0.5"])
def test_a_state_the_emulation_does_not_have_is_refused_as_the_firmware_does(fw):
    b = AxisBench(odrive_cfg(f"drivers.odrive.firmware={fw}"))
    b.run(0.01)
    b.set_state(0, 11)                                           # HOMING
    b.run(0.15)
    m = [m for m in b.rx if m.arbitration_id == fid(0, HEARTBEAT)][-1]
    v = peer_db(fw).get_message_by_frame_id(m.arbitration_id).decode(m.data)
    assert str(v["Axis_State"]) == "IDLE"
    if fw == "0.6":
        assert str(v["Procedure_Result"]) == "INVALID_STATE" and str(v["Axis_Error"]) == "NONE"
    else:
        assert str(v["Axis_Error"]) == "INVALID_STATE"           # 0.5: the axis error
    b.close()


def test_another_axis_commands_and_requests_are_frames_for_someone_else(bench):
    """An unfiltered bus hands an axis every node's frames: the other axes' commands at the
    lengths ODrive takes (Clear_Errors, Estop and Reboot padded to 8 bytes, as peers send them)
    and requests (remote frames) are valid frames for someone else, not rejects; a command
    shorter than its payload needs is still counted."""
    import can

    axis = bench.axes[0]
    other = bench.cfg.wheels[1].node_id
    frames = [can.Message(arbitration_id=fid(other, cmd), data=bytes(8), is_extended_id=False)
              for cmd in (CLEAR_ERRORS, ESTOP, REBOOT)]
    frames += [can.Message(arbitration_id=fid(other, GET_ENCODER), is_remote_frame=True, dlc=8, is_extended_id=False),
               can.Message(arbitration_id=fid(other, HEARTBEAT), is_remote_frame=True, is_extended_id=False)]
    rejected, ignored = dict(axis.rejected), axis.rx_ignored
    for m in frames:
        axis.on_frame(m)
    assert dict(axis.rejected) == rejected and axis.rx_ignored == ignored + len(frames)
    axis.on_frame(can.Message(arbitration_id=fid(other, SET_INPUT_VEL), data=bytes(2), is_extended_id=False))
    assert axis.rejected["bad_dlc"] == rejected.get("bad_dlc", 0) + 1 and axis.rx_ignored == ignored + len(frames)


def test_a_command_whose_dlc_disagrees_with_its_data_is_not_executed(bench):
    """Set_Input_Vel with 8 data bytes but DLC 0 (on a wire: an empty frame) or 2: counted
    bad_dlc, the setpoint unchanged; the same bytes with DLC 8 set it."""
    import can

    arm_all(bench)
    axis = bench.axes[0]
    node = bench.cfg.wheels[0].node_id
    data = struct.pack("<ff", 2.0, 0.0)
    before = axis.setpoint_speed_rad_s
    for dlc in (0, 2):
        msg = can.Message(arbitration_id=fid(node, SET_INPUT_VEL), data=data, is_extended_id=False, check=False)
        msg.dlc = dlc
        axis.on_frame(msg)
    assert axis.rejected["bad_dlc"] == 2 and axis.setpoint_speed_rad_s == before
    axis.on_frame(can.Message(arbitration_id=fid(node, SET_INPUT_VEL), data=data, is_extended_id=False))
    assert abs(abs(axis.setpoint_speed_rad_s) - 2.0 / TURNS_PER_RAD) < 1e-6
