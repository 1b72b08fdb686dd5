"""The motion controller node on a recording fake bus, with a trivial motor model for the drivers.

The rig is tests/rigs.py's ControllerRig: `FakeDrivers` stands in for every motor driver at once
(it reads what the controller sent from the RecordingBus, follows the lifecycle commands and the
setpoints, speed = setpoint or a first-order lag, and answers with DriverFeedback frames whose
positions integrate the speed). Everything runs under a SimClock and the real Scheduler, so
timings are exact.
"""

from __future__ import annotations

import itertools
import math

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hst

from holocart.firmware.config import load_robot
from holocart.firmware.controller.node import STAGES, MotionController
from holocart.firmware.model.kinematics import integrate_pose
from rigs import CFG, CONFIGS, PROTO, ControllerRig, recording_bus, with_controller, with_setpoints


def ik(vx, vy, wz, cfg=CFG):
    return cfg.kinematics().ik(vx, vy, wz)


# ================================================================================================
# lifecycle

def test_starts_inactive_and_commands_every_wheel_exactly_zero():
    r = ControllerRig()
    r.run(0.1)
    assert r.state == "INACTIVE"
    rows = r.drv.setpoints()
    assert len(rows) == 101  # one set per tick, also while inactive (feeds the drivers' watchdogs)
    for _t, sp, tq in rows:
        assert sp == [0.0] * 4 and tq == [0.0] * 4
    assert r.drv.decoded("DriverCommand") == []


def test_enable_enables_every_driver_and_goes_active():
    r = ControllerRig()
    r.run(0.01)
    r.command("ENABLE")
    r.run(0.01)
    assert r.state == "ACTIVE"
    cmds = r.drv.decoded("DriverCommand")
    assert len(cmds) == 1
    assert cmds[0]["node"] == 0 and cmds[0]["command"] == PROTO.value("DriverCommand", "command", "ENABLE")
    r.run(0.2)
    assert r.state == "ACTIVE" and r.ctl.drivers_ok == 0b1111
    assert r.drv.state == [r.drv.states["ENABLED"]] * 4


def test_disable_disables_the_drivers_and_zeroes_every_wheel_at_once():
    r = ControllerRig()
    r.command("ENABLE")
    r.stream(0.5, 0.0, 0.0)
    r.run(0.5)
    assert all(abs(s) > 1.0 for s in r.ctl.wheel_setpoints)
    r.command("DISABLE")
    r.run(0.0021)
    assert r.state == "INACTIVE"
    assert r.ctl.wheel_setpoints == (0.0,) * 4 and r.ctl.wheel_torques == (0.0,) * 4
    last = r.drv.decoded("DriverCommand")[-1]
    assert last["command"] == PROTO.value("DriverCommand", "command", "DISABLE")
    r.run(0.2)  # twists keep coming: inactive ignores them
    for t, sp, tq in r.drv.setpoints():
        if t > r.clock.now() - 0.19:
            assert sp == [0.0] * 4 and tq == [0.0] * 4


def test_twists_before_enable_do_not_move_the_robot():
    r = ControllerRig()
    r.stream(0.5, 0.0, 0.0)
    r.run(0.3)
    assert r.state == "INACTIVE" and r.ctl.wheel_setpoints == (0.0,) * 4
    r.stop_stream()
    r.command("ENABLE")
    r.run(0.1)  # the last twist was received before the activation: still zero
    assert r.state == "ACTIVE" and r.ctl.wheel_setpoints == (0.0,) * 4 and r.ctl.cmd_timeout


def test_auto_enable_goes_active_on_the_first_twist():
    r = ControllerRig(with_controller(CFG, auto_enable=True))
    r.run(0.05)
    assert r.state == "INACTIVE"
    r.stream(0.3, 0.0, 0.0)
    r.run(0.5)
    assert r.state == "ACTIVE"
    assert r.ctl.wheel_setpoints == pytest.approx(ik(0.3, 0.0, 0.0), abs=1e-9)
    assert r.drv.decoded("DriverCommand")[0]["command"] == PROTO.value("DriverCommand", "command", "ENABLE")


