"""The motor driver node on a recording fake bus with a first-order motor fake (tests/fakes.py).

The rig is tests/rigs.py's DriverRig (fixtures `rig` and `make_rig` in tests/conftest.py). Time
is driven by hand at drivers.loop_rate_hz: each step the motor integrates one period with the
current of the previous tick, then the driver polls the bus and ticks at the new time, as the
scheduler does.
"""

from __future__ import annotations

import math

import can
import pytest

from holocart.bus.codec import protocol
from holocart.firmware.driver.node import (CURRENT_SHORTFALL_FRACTION, DRIVEN_HARD_FRACTION, OVERCURRENT_FRACTION, STOP_SETTLE_S,
                             MotorDriver)
from fakes import ExactWheel, FirstOrderMotor, RecordingBus
from rigs import BROADCAST, CFG, D, DT, ROOT, packed_codec, with_drivers, with_setpoints

P = protocol()


# ============================================================================================ wire
def test_error_flags_and_states_are_the_dbcs_val_tables():
    fb = P.node("DriverFeedback", 1)
    bits = {k.lower(): v for k, v in P.flags(fb.name, "error").items()}
    assert bits == {"overcurrent": 1, "encoder_loss": 2, "command_range": 4, "watchdog": 8, "estop": 16,
                    "id_clash": 32, "loop_overrun": 64}
    with RecordingBus() as bus:
        drv = MotorDriver(CFG, 0, bus, FirstOrderMotor())
        assert drv.error_bits == bits
        assert {drv.DISABLED: "DISABLED", drv.ENABLED: "ENABLED", drv.FAULT: "FAULT"} == P.choices(fb.name, "state")
        assert drv.latched_mask == sum(bits.values()) & ~bits["watchdog"]   # every bit but the watchdog


def test_a_dbc_whose_val_tables_disagree_with_the_driver_is_a_construction_error(tmp_path):
    from holocart.bus.codec import Protocol
    from holocart.bus.dbc import database
    from holocart.firmware.errors import ProtocolError
    from holocart.firmware.profiles.holocart.driver import check_lifecycle_tables

    text = (ROOT / "bus" / "holocart.dbc").read_text()
    bad = tmp_path / "bits.dbc"
    bad.write_text(text.replace('VAL_ 129 error 1 "OVERCURRENT" 2 "ENCODER_LOSS"', 'VAL_ 129 error 1 "OVERCURRENT" 3 "ENCODER_LOSS"'))
    with pytest.raises(ProtocolError, match="not single bits"):
        check_lifecycle_tables(Protocol(database(str(bad))), "DriverFeedback_1")
    bad = tmp_path / "states.dbc"
    bad.write_text(text.replace('VAL_ 129 state 0 "DISABLED" 1 "ENABLED" 2 "FAULT"', 'VAL_ 129 state 0 "IDLE" 1 "ENABLED" 2 "FAULT"'))
    with pytest.raises(ProtocolError, match="DriverFeedback_1.state"):
        check_lifecycle_tables(Protocol(database(str(bad))), "DriverFeedback_1")


def test_a_slot_outside_the_robot_is_a_construction_error():
    with RecordingBus() as bus, pytest.raises(ValueError, match="slot 9"):
        MotorDriver(CFG, 9, bus, FirstOrderMotor())


# ======================================================================================= lifecycle
def test_driver_boots_disabled_with_zero_current(rig):
    rig.run(0.05)
    assert rig.drv.state == rig.drv.DISABLED and rig.drv.error == 0
    assert rig.motor.commanded_a == 0.0 and rig.motor.speed_rad_s == 0.0
    fb = rig.feedback()
    assert fb and all(f["state"] == rig.drv.DISABLED and f["error"] == 0 for f in fb)


def test_enable_for_its_node_closes_the_velocity_loop(rig):
    rig.enable()
    rig.run(0.4, speed=5.0)
    assert rig.drv.state_name == "ENABLED"
    assert rig.motor.speed_rad_s == pytest.approx(5.0, abs=0.1)
    assert rig.feedback()[-1]["state"] == rig.drv.ENABLED


def test_enable_addressed_to_all_nodes_enables_every_driver(make_rig):
    a, b = make_rig(slot=0), make_rig(slot=3)
    for r in (a, b):
        r.command("ENABLE", node=BROADCAST)
        r.step()
        assert r.drv.enabled


def test_a_command_for_another_node_is_ignored_not_rejected(rig):
    rig.command("ENABLE", node=rig.node_id + 1)
    rig.step()
    assert not rig.drv.enabled
    assert rig.drv.rx_ignored == 1 and not rig.drv.rejected


def test_setpoints_do_not_move_a_disabled_driver_without_auto_enable(rig):
    rig.run(0.2, speed=5.0)
    assert rig.drv.state == rig.drv.DISABLED
    assert rig.motor.set_calls > 0 and rig.motor.commanded_a == 0.0 and rig.motor.speed_rad_s == 0.0
    assert rig.drv.setpoint_speed_rad_s == pytest.approx(5.0, abs=0.002)   # stored, not followed


def test_auto_enable_closes_the_loop_on_the_first_setpoint(make_rig):
    rig = make_rig(with_drivers(CFG, auto_enable=True))
    rig.run(0.05)
    assert not rig.drv.enabled
    rig.step(speed=4.0)
    assert rig.drv.enabled
    rig.run(0.4, speed=4.0)
    assert rig.motor.speed_rad_s == pytest.approx(4.0, abs=0.1)


def test_disable_removes_current_at_once_and_wins_over_auto_enable(make_rig):
    rig = make_rig(with_drivers(CFG, auto_enable=True))
    rig.run(0.3, speed=8.0)
    assert rig.drv.enabled and abs(rig.motor.commanded_a) > 0.0
    rig.command("DISABLE")
    rig.drv.poll(rig.t)                       # the receive handler alone, before any tick
    assert rig.drv.state == rig.drv.DISABLED and rig.motor.commanded_a == 0.0
    rig.run(0.1, speed=8.0)                   # the setpoint stream goes on: DISABLE still wins
    assert rig.drv.state == rig.drv.DISABLED and rig.motor.commanded_a == 0.0
    rig.command("ENABLE")                     # ENABLE re-arms auto-enable
    rig.run(0.05, speed=8.0)
    assert rig.drv.enabled


def test_an_unknown_command_value_is_counted_as_rejected(rig):
    rig.command(7)
    rig.step()
    assert rig.drv.rejected["bad_command"] == 1 and rig.drv.state == rig.drv.DISABLED


def test_enable_is_refused_while_faulted(rig):
    rig.estop()
    rig.step()
    rig.command("ENABLE")
    rig.step()
    assert rig.drv.faulted and rig.drv.refused_commands == 1


# ======================================================================================== watchdog
@pytest.mark.parametrize("mode", ["packed", "per_wheel"])
@pytest.mark.parametrize("speed", [20.0, -12.0])
def test_after_the_last_setpoint_the_wheel_is_at_zero_and_the_driver_disabled_within_timeout_plus_ramp(
        make_rig, mode, speed):
    rig = make_rig(with_setpoints(CFG, mode))
    rig.enable(speed, settle_s=0.5)
    assert rig.motor.speed_rad_s == pytest.approx(speed, abs=0.1)
    t_last = rig.t
    ramp_s = abs(speed) / D.stop_ramp_rad_s2
    # the driver holds the last setpoint until the watchdog expires ...
    rig.run(D.watchdog_timeout_s - 2 * DT)
    assert rig.drv.enabled and rig.drv.error == 0
    assert rig.motor.speed_rad_s == pytest.approx(speed, abs=0.1)
    # ... then ramps down, holds zero until the wheel has been still for STOP_SETTLE_S, and
    # disables itself: within timeout + ramp + settle time (+ the estimate's lag behind the
    # wheel, which is when the driver can see it still, and 3 ticks of detection)
    trace = []
    rig.run(ramp_s + STOP_SETTLE_S + 0.030, each=lambda r: trace.append((r.t, r.drv.state, r.motor.speed_rad_s)))
    t_dis, w_dis = next((t, w) for t, s, w in trace if s == rig.drv.DISABLED)
    assert t_dis - t_last <= D.watchdog_timeout_s + ramp_s + STOP_SETTLE_S + rig.drv.speed_lag_s + 3 * DT
    assert abs(w_dis) < 0.2                                   # the wheel is stopped when it lets go
    assert rig.drv.state == rig.drv.DISABLED                  # disabled, not faulted
    assert rig.drv.errors == ("watchdog",)
    assert rig.motor.commanded_a == 0.0
    assert abs(rig.motor.speed_rad_s) < 0.2
    # the wheel followed the ramp down (within 5 ms of ramp), never reversing
    for t, s, w in trace:
        if s == rig.drv.ENABLED:
            ramp = max(0.0, abs(speed) - D.stop_ramp_rad_s2 * (t - t_last - D.watchdog_timeout_s))
            assert abs(abs(w) - ramp) <= 0.005 * D.stop_ramp_rad_s2
            assert -w * math.copysign(1.0, speed) < rig.drv.speed_resolution_rad_s  # no reversal beyond a count/tick
    fb = rig.feedback()[-1]
    assert fb["state"] == rig.drv.DISABLED and fb["error"] == rig.bit("watchdog")


@pytest.mark.parametrize("mode", ["packed", "per_wheel"])
@pytest.mark.parametrize("feeder", ["setpoint", "command"])
def test_every_frame_addressed_to_the_node_feeds_the_watchdog(make_rig, mode, feeder):
    rig = make_rig(with_setpoints(CFG, mode))
    rig.enable(0.0)
    period = int(round(0.8 * D.watchdog_timeout_s / DT))
    for k in range(int(1.0 / DT)):
        if k % period == 0:
            if feeder == "command":
                rig.command("CLEAR_ERRORS", node=BROADCAST)
            else:
                rig.setpoint(1.0)
        rig.step()
    assert rig.drv.enabled and rig.drv.error == 0


@pytest.mark.parametrize("mode", ["packed", "per_wheel"])
def test_only_the_configured_setpoint_frame_is_accepted(make_rig, mode):
    rig = make_rig(with_setpoints(CFG, mode))
    other = "per_wheel" if mode == "packed" else "packed"
    rig.enable(0.0)
    rig.run(0.5, each=lambda r: r.setpoint(5.0, mode=other))   # the other framing: not ours
    rig.drv.poll(rig.t)
    assert rig.drv.speed_rad_s == pytest.approx(0.0, abs=rig.drv.speed_resolution_rad_s)
    assert rig.drv.error == rig.bit("watchdog") and not rig.drv.enabled   # it fed nothing either
    assert rig.drv.rx_ignored == int(0.5 / DT) and not rig.drv.rejected