def test_estop_latches_fault_from_every_state_until_reset():
    for setup in ("INACTIVE", "ACTIVE"):
        r = ControllerRig()
        if setup == "ACTIVE":
            r.command("ENABLE")
            r.stream(0.5, 0.2, 0.3)
            r.run(0.5)
            assert r.state == "ACTIVE"
        else:
            r.run(0.05)
        r.estop()
        r.ctl.poll(r.clock.now())  # the receive "interrupt" alone latches it, before any tick
        assert r.state == "FAULT" and r.ctl.faults == ("estop",)
        assert r.ctl.wheel_setpoints == (0.0,) * 4
        r.run(0.3)
        assert r.state == "FAULT"
        assert all(sp == [0.0] * 4 for t, sp, tq in r.drv.setpoints() if t > r.clock.now() - 0.29)
        r.command("ENABLE")  # refused in FAULT
        r.run(0.01)
        assert r.state == "FAULT" and r.ctl.refused_commands >= 1
        r.command("RESET")
        r.run(0.01)
        assert r.state == "INACTIVE" and r.ctl.fault_bits == 0
        names = [PROTO.choices("DriverCommand", "command")[d["command"]] for d in r.drv.decoded("DriverCommand")]
        assert names[-2:] == ["CLEAR_ERRORS", "DISABLE"]  # INACTIVE means drivers disabled
        r.command("ENABLE")
        r.run(0.05)
        assert r.state == "ACTIVE"


def test_lifecycle_commands_in_one_tick_apply_in_arrival_order():
    r = ControllerRig()
    r.run(0.01)
    r.command("ENABLE")
    r.command("DISABLE")
    r.run(0.001)
    assert r.state == "INACTIVE"
    r.run(0.002)
    names = [PROTO.choices("DriverCommand", "command")[d["command"]] for d in r.drv.decoded("DriverCommand")]
    assert names == ["ENABLE", "DISABLE"]


def test_reset_while_active_is_refused():
    r = ControllerRig()
    r.command("ENABLE")
    r.run(0.05)
    r.command("RESET")
    r.run(0.01)
    assert r.state == "ACTIVE" and r.ctl.refused_commands == 1


# ================================================================================================
# twist path: limits, IK, timeouts

def test_step_twist_settles_to_the_ik_wheel_speeds_on_every_wheel():
    r = ControllerRig()
    r.command("ENABLE")
    r.stream(0.4, -0.2, 0.6)
    r.run(1.0)
    want = ik(0.4, -0.2, 0.6)
    assert r.ctl.wheel_setpoints == pytest.approx(want, abs=1e-9)
    _t, sp, _tq = r.drv.setpoints()[-1]
    assert sp == pytest.approx(want, abs=0.002)  # wire LSB
    assert r.ctl.odom_twist == pytest.approx((0.4, -0.2, 0.6), abs=1e-3)


def test_when_twist_stops_every_wheel_reaches_exactly_zero_within_timeout_plus_decel():
    cc = CFG.controller
    vx, vy, wz = 0.6, 0.2, 0.8  # every wheel > 1 rad/s, none saturated
    r = ControllerRig()
    r.command("ENABLE")
    r.stream(vx, vy, wz)
    r.run(1.0)
    assert all(abs(s) > 1.0 for s in r.ctl.wheel_setpoints)
    r.stop_stream()
    t_last = r.last_twist_sent
    # N: command timeout, then the slower of the two stop ramps, plus a tick of reception delay
    # and one to send
    decel = max(math.hypot(vx, vy) / cc.stop_linear_decel_m_s2, abs(wz) / cc.stop_angular_decel_rad_s2)
    n_s = cc.command_timeout_s + decel + 2.0 / cc.loop_rate_hz
    r.run(n_s + 0.5)
    rows = r.drv.setpoints()
    want = ik(vx, vy, wz)
    before = [row for row in rows if t_last + 0.01 < row[0] < t_last + cc.command_timeout_s - 0.002]
    assert before and all(sp == pytest.approx(want, abs=0.002) for _t, sp, _tq in before)
    after = [row for row in rows if row[0] >= t_last + n_s]
    assert len(after) > 400
    for _t, sp, tq in after:
        assert sp == [0.0, 0.0, 0.0, 0.0]  # every wheel, not one (ros2_controllers #2617)
        assert tq == [0.0, 0.0, 0.0, 0.0]
    assert r.ctl.wheel_setpoints == (0.0,) * 4  # exactly, not 1e-17
    assert r.ctl.cmd_timeout and r.state == "ACTIVE"
    st = r.drv.decoded("ControllerState")[-1]
    assert st["cmd_timeout"] == 1