def test_frames_for_other_nodes_do_not_feed_the_watchdog(rig):
    rig.enable(0.0)
    other_group = packed_codec(2)
    for k in range(int(0.3 / DT)):
        if k % 10 == 0:
            rig.bus.inject(other_group.message({}, timestamp=rig.t))
            rig.bus.inject(P.node("WheelSetpoint", 2).message({"speed": 1.0}))
            rig.command("CLEAR_ERRORS", node=2)
            rig.bus.inject(P["TwistCommand"].message({"vx": 0.1}))
        rig.step()
    assert rig.drv.state == rig.drv.DISABLED and rig.drv.errors == ("watchdog",)


def test_enable_without_setpoints_times_out(rig):
    rig.enable()
    t_en = rig.t
    t_off = rig.run_until(lambda r: not r.drv.enabled, 1.0)
    assert D.watchdog_timeout_s < t_off - t_en <= D.watchdog_timeout_s + STOP_SETTLE_S + 3 * DT
    assert rig.drv.errors == ("watchdog",)


def test_the_watchdog_bit_is_not_latched_and_enable_clears_it(rig):
    rig.enable(3.0, settle_s=0.2)
    rig.run(0.3)
    assert rig.drv.state == rig.drv.DISABLED and rig.drv.errors == ("watchdog",)
    rig.command("ENABLE")
    rig.step(speed=3.0)
    assert rig.drv.enabled and rig.drv.error == 0


def test_with_auto_enable_a_resumed_setpoint_stream_re_enables_after_a_watchdog_stop(make_rig):
    rig = make_rig(with_drivers(CFG, auto_enable=True))
    rig.run(0.3, speed=5.0)
    rig.run(0.3)
    assert rig.drv.state == rig.drv.DISABLED and rig.drv.errors == ("watchdog",)
    rig.run(0.3, speed=5.0)
    assert rig.drv.enabled and rig.drv.error == 0
    assert rig.motor.speed_rad_s == pytest.approx(5.0, abs=0.15)


def test_a_setpoint_during_the_watchdog_ramp_does_not_cancel_the_stop(rig):
    rig.enable(20.0, settle_s=0.4)
    rig.run_until(lambda r: r.drv.stopping, 0.5)
    rig.run(0.03, speed=20.0)
    assert rig.drv.stopping and rig.drv.target_speed_rad_s < 20.0 - D.stop_ramp_rad_s2 * 0.025
    rig.run_until(lambda r: r.drv.state == r.drv.DISABLED, 0.3, speed=20.0)


def test_enable_during_the_watchdog_ramp_resumes_control(rig):
    rig.enable(20.0, settle_s=0.4)
    rig.run_until(lambda r: r.drv.stopping, 0.5)
    rig.command("ENABLE")
    rig.step(speed=10.0)
    assert rig.drv.enabled and not rig.drv.stopping and rig.drv.error == 0
    rig.run(0.4, speed=10.0)
    assert rig.motor.speed_rad_s == pytest.approx(10.0, abs=0.1)


# ========================================================================================== e-stop
def test_estop_in_coast_mode_latches_fault_and_cuts_current_inside_the_receive_handler(make_rig):
    rig = make_rig(with_drivers(CFG, stop_mode=D.stop_mode.model_copy(update={"estop": "coast"})))
    rig.enable(10.0, settle_s=0.3)
    assert abs(rig.motor.commanded_a) > 0.0
    rig.estop()
    rig.drv.poll(rig.t)                         # handler only: no tick yet
    assert rig.drv.faulted and rig.motor.commanded_a == 0.0
    assert rig.drv.errors == ("estop",)
    rig.run(0.2, speed=10.0)                    # setpoints keep coming: nothing moves
    assert rig.drv.faulted and rig.motor.commanded_a == 0.0 and rig.drv.current_command_a == 0.0
    fb = rig.feedback()[-1]
    assert fb["state"] == rig.drv.FAULT and fb["error"] == rig.bit("estop")


def test_estop_in_ramp_mode_latches_at_once_brakes_along_the_ramp_then_cuts_torque(rig):
    rig.enable(10.0, settle_s=0.3)
    rig.estop()
    rig.drv.poll(rig.t)                         # handler only: the latch is immediate
    assert rig.drv.faulted and rig.drv.errors == ("estop",) and rig.drv.quick_stopping
    ramp_s = 10.0 / D.stop_ramp_rad_s2
    trace = []
    rig.run(ramp_s + STOP_SETTLE_S + 0.05, speed=10.0,   # setpoints keep asking for speed
            each=lambda r: trace.append((r.t, r.motor.speed_rad_s, r.drv.quick_stopping)))
    t0 = trace[0][0]
    for t, w, _ in trace:                       # braking, never pushed back up by the setpoints
        assert w <= max(0.0, 10.0 - D.stop_ramp_rad_s2 * (t - t0)) + 0.005 * D.stop_ramp_rad_s2 + 0.1
    assert abs(rig.motor.speed_rad_s) < 0.2
    assert not rig.drv.quick_stopping and rig.drv.faulted
    assert rig.motor.commanded_a == 0.0 and rig.drv.current_command_a == 0.0
    t_off = next(t for t, _, q in trace if not q)
    assert t_off - t0 <= ramp_s + STOP_SETTLE_S + 0.02
    fb = rig.feedback()[-1]
    assert fb["state"] == rig.drv.FAULT and fb["error"] == rig.bit("estop")


def test_estop_is_cleared_only_by_clear_errors_and_then_needs_enable(rig):
    rig.estop()
    rig.step()
    for cmd in ("ENABLE", "DISABLE"):
        rig.command(cmd)
        rig.step()
        assert rig.drv.faulted and rig.drv.errors == ("estop",)
    rig.command("CLEAR_ERRORS", node=BROADCAST)
    rig.step()
    assert rig.drv.state == rig.drv.DISABLED and rig.drv.error == 0
    rig.run(0.1, speed=2.0)
    assert rig.drv.state == rig.drv.DISABLED
    rig.enable(2.0)
    assert rig.drv.enabled


# ========================================================================================== faults
def test_a_stalled_motor_held_at_the_current_limit_latches_over_current(make_rig):
    rig = make_rig()
    rig.motor.stalled = True
    limit = CFG.wheel_motor(0).current_limit_a
    rig.enable(10.0)
    t_sat = rig.run_until(lambda r: abs(r.motor.measured_current()) >= OVERCURRENT_FRACTION * limit, 0.5,
                          speed=10.0)
    t_fault = rig.run_until(lambda r: r.drv.faulted, 2.0, speed=10.0)
    assert D.overcurrent_time_s <= t_fault - t_sat <= D.overcurrent_time_s + 2 * DT
    assert rig.drv.errors == ("overcurrent",)           # a stall is not an encoder loss
    assert rig.motor.commanded_a == 0.0
    assert rig.feedback()[-1]["error"] == rig.bit("overcurrent")


def test_current_at_the_limit_for_less_than_the_over_current_time_does_not_trip(rig):
    rig.motor.stalled = True
    rig.enable(10.0)
    rig.run(D.overcurrent_time_s * 0.8, speed=10.0)
    rig.motor.stalled = False
    rig.run(1.0, speed=10.0)
    rig.run(1.0, speed=-24.0)                            # a big reversal saturates briefly too
    assert rig.drv.enabled and rig.drv.error == 0


@pytest.mark.parametrize("when", ["at_rest", "at_speed"])
def test_a_dead_encoder_while_driven_latches_encoder_loss(rig, when):
    if when == "at_rest":
        rig.motor.dead_encoder = True
        rig.enable(10.0)
    else:
        rig.enable(10.0, settle_s=0.4)
        rig.motor.dead_encoder = True
    t0 = rig.t
    t_fault = rig.run_until(lambda r: r.drv.faulted, 1.0, speed=10.0)
    assert rig.drv.errors == ("encoder_loss",)
    assert t_fault - t0 < D.overcurrent_time_s           # found before the current timer could
    assert t_fault - t0 >= D.encoder_loss_time_s
    assert rig.motor.commanded_a == 0.0


@pytest.mark.parametrize("stalled,amps,faults", [
    (True, 0.4, ()),                      # gentle current, frozen counter: not driven hard
    (True, 0.7, ()),                      # driven hard but the full current flows: a stall, not a lost encoder
    (False, 0.4, ()),                     # gentle current on a free rotor with a dead counter
    (False, 0.7, ("encoder_loss",)),      # driven hard, back-EMF eats the current, counter frozen
])
def test_encoder_loss_needs_a_hard_drive_and_a_turning_rotor(rig, stalled, amps, faults):
    """Feed-forward torque only (speed setpoint 0; the dead counter keeps the PI silent): the
    command is `amps` × the current limit."""
    rig.motor.stalled = stalled
    rig.motor.dead_encoder = True
    torque = amps * rig.drv.torque_limit_nm
    rig.enable(0.0)
    rig.run(0.8 * D.overcurrent_time_s, speed=0.0, torque=torque)
    assert rig.drv.errors == faults
    if not faults:
        assert abs(rig.drv.current_command_a) == pytest.approx(amps * rig.drv.current_limit_a, rel=1e-3)
        assert (amps >= DRIVEN_HARD_FRACTION) == (abs(rig.drv.current_command_a) >= DRIVEN_HARD_FRACTION
                                                  * rig.drv.current_limit_a)
    else:
        assert abs(rig.motor.measured_current()) < (1 - CURRENT_SHORTFALL_FRACTION) * amps * rig.drv.current_limit_a