def test_stop_after_timeout_respects_the_configured_deceleration():
    cc = CFG.controller
    r = ControllerRig()
    r.command("ENABLE")
    r.stream(0.9, 0.0, 0.0)
    r.run(1.0)
    r.stop_stream()
    samples = []
    for _ in range(800):
        r.run(0.001)
        samples.append((r.clock.now(), r.ctl.cmd_twist[0]))
    dv = [a[1] - b[1] for a, b in zip(samples, samples[1:])]
    assert max(dv) == pytest.approx(cc.stop_linear_decel_m_s2 * 0.001, rel=1e-6)
    assert min(dv) >= -1e-12  # monotonic
    # the ramp starts at the first tick the twist is older than the timeout, not before
    first = next(i for i, d in enumerate(dv) if d > 0)
    t_first = samples[first + 1][0]
    assert t_first > r.last_twist_sent + cc.command_timeout_s
    assert t_first <= r.last_twist_sent + cc.command_timeout_s + 0.001 + 1e-9
    assert samples[-1][1] == 0.0


def test_acceleration_limit_keeps_direction():
    cc = CFG.controller
    r = ControllerRig()
    r.command("ENABLE")
    r.run(0.01)
    r.stream(0.6, 0.8, 0.0)  # |v| = 1.0 = max_linear
    prev = (0.0, 0.0, 0.0)
    for _ in range(200):
        r.run(0.001)
        v = r.ctl.cmd_twist
        dv = math.hypot(v[0] - prev[0], v[1] - prev[1])
        assert dv <= cc.max_linear_accel_m_s2 * 0.001 * (1 + 1e-9)
        if v[0] != 0.0:
            assert v[1] / v[0] == pytest.approx(0.8 / 0.6)
        prev = v


def test_speed_clamp_keeps_the_direction_of_the_twist():
    cc = CFG.controller
    r = ControllerRig()
    r.command("ENABLE")
    r.stream(3.0, 4.0, 1.0)  # 5 m/s asked, 1 m/s allowed
    r.run(2.0)
    vx, vy, wz = r.ctl.target_twist
    assert math.hypot(vx, vy) <= cc.max_linear_speed_m_s + 1e-12
    assert (vx / 3.0) == pytest.approx(vy / 4.0) == pytest.approx(wz / 1.0)
    assert r.ctl.saturated
    assert max(abs(s) for s in r.ctl.wheel_setpoints) <= cc.max_wheel_speed_rad_s + 1e-9


def test_wheel_speed_saturation_scales_the_whole_twist_and_is_reported():
    cfg = with_controller(CFG, max_wheel_speed_rad_s=10.0)
    r = ControllerRig(cfg)
    r.command("ENABLE")
    r.stream(0.5, 0.5, 1.0)  # needs ~ (0.5+0.5+0.37)/0.05 = 27 rad/s on one wheel
    r.run(1.5)
    vx, vy, wz = r.ctl.target_twist
    assert max(abs(s) for s in r.ctl.wheel_setpoints) == pytest.approx(10.0)
    assert vx == pytest.approx(vy) and wz == pytest.approx(2 * vx)
    assert r.ctl.saturated and r.ctl.saturation_events == 1
    assert r.drv.decoded("ControllerState")[-1]["saturated"] == 1
    r.stream(0.1, 0.0, 0.0)
    r.run(0.5)
    assert not r.ctl.saturated and r.drv.decoded("ControllerState")[-1]["saturated"] == 0


def test_field_centric_twist_is_rotated_by_the_odometry_heading():
    r = ControllerRig()
    r.run(0.01)
    # push the inactive robot through a quarter turn in 1 s: odometry heading -> pi/2
    r.drv.pushed = ik(0.0, 0.0, math.pi / 2)
    r.run(1.0)
    r.drv.pushed = [0.0] * 4
    r.run(0.01)
    assert r.ctl.odom_pose[2] == pytest.approx(math.pi / 2, abs=2e-3)
    r.command("ENABLE")
    r.stream(0.5, 0.0, 0.0, frame="FIELD")  # world +x = body -y when facing +y
    r.run(0.05)
    vx, vy, wz = r.ctl.target_twist
    assert vx == pytest.approx(0.0, abs=1e-3) and vy == pytest.approx(-0.5, abs=1e-3) and wz == 0.0
    r.stream(0.5, 0.0, 0.0, frame="BODY")
    r.run(0.05)
    assert r.ctl.target_twist == pytest.approx((0.5, 0.0, 0.0))


def test_feedforward_torques_follow_the_dynamic_model_and_can_be_disabled():
    r = ControllerRig()
    r.command("ENABLE")
    r.stream(1.0, 0.0, 0.0)
    r.run(0.2)  # accelerating at max_linear_accel
    tq = r.ctl.wheel_torques
    vx = r.ctl.cmd_twist[0]
    ax = CFG.controller.max_linear_accel_m_s2
    want = r.ctl.dyn.feedforward(ax, 0.0, 0.0, ik(vx, 0.0, 0.0), kin_accel=(ax, 0.0, 0.0))
    assert tq == pytest.approx(want, rel=1e-6)
    assert all(t > 0.0 for t in [tq[0], tq[2]])  # left wheels push forward (positive)
    _t, _sp, wire = r.drv.setpoints()[-1]
    assert wire == pytest.approx(want, abs=0.001)

    r2 = ControllerRig(with_controller(CFG, feedforward=False))
    r2.command("ENABLE")
    r2.stream(1.0, 0.0, 0.0)
    r2.run(0.2)
    assert r2.ctl.wheel_torques == (0.0,) * 4
    assert all(tq == [0.0] * 4 for _t, _sp, tq in r2.drv.setpoints())


def test_per_wheel_protocol_sends_one_setpoint_frame_per_driver():
    cfg = with_setpoints(CFG, "per_wheel")
    r = ControllerRig(cfg)
    r.command("ENABLE")
    r.stream(0.3, 0.1, 0.2)
    r.run(0.6)
    ids = {m.arbitration_id for m in r.drv.frames}
    per = {PROTO.node("WheelSetpoint", w.node_id).frame_id for w in cfg.wheels}
    packed = {c.frame_id for c in PROTO.kind("WheelSetpoints")}
    assert per <= ids and not (packed & ids)
    assert r.drv.setpoints()[-1][1] == pytest.approx(ik(0.3, 0.1, 0.2), abs=1e-4)


def test_three_wheel_robot_sends_zero_for_the_missing_slot_of_a_packed_frame():
    cfg = load_robot(CONFIGS / "kiwi3.yaml")
    r = ControllerRig(cfg)
    r.command("ENABLE")
    r.stream(0.2, 0.1, 0.5)
    r.run(0.6)
    want = ik(0.2, 0.1, 0.5, cfg)
    assert r.ctl.wheel_setpoints == pytest.approx(want, abs=1e-9)
    c = PROTO["WheelSetpoints_1"]
    last = [m for m in r.drv.frames if m.arbitration_id == c.frame_id][-1]
    d = c.decode(last.data)
    assert d["speed_3"] == 0.0 and d["torque_3"] == 0.0
    assert d["speed_2"] == pytest.approx(want[2], abs=0.002)
    assert r.ctl.slip_residual == 0.0


# ================================================================================================
# driver supervision

@pytest.mark.parametrize("slot", range(4))
def test_silent_driver_faults_and_every_wheel_is_commanded_zero(slot):
    cc = CFG.controller
    r = ControllerRig()
    r.command("ENABLE")
    r.stream(0.5, 0.0, 0.4)
    r.run(0.5)
    r.drv.silent.add(slot)
    t_silent = r.clock.now()
    r.run(cc.feedback_timeout_s + 0.005)
    assert r.state == "FAULT" and "feedback_timeout" in r.ctl.faults
    t_fault = r.ctl.fault_log[0][0]
    # the last feedback came <= 2 ms before going silent; the fault follows the timeout by a tick
    assert t_silent + cc.feedback_timeout_s - 0.002 < t_fault <= t_silent + cc.feedback_timeout_s + 0.001
    assert not r.ctl.drivers_ok & (1 << slot)
    r.run(0.1)
    for t, sp, tq in r.drv.setpoints():
        if t > t_fault:
            assert sp == [0.0] * 4 and tq == [0.0] * 4
    assert r.drv.decoded("ControllerState")[-1]["fault"] == r.ctl.fault_masks["feedback_timeout"]


def test_driver_that_never_answers_faults_after_enable():
    r = ControllerRig(drivers=False)
    r.command("ENABLE")
    r.run(0.2)
    assert r.state == "FAULT"
    assert set(r.ctl.faults) == {"feedback_timeout", "driver_disabled"}