@pytest.mark.parametrize("mode", ["packed", "per_wheel"])
def test_a_speed_setpoint_beyond_the_controllers_wheel_limit_latches_command_out_of_range(make_rig, mode):
    rig = make_rig(with_setpoints(CFG, mode))
    limit = CFG.controller.max_wheel_speed_rad_s      # (not the motor's free speed, which is higher)
    assert limit < CFG.wheel_motor(0).free_speed_rad_s and rig.drv.max_speed_rad_s == limit
    rig.enable(0.0)
    rig.run(0.2, speed=limit)                            # the controller's own limit: accepted
    assert rig.drv.enabled and rig.drv.error == 0
    rig.setpoint(-(limit + 0.01))
    rig.drv.poll(rig.t)
    assert rig.drv.faulted and rig.drv.errors == ("command_range",)
    assert rig.drv.range_faults == 1
    # a command fault brakes the wheel along the stop ramp (default stop_mode.command: ramp)
    assert rig.drv.quick_stopping and rig.drv.target_speed_rad_s == pytest.approx(rig.drv.speed_rad_s)
    ramp_s = limit / D.stop_ramp_rad_s2
    rig.run(ramp_s + STOP_SETTLE_S + 0.05, speed=limit)   # setpoints keep coming: ignored
    assert rig.drv.faulted and not rig.drv.quick_stopping and rig.motor.commanded_a == 0.0
    assert abs(rig.motor.speed_rad_s) < 0.1


def test_a_range_fault_in_coast_mode_cuts_the_current_inside_the_receive_handler(make_rig):
    rig = make_rig(with_drivers(CFG, stop_mode=D.stop_mode.model_copy(update={"command": "coast"})))
    rig.enable(10.0, settle_s=0.3)
    rig.setpoint(40.0)
    rig.drv.poll(rig.t)
    assert rig.drv.errors == ("command_range",) and rig.motor.commanded_a == 0.0
    assert not rig.drv.quick_stopping


def test_the_configured_max_speed_overrides_the_free_speed(make_rig):
    rig = make_rig(with_drivers(CFG, max_speed_rad_s=10.0))   # (below the controller's 25 rad/s)
    rig.enable(9.99, settle_s=0.05)
    assert rig.drv.error == 0
    rig.step(speed=10.05)
    assert rig.drv.errors == ("command_range",)


@pytest.mark.parametrize("bad", [(math.nan, 0.0), (math.inf, 0.0), (1.0, math.nan), (1.0, -math.inf)])
def test_a_non_finite_setpoint_latches_command_out_of_range(rig, bad):
    rig.enable(1.0)
    values = {"speed": bad[0], "torque": bad[1]}
    c = rig.sp_packed
    vals = tuple(values["speed" if n.startswith("speed") else "torque"] if n.endswith(f"_{rig.slot}") else 0.0
                 for n in c.signal_names)
    rig.drv.handlers[c.frame_id](vals, rig.t)
    assert rig.drv.faulted and rig.drv.errors == ("command_range",)
    rig.run(0.2, speed=1.0)
    assert rig.motor.commanded_a == 0.0 and math.isfinite(rig.drv.speed_rad_s)


# ================================================================================ malformed frames
def _ours(rig) -> int:
    return rig.sp_packed.frame_id


@pytest.mark.parametrize("kind,reason", [
    ("short_dlc", "bad_dlc"), ("long_dlc", "bad_dlc"), ("empty", "bad_dlc"), ("unknown_id", "unknown_id"),
    ("remote", "remote"), ("error_frame", "error_frame"), ("extended", "extended"),
])
def test_malformed_frames_are_counted_and_ignored(rig, kind, reason):
    rig.enable(0.0)
    good = rig.sp_packed.message({f"speed_{rig.slot}": 5.0})
    msgs = {
        "short_dlc": can.Message(arbitration_id=_ours(rig), data=good.data[:7], is_extended_id=False),
        "long_dlc": can.Message(arbitration_id=P["DriverCommand"].frame_id, data=b"\x01\x01\x00",
                                is_extended_id=False),
        "empty": can.Message(arbitration_id=P["EStop"].frame_id, data=b"", is_extended_id=False),
        "unknown_id": can.Message(arbitration_id=0x555, data=good.data, is_extended_id=False),
        "remote": can.Message(arbitration_id=_ours(rig), is_remote_frame=True, dlc=8, is_extended_id=False),
        "error_frame": can.Message(is_error_frame=True, arbitration_id=_ours(rig)),
        "extended": can.Message(arbitration_id=_ours(rig), data=good.data, is_extended_id=True),
    }
    t0, rx0 = rig.t, rig.drv.rx_frames
    n = int(0.3 / DT)
    for _ in range(n):
        rig.bus.inject(msgs[kind])
        rig.step()
    assert rig.drv.rejected == {reason: n}
    assert rig.drv.rx_frames == rx0 + n and rig.drv.rx_ignored == 0
    assert rig.drv.setpoint_speed_rad_s == 0.0 and rig.motor.speed_rad_s == pytest.approx(0.0, abs=1e-9)
    # none of them fed the watchdog (the driver stopped) and none latched a fault
    assert rig.drv.state == rig.drv.DISABLED and rig.drv.errors == ("watchdog",)
    assert rig.t - t0 > D.watchdog_timeout_s


def test_valid_frames_for_other_nodes_are_ignored_not_rejected(rig):
    others = [P.node("DriverFeedback", 2).message({"speed": 3.0}), P["TwistCommand"].message({"vx": 1.0}),
              P.node("WheelSetpoint", 3).message({"speed": 50.0}), packed_codec(2).message({"speed_2": 60.0}),
              P["ControllerCommand"].message({"command": 1})]
    rig.bus.inject(*others)
    rig.step()
    assert rig.drv.rx_ignored == len(others) and not rig.drv.rejected and rig.drv.error == 0