def test_driver_error_bits_or_fault_state_fault_the_controller():
    for kind in ("error", "state"):
        r = ControllerRig()
        r.command("ENABLE")
        r.stream(0.3, 0.0, 0.0)
        r.run(0.3)
        if kind == "error":
            r.drv.error[2] = 1  # any error bit
        else:
            r.drv.state[2] = r.drv.states["FAULT"]
        r.run(0.01)
        assert r.state == "FAULT" and "driver_error" in r.ctl.faults
        assert r.ctl.wheel_setpoints == (0.0,) * 4
        assert not r.ctl.drivers_ok & (1 << 2)


def test_driver_disabling_itself_while_active_faults():
    r = ControllerRig()
    r.command("ENABLE")
    r.run(0.2)
    r.drv.state[1] = r.drv.states["DISABLED"]
    r.run(0.01)
    assert r.state == "FAULT" and r.ctl.faults == ("driver_disabled",)


def test_driver_errors_while_inactive_only_clear_drivers_ok():
    r = ControllerRig()
    r.run(0.05)
    r.drv.error[0] = 1
    r.run(0.05)
    assert r.state == "INACTIVE" and r.ctl.drivers_ok == 0b1110
    assert r.drv.decoded("ControllerState")[-1]["drivers_ok"] == 0b1110


def test_send_failures_longer_than_the_feedback_timeout_fault_with_bus_error():
    r = ControllerRig()
    r.command("ENABLE")
    r.run(0.2)
    r.bus.fail_send = True
    r.run(CFG.controller.feedback_timeout_s + 0.003)
    assert r.state == "FAULT" and "bus_error" in r.ctl.faults
    assert r.ctl.tx_errors > 0


# ================================================================================================
# odometry

def _feed(ctl, bus, cfg, angles, t, speeds=None):
    """One DriverFeedback per wheel with the given wheel angles (rad) and speeds, then poll + tick."""
    for i, w in enumerate(cfg.wheels):
        cpr = cfg.wheel_motor(i).counts_per_wheel_rev
        bus.inject(PROTO.node("DriverFeedback", w.node_id).message(
            {"position": int(math.floor(angles[i] * cpr / (2 * math.pi))), "speed": speeds[i] if speeds else 0.0,
             "current": 0.0, "state": 0, "error": 0}))
    ctl.poll(t)
    ctl.tick(t)


@pytest.mark.parametrize("twist", [(0.5, 0.0, 2.0), (0.3, -0.4, -1.2), (0.0, 0.6, 0.0), (0.0, 0.0, 3.0)])
def test_odometry_integrates_an_exact_arc_for_a_constant_twist(twist):
    cfg = CFG
    bus = recording_bus(maxlen=16)
    ctl = MotionController(cfg, bus)
    rates = ik(*twist)
    dt = 0.002
    for k in range(1001):  # 2 s of 500 Hz feedback
        t = k * dt
        _feed(ctl, bus, cfg, [w * t for w in rates], t, rates)
    want = integrate_pose(0.0, 0.0, 0.0, *twist, 2.0)
    x, y, psi = ctl.odom_pose
    assert (x, y) == pytest.approx(want[:2], abs=2e-4)  # encoder quantization only
    assert psi == pytest.approx(want[2], abs=2e-4)
    assert ctl.odom_twist == pytest.approx(twist, abs=2e-3)
    # not Euler: an Euler integration of the same samples is off by ~ v * wz * dt * T / 2
    if twist[2] != 0.0 and math.hypot(*twist[:2]) > 0:
        ex = ey = ep = 0.0
        for _ in range(1000):
            c, s = math.cos(ep), math.sin(ep)
            ex += (c * twist[0] - s * twist[1]) * dt
            ey += (s * twist[0] + c * twist[1]) * dt
            ep += twist[2] * dt
        assert math.dist((ex, ey), want[:2]) > 5 * math.dist((x, y), want[:2])


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_odometry_unwraps_the_24_bit_position_counters(direction):
    cfg = CFG
    bus = recording_bus(maxlen=16)
    ctl = MotionController(cfg, bus)
    mod = 1 << PROTO["DriverFeedback_1"].signal("position").length
    cpr = cfg.wheel_motor(0).counts_per_wheel_rev
    rates = ik(direction * 0.5, 0.0, 0.0)
    start = [(mod - 3000 if direction > 0 else 3000) * 2 * math.pi / cpr] * 4
    for k in range(501):
        t = k * 0.002
        _feed(ctl, bus, cfg, [s + w * t for s, w in zip(start, rates)], t, rates)
    x, y, psi = ctl.odom_pose
    assert x == pytest.approx(direction * 0.5, abs=1e-3) and abs(y) < 1e-3 and abs(psi) < 1e-3


def test_slip_residual_measures_wheels_that_disagree():
    bus = recording_bus(maxlen=16)
    ctl = MotionController(CFG, bus)
    good = ik(0.5, 0.0, 0.0)
    _feed(ctl, bus, CFG, [0.0] * 4, 0.0, good)
    assert ctl.slip_residual == pytest.approx(0.0, abs=1e-2)
    bad = list(good)
    bad[0] += 4.0
    _feed(ctl, bus, CFG, [0.0] * 4, 0.002, bad)
    assert ctl.slip_residual == pytest.approx(2.0, rel=1e-6)  # |(I - J J+) e| = 4/2 for X-Mecanum
    assert CFG.kinematics().slip_residual(bad) == ctl.slip_residual


def test_odometry_and_state_frames_at_the_configured_rates():
    r = ControllerRig()
    r.command("ENABLE")
    r.stream(0.4, 0.0, 0.5)
    r.run(1.0)
    poses = r.drv.decoded("OdomPose")
    twists = r.drv.decoded("OdomTwist")
    states = r.drv.decoded("ControllerState")
    assert len(poses) == len(twists) == 101  # 100 Hz over 1 s, both ends
    assert len(states) == 11  # 10 Hz
    p = poses[-1]
    assert (p["x"], p["y"], p["heading"]) == pytest.approx(r.ctl.odom_pose, abs=2e-4)
    st = states[-1]
    assert st["state"] == r.ctl.ACTIVE and st["last_seq"] == r.seq and st["drivers_ok"] == 0b1111
    assert st["fault"] == 0 and st["rejected"] == 0 and st["overruns"] == 0


# ================================================================================================
# bad input, overruns, stats