# ======================================================================================= inversion
def test_an_inverted_wheel_drives_its_motor_negatively_and_feeds_back_positive(make_rig):
    rig = make_rig(slot=1)
    assert CFG.wheels[1].inverted
    rig.enable(8.0)
    rig.step(5, speed=8.0)
    assert rig.motor.commanded_a < 0.0 < rig.drv.current_command_a
    rig.run(0.4, speed=8.0)
    assert rig.motor.speed_rad_s == pytest.approx(-8.0, abs=0.1)
    assert rig.drv.speed_rad_s == pytest.approx(8.0, abs=0.1)
    fb = rig.feedback()
    assert fb[-1]["speed"] == pytest.approx(8.0, abs=0.1)
    assert fb[-1]["position"] > fb[-50]["position"]      # counts up in the wheel convention
    assert rig.motor.true_count < 0 < rig.drv.position_counts == -rig.motor.true_count


def test_an_inverted_wheel_feed_forward_torque_reaches_the_motor_negated(make_rig):
    cfg = with_drivers(CFG, velocity_kp_nm_s_per_rad=0.0, velocity_ki_nm_per_rad=0.0)
    a, b = make_rig(cfg, slot=0), make_rig(cfg, slot=1)
    m = CFG.wheel_motor(0)
    expected = 1.0 / (m.torque_constant_nm_per_a * m.gear_ratio * m.gear_efficiency)
    for r, sign in ((a, 1.0), (b, -1.0)):
        r.enable(0.0)
        r.step(speed=0.0, torque=1.0)
        assert r.motor.commanded_a == pytest.approx(sign * expected, rel=1e-3)
        assert r.drv.current_command_a == pytest.approx(expected, rel=1e-3)


def test_the_current_command_never_exceeds_the_limit(rig):
    limit = CFG.wheel_motor(0).current_limit_a
    rig.enable(0.0)
    peak = []
    rig.run(0.2, speed=0.0, torque=30.0, each=lambda r: peak.append(abs(r.motor.commanded_a)))
    rig.run(0.2, speed=-30.0, torque=-30.0, each=lambda r: peak.append(abs(r.motor.commanded_a)))
    assert max(peak) == pytest.approx(limit, rel=1e-12) and max(peak) <= limit


# ========================================================================================= encoder
@pytest.mark.parametrize("slot,speed", [(0, 60.0), (0, -60.0), (1, 45.0)])
def test_position_in_feedback_stays_continuous_through_many_counter_wraps(make_rig, slot, speed):
    rig = make_rig(slot=slot, viscous_nm_s_per_rad=0.0, coulomb_nm=0.0, supply_voltage_v=None,
                   count_offset=65_000)
    rig.motor.spin(speed)
    c0 = rig.motor.true_count
    sign = -1 if CFG.wheels[slot].inverted else 1
    truth = {}
    rig.run(3.0, each=lambda r: truth.__setitem__(round(r.t / DT), sign * (r.motor.true_count - c0)))
    wraps = abs(rig.motor.true_count - c0) / (1 << rig.motor.counter_bits)
    assert wraps > 20
    pos_mod = 1 << rig.fb.signal("position").length
    fb = rig.feedback()
    unwrapped, prev, acc = [], None, 0
    for f in fb:
        p = f["position"]
        if prev is not None:
            dp = (p - prev) % pos_mod
            acc += dp - pos_mod if dp >= pos_mod // 2 else dp
        prev = p
        unwrapped.append(acc)
    first = truth[round(fb[0]["_t"] / DT)]
    for f, u in zip(fb, unwrapped):
        assert u + first == truth[round(f["_t"] / DT)]
    assert fb[0]["position"] == first % pos_mod
    assert rig.drv.position_counts == truth[rig.k]
    assert rig.drv.position_rad == pytest.approx(truth[rig.k] * 2 * math.pi / rig.drv.counts_per_rev)


#: the estimator's window in ticks, from the config: speed_window_s in whole ticks, at least one
WINDOW = max(1, round(D.speed_window_s / DT))


def window_bound(drv) -> float:
    """One count per estimator window, as a speed: 2π / (N · M · dt)."""
    return 2 * math.pi / drv.counts_per_rev / (WINDOW * DT)


def estimator_lag() -> float:
    """Lag of the estimate behind the wheel under a constant acceleration, from the config: the
    window's middle (M·dt/2 ago) plus the first-order filter's (1 − α)/α periods."""
    alpha = 1 - math.exp(-2 * math.pi * D.speed_filter_hz * DT)
    return WINDOW * DT / 2 + (1 - alpha) / alpha * DT


@pytest.mark.parametrize("speed", [0.37, 3.3, 7.77, -12.345, 29.1])
def test_speed_estimate_is_within_one_count_per_window_of_the_true_speed(make_rig, speed):
    """The estimator's bound (it was one count per tick before the counts-per-window estimator,
    which divides it by the window's length in ticks)."""
    rig = make_rig(viscous_nm_s_per_rad=0.0, coulomb_nm=0.0, supply_voltage_v=None)
    rig.motor.spin(speed)
    q = window_bound(rig.drv)
    assert rig.drv.speed_window_ticks == WINDOW
    assert q == pytest.approx(rig.drv.speed_error_bound_rad_s)
    assert rig.drv.speed_resolution_rad_s == pytest.approx(2 * math.pi / rig.drv.counts_per_rev / DT)
    rig.run(0.05)                                             # filter transient: many time constants
    n0 = len(rig.feedback())
    errs = []
    rig.run(1.0, each=lambda r: errs.append(r.drv.speed_rad_s - speed))
    assert max(abs(e) for e in errs) <= q
    half_lsb = rig.fb.signal("speed").scale / 2
    fb_errs = [f["speed"] - speed for f in rig.feedback()[n0:]]
    assert max(abs(e) for e in fb_errs) <= q + half_lsb + 1e-12
    # ... and the quantization is really there (no magic knowledge of the true speed)
    assert max(abs(e) for e in errs) > 0.05 * q
    assert len({round(f["speed"], 6) for f in rig.feedback()[n0:]}) > 1


@pytest.mark.parametrize("rate_hz,ticks", [(1000.0, 6), (500.0, 3), (250.0, 2), (100.0, 1), (40.0, 1)])
def test_the_speed_window_is_speed_window_s_in_whole_ticks_at_any_loop_rate(make_rig, rate_hz, ticks):
    """The window is a time (the loop's phase margin depends on the lag in seconds, with Kp in SI
    units), rounded to whole ticks and never shorter than one: at 100 Hz the estimator is the
    plain per-tick difference."""
    rig = make_rig(with_drivers(CFG, loop_rate_hz=rate_hz, speed_window_s=0.006))
    assert rig.drv.speed_window_ticks == ticks
    dt = 1.0 / rate_hz
    assert rig.drv.speed_error_bound_rad_s == pytest.approx(2 * math.pi / rig.drv.counts_per_rev / (ticks * dt))
    alpha = 1 - math.exp(-2 * math.pi * D.speed_filter_hz * dt)
    assert rig.drv.speed_lag_s == pytest.approx(ticks * dt / 2 + (1 - alpha) / alpha * dt)


@pytest.mark.parametrize("speed,accel", [(0.0, 40.0), (12.0, -25.0), (-3.0, 150.0)])
def test_under_a_constant_acceleration_the_estimate_lags_by_half_the_window_plus_the_filter(
        make_rig, speed, accel):
    """At a constant acceleration the windowed speed is exactly the wheel's speed at the window's
    middle, then the filter adds its (1 − α)/α periods: the estimate is the speed of `lag` ago,
    within the one-count-per-window bound (an exactly integrated wheel: no truth error)."""
    wheel = ExactWheel.from_motor(CFG.wheel_motor(0), speed_rad_s=speed, accel_rad_s2=accel)
    rig = make_rig(motor=wheel)
    lag = estimator_lag()
    assert lag == pytest.approx(rig.drv.speed_lag_s)
    q = window_bound(rig.drv)
    rig.run(0.05)                                             # window filled, filter transient gone
    lagged, now = [], []
    rig.run(0.3, each=lambda r: (lagged.append(r.drv.speed_rad_s - (r.motor.speed_rad_s - accel * lag)),
                                 now.append(r.drv.speed_rad_s - r.motor.speed_rad_s)))
    assert max(abs(e) for e in lagged) <= q + 1e-9
    assert max(abs(e) for e in lagged) > 0.05 * q             # quantized, not the truth
    # the lag is real: against the present speed the error is the lag times the acceleration
    assert sum(now) / len(now) == pytest.approx(-accel * lag, abs=q)
    assert rig.drv.state == rig.drv.DISABLED                  # the estimator runs in every state


@pytest.mark.parametrize("every", [1, 2, 5])
def test_a_ramp_with_its_feed_forward_leaves_the_pi_only_quantization_to_trim(make_rig, every):
    """The root of the early traction loss: against the lagging estimate a ramp looks like a
    constant speed error of lag × acceleration, and Kp adds that much torque to the feed-forward
    (0.5 × 3.6 ms × 100 rad/s² = 0.18 N·m here, a third of the ramp's own torque). Against the
    matched reference the PI's share stays at what quantization explains: Kp × one count per
    window plus Ki × one count, whether setpoints come every tick or every few (interpolated over
    their interval, as the controller's feed-forward is sized)."""
    wheel = ExactWheel.from_motor(CFG.wheel_motor(0))
    rig = make_rig(motor=wheel)
    accel = 100.0
    torque = wheel.inertia_kgm2 * accel                      # exactly the ramp's torque
    rig.enable(0.0)
    nm_per_a = wheel.nm_per_a
    trims, lags = [], []
    t0 = rig.t
    for k in range(1, 200):
        if k % every == 0:
            rig.setpoint(accel * k * DT, torque)
        rig.step()
        trims.append(rig.drv.current_command_a * nm_per_a - rig.drv.setpoint_torque_nm)
        lags.append(accel * (rig.t - t0) - rig.motor.speed_rad_s)
    assert abs(rig.drv.setpoint_torque_nm - torque) <= 0.0005  # (the wire's torque LSB)
    q = window_bound(rig.drv)
    allowed = D.velocity_kp_nm_s_per_rad * q + D.velocity_ki_nm_per_rad * 2 * math.pi / rig.drv.counts_per_rev
    allowed += 0.0005 * 2                                     # the feed-forward's rounding on the wire
    assert max(abs(v) for v in trims[2 * WINDOW:]) <= allowed
    # ... and the wheel really ramps: it follows the setpoints one setpoint interval behind
    assert max(abs(v - accel * every * DT) for v in lags[2 * WINDOW:]) <= accel * DT + q