def test_out_of_range_and_malformed_frames_are_counted_and_ignored():
    r = ControllerRig()
    r.command("ENABLE")
    r.stream(0.3, 0.0, 0.0)
    r.run(0.3)
    before = r.ctl.wheel_setpoints
    tw = PROTO["TwistCommand"]
    good = tw.message({"vx": 0.0, "vy": 0.0, "wz": 0.0})
    bad = [
        can.Message(arbitration_id=PROTO["ControllerCommand"].frame_id, data=[0], is_extended_id=False),   # no such command
        can.Message(arbitration_id=PROTO["ControllerCommand"].frame_id, data=[200], is_extended_id=False),
        can.Message(arbitration_id=tw.frame_id, data=good.data[:5], is_extended_id=False),                 # short DLC
        can.Message(arbitration_id=tw.frame_id, data=bytes(good.data) + b"\0", is_extended_id=False),     # long (9 > 8: CAN FD-ish)
        can.Message(arbitration_id=tw.frame_id, is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(arbitration_id=tw.frame_id, data=good.data, is_extended_id=True),
        can.Message(arbitration_id=0x7FF, data=[1, 2, 3], is_extended_id=False),                           # unknown id
        can.Message(is_error_frame=True, arbitration_id=0, data=[], is_extended_id=False),
        can.Message(arbitration_id=PROTO["EStop"].frame_id, data=[], is_extended_id=False),                # e-stop, DLC 0
        PROTO["DriverFeedback_1"].message({"state": 9}),                                                    # no such state
    ]
    r.bus.inject(*bad)
    r.run(0.002)
    assert r.state == "ACTIVE"  # not even the malformed e-stop stops it: it is not an e-stop
    assert r.ctl.wheel_setpoints == before
    rej = r.ctl.rejected
    assert rej["bad_command"] == 2 and rej["bad_dlc"] == 3 and rej["remote"] == 1
    assert rej["extended"] == 1 and rej["unknown_id"] == 1 and rej["error_frame"] == 1
    assert rej["bad_value"] == 1
    assert r.ctl.rejected_total == 10
    r.run(0.1)
    assert r.drv.decoded("ControllerState")[-1]["rejected"] == 10


def test_rejected_count_on_the_wire_wraps_and_reset_clears_it():
    r = ControllerRig()
    junk = can.Message(arbitration_id=0x7FF, data=[1], is_extended_id=False)
    r.bus.inject(*([junk] * 300))
    r.run(0.15)
    assert r.ctl.rejected_total == 300
    assert r.drv.decoded("ControllerState")[-1]["rejected"] == 300 % 256   # a rolling counter
    assert r.ctl.tx_saturations == 0
    r.bus.inject(*([junk] * 5))
    r.estop()
    r.run(0.01)
    r.command("RESET")
    r.run(0.01)
    r.bus.inject(*([junk] * 2))
    r.run(0.15)
    assert r.state == "INACTIVE" and r.ctl.rejected_total == 307
    assert r.drv.decoded("ControllerState")[-1]["rejected"] == 2            # since the RESET


def test_overruns_are_counted_and_reported_in_controller_state():
    k = {"n": 0}

    def hog(rig, now):  # runs before the controller: every 100th ms it "takes" 2.5 ms
        k["n"] += 1
        if k["n"] % 100 == 0:
            rig.clock.advance(0.0025)

    r = ControllerRig(first=[("hog", 0.001, hog)])
    r.run(1.0)
    sched_overruns = r.sched.stats()["tasks"]["controller"]["overruns"]
    assert sched_overruns > 0 and r.ctl.overruns == sched_overruns
    r.run(0.1)
    assert r.drv.decoded("ControllerState")[-1]["overruns"] == r.ctl.overruns


def test_stage_stats_time_every_stage():
    r = ControllerRig()
    r.command("ENABLE")
    r.stream(0.4, 0.1, 0.2)
    r.run(0.2)
    st = r.ctl.stage_stats()
    assert tuple(st) == STAGES
    for name, s in st.items():
        assert s["count"] == r.ctl.ticks == 201, name
        assert s["max_us"] >= s["mean_us"] >= 0.0
    r.ctl.reset_stage_stats()
    assert r.ctl.stage_stats()["ik"]["count"] == 0


def _stage_run(**ctl) -> ControllerRig:
    r = ControllerRig(**ctl)
    r.log = []                       # every frame the controller sends (the fake drivers take them)
    send = r.bus.send

    def logged(msg, timeout=None):
        r.log.append((msg.timestamp, msg.arbitration_id, bytes(msg.data)))
        send(msg, timeout)
    r.bus.send = logged
    r.command("ENABLE")
    r.stream(0.4, 0.1, 0.2)
    r.run(0.2)
    return r


def test_stages_are_timed_by_the_timer_the_controller_is_given():
    # a counter that moves 1 µs per read: each stage spans exactly two consecutive reads
    r = _stage_run(stage_timer=itertools.count(0, 1000).__next__)
    for name, s in r.ctl.stage_stats().items():
        assert s["count"] == r.ctl.ticks == 201, name
        assert s["mean_us"] == s["max_us"] == 1.0, name
        assert s["total_us"] == 201.0, name


def test_an_untimed_controller_books_no_stage_and_sends_what_a_timed_one_sends():
    untimed, timed = _stage_run(stage_timer=None), _stage_run()
    assert untimed.ctl.ticks == 201
    assert all(s["count"] == 0 for s in untimed.ctl.stage_stats().values())
    assert len(untimed.log) > 400 and untimed.log == timed.log


def test_receive_time_is_the_poll_time_not_the_interface_timestamp():
    # a real-time run over `virtual` or socketcan stamps frames with wall-clock epoch time
    r = ControllerRig()
    r.command("ENABLE")
    r.run(0.01)
    c = PROTO["TwistCommand"]
    r.bus.inject(c.message({"vx": 0.2}, timestamp=1.7e9))
    r.run(0.1)
    assert r.ctl.last_twist_time == pytest.approx(0.011)
    assert r.ctl.target_twist == pytest.approx((0.2, 0.0, 0.0))
    r.run(CFG.controller.command_timeout_s)
    assert r.ctl.cmd_timeout


def test_odometry_skips_a_position_jump_no_wheel_could_make():
    bus = recording_bus(maxlen=16)
    ctl = MotionController(CFG, bus)
    rates = ik(0.5, 0.0, 0.0)
    t = 0.0
    for k in range(251):
        t = k * 0.002
        _feed(ctl, bus, CFG, [w * t for w in rates], t, rates)
    x0 = ctl.odom_pose[0]
    assert x0 == pytest.approx(0.25, abs=1e-3)
    # driver 2 reboots: its counter starts again from 0
    angles = [w * (t + 0.002) for w in rates]
    angles[2] = 0.0
    _feed(ctl, bus, CFG, angles, t + 0.002, rates)
    assert ctl.odom_discontinuities == 1
    assert ctl.odom_pose[0] == pytest.approx(x0, abs=1e-9)
    for k in range(1, 251):  # and odometry carries on from the new reference
        tk = t + 0.002 + k * 0.002
        a = [w * tk for w in rates]
        a[2] = rates[2] * (k * 0.002)
        _feed(ctl, bus, CFG, a, tk, rates)
    assert ctl.odom_pose[0] == pytest.approx(x0 + 0.25, abs=2e-3)
    assert ctl.odom_discontinuities == 1


def test_odometry_keeps_motion_that_arrives_late_after_a_host_stall():
    # The drivers' samples reach the controller 45 ms of wheel motion apart in a single 2 ms
    # step (a stalled host catching up): real motion, within the feedback timeout, so it is
    # integrated, not mistaken for a rebooted driver (0.9 rad per wheel here: more than 2x the
    # top wheel speed over a few loop periods would allow).
    bus = recording_bus(maxlen=16)
    ctl = MotionController(CFG, bus)
    rates = ik(1.0, 0.0, 0.0)
    for k in range(11):
        _feed(ctl, bus, CFG, [w * k * 0.002 for w in rates], k * 0.002, rates)
    x0 = ctl.odom_pose[0]
    _feed(ctl, bus, CFG, [w * (0.020 + 0.045) for w in rates], 0.022, rates)
    assert ctl.odom_discontinuities == 0
    assert ctl.odom_pose[0] == pytest.approx(x0 + 1.0 * 0.045, abs=1e-3)


def test_the_tick_path_works_in_plain_python_floats():
    r = ControllerRig()
    r.command("ENABLE")
    r.stream(0.4, 0.2, 0.3)
    r.run(0.3)
    c = r.ctl
    values = (c.wheel_setpoints + c.wheel_torques + c.wheel_speeds + c.cmd_twist + c.target_twist
              + c.odom_pose + c.odom_twist + (c.slip_residual,))
    assert all(type(v) is float for v in values), [type(v) for v in values]  # no numpy scalars


finite = dict(allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(vx=hst.floats(-8.0, 8.0, **finite), vy=hst.floats(-8.0, 8.0, **finite),
       wz=hst.floats(-12.0, 12.0, **finite), wheel_limit=hst.floats(2.0, 40.0, **finite))
def test_limits_keep_the_direction_of_any_twist(vx, vy, wz, wheel_limit):
    cfg = with_controller(CFG, max_wheel_speed_rad_s=wheel_limit)
    bus = recording_bus(maxlen=8)
    ctl = MotionController(cfg, bus)
    bus.inject(PROTO["ControllerCommand"].message({"command": "ENABLE"}))
    ctl.poll(0.0)
    ctl.tick(0.0)
    bus.inject(PROTO["TwistCommand"].message({"vx": vx, "vy": vy, "wz": wz}))
    ctl.poll(0.001)
    ctl.tick(0.001)
    assert ctl.state_name == "ACTIVE"
    # what the wire carried (0.001 resolution), then scaled by one factor k in [0, 1]
    wx, wy, ww = (round(v * 1000) / 1000 for v in (vx, vy, wz))
    tx, ty, tw = ctl.target_twist
    ref = max((abs(wx), wx, tx), (abs(wy), wy, ty), (abs(ww), ww, tw))
    k = ref[2] / ref[1] if ref[1] != 0.0 else 0.0
    assert -1e-12 <= k <= 1.0 + 1e-12
    assert (tx, ty, tw) == pytest.approx((k * wx, k * wy, k * ww), abs=1e-9)
    assert math.hypot(tx, ty) <= cfg.controller.max_linear_speed_m_s * (1 + 1e-9)
    assert abs(tw) <= cfg.controller.max_angular_speed_rad_s * (1 + 1e-9)
    assert max(abs(w) for w in cfg.kinematics().ik(tx, ty, tw)) <= wheel_limit * (1 + 1e-9)
    # and the first step toward it: same direction, within the acceleration limits
    cx, cy, cw = ctl.cmd_twist
    assert math.hypot(cx, cy) <= cfg.controller.max_linear_accel_m_s2 * 0.001 * (1 + 1e-9)
    assert abs(cw) <= cfg.controller.max_angular_accel_rad_s2 * 0.001 * (1 + 1e-9)
    if (tx, ty, tw) != (0.0, 0.0, 0.0):
        j = max((abs(tx), cx / tx if tx else 0.0), (abs(ty), cy / ty if ty else 0.0),
                (abs(tw), cw / tw if tw else 0.0))[1]
        assert (cx, cy, cw) == pytest.approx((j * tx, j * ty, j * tw), abs=1e-12)