# =================================================================================== velocity loop
@pytest.mark.parametrize("start,target", [(0.0, 10.0), (0.0, -10.0), (10.0, -10.0), (0.0, 25.0)])
def test_velocity_loop_tracks_a_step_setpoint(rig, start, target):
    """Stated performance with the default gains (Kp 0.5, Ki 5 at the wheel, J 5.3e-3 kg m², a
    6-tick speed window): within 2 % of the step (or 0.2 rad/s) after 0.20 s (measured:
    0.09-0.18 s), mean error of the last 0.2 s of a 1 s window below 0.02 rad/s, overshoot below
    25 % (measured: 3-10 %, from the PI zero at Ki/Kp = 10 rad/s and the estimator's lag)."""
    rig.enable(start, settle_s=0.5 if start else 0.0)
    t0 = rig.t
    trace = []
    rig.run(1.0, speed=target, each=lambda r: trace.append((r.t - t0, r.motor.speed_rad_s)))
    step = abs(target - start)
    band = max(0.02 * step, 0.2)
    settled = [abs(w - target) <= band for _, w in trace]
    last_out = max((t for (t, _), ok in zip(trace, settled) if not ok), default=0.0)
    assert last_out <= 0.20
    tail = [w - target for t, w in trace if t > 0.8]
    assert abs(sum(tail) / len(tail)) < 0.02
    overshoot = max((w - target) * math.copysign(1, target - start) for _, w in trace)
    assert overshoot < 0.25 * step
    assert rig.drv.error == 0


def test_anti_windup_the_integral_stops_growing_once_the_output_saturates(make_rig):
    """A stall held for 0.2 s or for 0.8 s ends the same way once released: the integrator froze
    when the current hit the limit instead of winding up for as long as the wheel was held."""
    peaks = []
    for hold_s in (0.2, 0.8):
        r = make_rig()
        r.enable(0.0)
        r.motor.stalled = True
        r.run(hold_s, speed=10.0)
        assert abs(r.motor.commanded_a) == pytest.approx(CFG.wheel_motor(0).current_limit_a)
        r.motor.stalled = False
        ws = []
        r.run(0.8, speed=10.0, each=lambda rr: ws.append(rr.motor.speed_rad_s))
        peaks.append(max(ws))
        assert r.motor.speed_rad_s == pytest.approx(10.0, abs=0.1) and r.drv.error == 0
    assert peaks[1] == pytest.approx(peaks[0], abs=0.05)


# ======================================================================== feedback and heartbeat
def test_feedback_and_heartbeat_go_out_at_their_rates_in_every_state(rig):
    def window(state_name):
        n_fb, n_hb = len(rig.feedback()), len(rig.heartbeats())
        rig.run(1.0, speed=2.0 if state_name != "DISABLED" else None)
        fb, hb = rig.feedback()[n_fb:], rig.heartbeats()[n_hb:]
        assert rig.drv.state_name == state_name
        assert abs(len(fb) - D.feedback_rate_hz) <= 1 and abs(len(hb) - D.heartbeat_rate_hz) <= 1
        assert {f["state"] for f in fb} == {rig.drv.state} == {h["state"] for h in hb}
        gaps = [b["_t"] - a["_t"] for a, b in zip(fb, fb[1:])]
        assert max(gaps) == pytest.approx(1.0 / D.feedback_rate_hz, abs=1e-9)

    window("DISABLED")
    rig.command("ENABLE")
    window("ENABLED")
    rig.estop()
    window("FAULT")
    hb = rig.heartbeats()[-1]
    assert hb["error"] == rig.bit("estop")


def test_the_heartbeat_counter_rolls_over(make_rig):
    rig = make_rig(with_drivers(CFG, heartbeat_rate_hz=200.0))
    rig.run(1.5)
    counters = [h["counter"] for h in rig.heartbeats()]
    mod = 1 << rig.hb.signal("counter").length
    assert len(counters) > mod
    assert counters == [i % mod for i in range(len(counters))]


def test_feedback_reports_the_measured_current_and_telemetry_agrees(make_rig):
    rig = make_rig(slot=1)                         # inverted: the port sees the opposite sign
    rig.enable(15.0)
    rig.step(3, speed=15.0)
    fb = rig.feedback()[-1]
    tel = rig.drv.telemetry()
    assert rig.motor.measured_current() < 0 < tel.current_measured_a
    assert fb["current"] == pytest.approx(tel.current_measured_a, abs=0.011)
    assert fb["speed"] == pytest.approx(tel.speed_rad_s, abs=0.0011)
    assert fb["state"] == tel.state and tel.state_name == "ENABLED"
    assert tel.setpoint_speed_rad_s == pytest.approx(15.0, abs=0.001) == tel.target_speed_rad_s
    assert tel.position_counts == rig.drv.position_counts and tel.time_s == rig.t
    rig.run(0.5)                                   # watchdog: disabled, current 0 on the wire
    assert rig.feedback()[-1]["current"] == 0.0


def test_send_failures_are_counted_never_raised(rig):
    rig.bus.fail_send = True
    rig.enable(3.0)
    rig.run(0.1, speed=3.0)
    assert rig.drv.tx_errors > 0 and rig.drv.tx_frames == 0 and rig.drv.enabled
