"""The DJI profile's two nodes, driven frame by frame in simulated time: the emulated C620 (a
MotorDriver behind a fake motor) and the controller's client (a MotionController fed synthesized
feedback frames), plus the proof that the client's multi-turn unwrapping loses no rotor turn over
10^4 turns at the top speed with 1 kHz feedback, and what 100 Hz would do."""

from __future__ import annotations

import math
from pathlib import Path

import can
import pytest

from fakes import FirstOrderMotor, RecordingBus
from rigs import DjiControllerRig as Rig
from holocart.bus import djiesc
from holocart.firmware.config import dji_top_rotor_rev_s, load_robot
from holocart.firmware.driver.node import MotorDriver
from holocart.firmware.profiles.dji.client import MultiTurn
from holocart.firmware.profiles.dji.esc import DjiEscWire
from holocart.firmware.profiles.dji.units import RotorUnits

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "mecanum4_dji.yaml"
MS = 1e-3


def cfg_with(*sets: str):
    return load_robot(CONFIG, list(sets))


def command(esc_id: int, amps: float, esc: str = "c620") -> can.Message:
    c = djiesc.command_codec(esc, esc_id)
    vals = [0.0] * 4
    vals[djiesc.command_slot(esc, esc_id)] = amps
    return c.message_seq(vals)


# --- the multi-turn proof ------------------------------------------------------------------------

def unwrap_run(turns_per_frame: float, frames: int, phase: float = 0.37) -> tuple[int, int]:
    """Synthesized angles of a rotor turning `turns_per_frame` per frame through MultiTurn
    (the client's unwrapper, frames 1 ms apart): (counted, true) counts."""
    cfg = cfg_with()
    u = RotorUnits(cfg, 1, controller=True)
    mt = MultiTurn(u.counts_per_wheel_rev, 1, 6, 150.0, MS, max_gap_s=math.inf)
    start = math.floor(phase * 8192)
    for k in range(frames + 1):
        true = math.floor((phase + k * turns_per_frame) * 8192)
        mt.frame(true % 8192, k * MS)
    return mt.count, math.floor((phase + frames * turns_per_frame) * 8192) - start


@pytest.mark.parametrize("direction", [1, -1])
def test_ten_thousand_rotor_turns_at_top_speed_lose_no_turn_at_1_khz(direction):
    cfg = cfg_with()
    top = dji_top_rotor_rev_s(cfg, 0)                 # rev/s: 154 (the M3508's 482 rpm at the output)
    assert top == pytest.approx(154.2, abs=0.1)
    per_frame = direction * top / cfg.drivers.dji.feedback_hz
    frames = math.ceil(1e4 / abs(per_frame))          # 10^4 rotor turns
    counted, true = unwrap_run(per_frame, frames)
    assert abs(true) >= 1e4 * 8192
    assert counted == true                            # every count, not only every turn


def test_just_under_half_a_turn_between_frames_still_unwraps_and_just_over_aliases():
    counted, true = unwrap_run(0.49, 5000)
    assert counted == true
    counted, true = unwrap_run(0.51, 5000)            # read as -0.49 turn each time
    assert counted != true and counted < 0 < true


def test_at_100_hz_the_same_top_speed_aliases_which_is_why_check_refuses_it():
    cfg = cfg_with()
    per_frame = dji_top_rotor_rev_s(cfg, 0) / 100.0   # 1.54 turns between frames
    counted, true = unwrap_run(per_frame, 1000)
    lost = (true - counted) / 8192
    assert lost == pytest.approx(1000 * 2, abs=1)      # two whole turns lost at every frame
    from holocart.firmware.errors import ConfigError

    with pytest.raises(ConfigError, match="cannot unwrap"):
        cfg_with("drivers.dji.feedback_hz=100")


def test_a_feedback_gap_is_bridged_by_the_speed_estimate():
    cfg = cfg_with()
    u = RotorUnits(cfg, 1, controller=True)
    top = dji_top_rotor_rev_s(cfg, 1)
    mt = MultiTurn(u.counts_per_wheel_rev, 1, 6, 150.0, MS, max_gap_s=0.5 / (1.5 * top))
    rate = 100.0                                      # rev/s: 0.1 turn per ms
    t = 0.0
    for k in range(200):                              # 200 ms of frames and ticks: the estimate settles
        t = k * MS
        mt.frame(math.floor(rate * t * 8192) % 8192, t)
        mt.tick(t)
    t_gap = t + 0.0123                                # 12.3 ms without a frame: 1.23 turns
    mt.frame(math.floor(rate * t_gap * 8192) % 8192, t_gap)
    assert mt.resyncs == 1
    assert mt.count == math.floor(rate * t_gap * 8192)


# --- the emulated ESC ----------------------------------------------------------------------------

def esc(slot: int = 0, *sets: str) -> tuple[MotorDriver, FirstOrderMotor, RecordingBus]:
    cfg = cfg_with(*sets)
    port = FirstOrderMotor.from_motor(cfg.wheel_motor(slot), counts_per_rev=8192 * cfg.wheel_motor(slot).gear_ratio)
    bus = RecordingBus()
    drv = MotorDriver(cfg, slot, bus, port)
    assert isinstance(drv.wire, DjiEscWire)
    return drv, port, bus


def run(drv: MotorDriver, port: FirstOrderMotor, t0: float, t1: float, frames=()) -> float:
    t = t0
    pending = list(frames)
    while t < t1 - 1e-12:
        if pending:
            drv.bus.inject(*pending)   # type: ignore[attr-defined]
            pending = []
        drv.poll(t)
        drv.tick(t)
        port.step(MS)
        t = round(t + MS, 9)
    return t


@pytest.mark.parametrize("slot", [0, 1])                # front_right is inverted, front_left is not
def test_the_esc_drives_its_motor_with_the_current_of_its_byte_pair(slot):
    drv, port, bus = esc(slot)
    esc_id = drv.node_id
    run(drv, port, 0.0, 0.002, [command(esc_id, 7.5)])
    assert port.commanded_a == pytest.approx(7.5)     # the motor's own direction, whatever `inverted`
    other = 1 + esc_id % 4                            # another ESC's current in the same frame
    run(drv, port, 0.002, 0.004, [command(other, -3.0)])
    assert port.commanded_a == 0.0                    # (that frame carries 0 for this ESC)
    assert drv.enabled and drv.rejected == {}


def test_an_esc_above_four_listens_to_0x1ff():
    drv, port, bus = esc(0, "wheels.0.node_id=6")
    run(drv, port, 0.0, 0.002, [command(6, -12.0), command(2, 5.0)])
    assert port.commanded_a == pytest.approx(-12.0, abs=20 / 16384)


def test_the_current_is_clamped_to_the_escs_range():
    drv, port, bus = esc(1)
    msg = command(2, 0.0)
    msg.data = bytearray(msg.data[:2] + (30000).to_bytes(2, "big") + msg.data[4:])   # beyond 16384
    run(drv, port, 0.0, 0.002, [msg])
    assert port.commanded_a == pytest.approx(20.0)


@pytest.mark.parametrize("slot", [0, 1])
def test_feedback_at_1_khz_carries_the_rotor_angle_rpm_and_current(slot):
    drv, port, bus = esc(slot)
    port.viscous = port.coulomb = 0.0
    port.spin(10.0)                                   # wheel rad/s, the motor's direction
    fb = djiesc.feedback_codec("c620", drv.node_id)
    counts_at: list[int] = []
    t = 0.0
    while t < 0.1 - 1e-12:                            # (run(), recording the counter at each tick)
        drv.poll(t)
        counts_at.append(port.true_count)
        drv.tick(t)
        port.step(MS)
        t = round(t + MS, 9)
    frames = bus.decoded(fb)
    assert len(frames) == 100 and all(m.dlc == 8 for m in bus.sent_with_id(fb.frame_id))
    assert [f["angle"] for f in frames] == [c % 8192 for c in counts_at]   # the rotor's own angle
    rpm = 10.0 * cfg_with().wheel_motor(slot).gear_ratio * 60 / (2 * math.pi)
    assert frames[-1]["speed"] == pytest.approx(rpm, abs=2)   # +1833 rpm whatever `inverted`
    assert frames[-1]["temperature"] == 25
    port.stalled = True
    run(drv, port, t, t + 0.005, [command(drv.node_id, -4.0)])
    assert bus.decoded(fb)[-1]["current"] == pytest.approx(-4.0, abs=20 / 16384)


def test_a_slower_feedback_rate_sends_fewer_frames():
    drv, port, bus = esc(1, "drivers.dji.feedback_hz=500")
    run(drv, port, 0.0, 0.100)
    assert len(bus.sent_with_id(0x202)) == 50


def test_when_commands_stop_the_current_is_zeroed_or_held_as_configured():
    drv, port, bus = esc(1)                           # on_silence: zero after 0.1 s
    t = run(drv, port, 0.0, 0.095, [command(2, 6.0)])
    assert port.commanded_a == pytest.approx(6.0, abs=20 / 16384)     # 95 ms of silence: still on
    run(drv, port, t, 0.105)
    assert port.commanded_a == 0.0
    drv, port, bus = esc(1, "drivers.dji.on_silence=hold")
    t = run(drv, port, 0.0, 0.010, [command(2, 6.0)])
    run(drv, port, t, 2.0)
    assert port.commanded_a == pytest.approx(6.0, abs=20 / 16384)


def test_an_esc_that_starts_after_time_zero_boots_silently_first():
    drv, port, bus = esc(1)                           # boot_s 0.2
    t = run(drv, port, 2.0, 2.150, [command(2, 5.0)])
    assert bus.sent_with_id(0x202) == [] and port.commanded_a == 0.0   # commands ignored meanwhile
    t = run(drv, port, t, 2.200)
    run(drv, port, t, 2.300, [command(2, 5.0)])
    assert bus.sent_with_id(0x202) and port.commanded_a == pytest.approx(5.0)
    first = min(m.timestamp for m in bus.sent_with_id(0x202))
    assert first == pytest.approx(2.2, abs=1.5 * MS)


def test_another_node_sending_the_escs_feedback_id_is_counted_not_a_fault():
    drv, port, bus = esc(1)
    fb = djiesc.feedback_codec("c620", 2).message_seq([0, 0, 0.0, 25])
    run(drv, port, 0.0, 0.003, [fb])
    assert drv.id_clashes == 1 and drv.enabled and not drv.error


# --- the controller's client ---------------------------------------------------------------------

def test_the_controller_sends_one_0x200_per_tick_with_zero_currents_until_enabled():
    r = Rig()
    r.step(50)
    assert len(r.bus.sent_with_id(0x200)) == 50 and not r.bus.sent_with_id(0x1FF)
    assert all(v == (0.0, 0.0, 0.0, 0.0) for v in r.currents())
    assert r.ctl.state_name == "INACTIVE"


def test_ids_above_four_go_in_0x1ff_and_only_the_groups_used_are_sent():
    r = Rig("wheels.2.node_id=5", "wheels.3.node_id=6")
    r.step(10)
    assert len(r.bus.sent_with_id(0x200)) == 10 and len(r.bus.sent_with_id(0x1FF)) == 10
    r = Rig(*[f"wheels.{i}.node_id={i + 5}" for i in range(4)])
    r.step(10)
    assert not r.bus.sent_with_id(0x200) and len(r.bus.sent_with_id(0x1FF)) == 10


def test_enable_closes_the_loops_towards_the_setpoints_in_each_motors_direction():
    r = Rig()
    r.step(20)
    r.host.command("ENABLE")
    for _ in range(30):
        r.host.send_twist(0.5, 0.0, 0.0)
        r.step(1)
    assert r.ctl.state_name == "ACTIVE"
    last = r.currents()[-1]                           # the rotors are held at 0 rev/s: full push forward
    inverted = [w.inverted for w in r.cfg.wheels]
    for amps, inv in zip(last, inverted):
        assert abs(amps) > 1.0 and (amps < 0) == inv  # an inverted wheel's motor turns the other way
    assert all(s == 1 for s in r.ctl.driver_states)   # ENABLED


def test_odometry_counts_rotor_turns_through_the_wrap():
    r = Rig()
    r.rev_s = [-100.0, 100.0, 100.0, -100.0]           # forward: the right side's motors turn backwards
    r.step(500)                                       # 0.5 s: 49.9 rotor turns after the first frame
    u = RotorUnits(r.cfg, 1, controller=True)
    expect = 49.9 / u.gear_ratio * 2 * math.pi        # 2.6 wheel turns
    pos = r.ctl.wheel_positions_rad
    assert all(p == pytest.approx(expect, rel=1e-5) for p in pos)
    assert r.ctl.odom_pose[0] == pytest.approx(expect * 0.07625, rel=1e-5)
    assert r.ctl.wheel_speeds[1] == pytest.approx(100 * 2 * math.pi / u.gear_ratio, rel=1e-3)


def test_a_missing_feedback_stream_from_one_esc_faults_the_controller():
    r = Rig()
    r.step(20)
    r.host.command("ENABLE")
    r.step(30)
    assert r.ctl.state_name == "ACTIVE"
    r.silent.add(2)
    r.step(round(r.cfg.controller.feedback_timeout_s / MS) - 1)
    assert r.ctl.state_name == "ACTIVE"               # 19 frames missing: not yet
    r.step(2)
    assert r.ctl.state_name == "FAULT" and "feedback_timeout" in r.ctl.faults
    assert r.ctl.drivers_ok == 0b1011


def test_disable_and_estop_send_zero_currents_and_reset_then_enable_closes_again():
    for stop in ("DISABLE", "ESTOP"):
        r = Rig()
        r.step(10)
        r.host.command("ENABLE")
        for _ in range(20):
            r.host.send_twist(0.5, 0.0, 0.0)
            r.step(1)
        assert any(abs(a) > 1.0 for a in r.currents()[-1])
        if stop == "ESTOP":
            r.host.estop()
        else:
            r.host.command(stop)
        r.step(300)                                   # (the e-stop's ramp ends, the wheels are still)
        tail = r.currents()[-100:]
        assert all(v == (0.0, 0.0, 0.0, 0.0) for v in tail)
        assert r.ctl.state_name == ("FAULT" if stop == "ESTOP" else "INACTIVE")
        if stop == "ESTOP":
            assert r.ctl.client.stops and r.ctl.client.stops[-1][1] == "estop"
            for _ in range(20):                       # twists do not move a latched robot
                r.host.send_twist(0.5, 0.0, 0.0)
                r.step(1)
            assert r.currents()[-1] == (0.0, 0.0, 0.0, 0.0)
            r.host.command("RESET")
            r.step(5)
        r.host.command("ENABLE")
        for _ in range(20):
            r.host.send_twist(0.5, 0.0, 0.0)
            r.step(1)
        assert r.ctl.state_name == "ACTIVE" and any(abs(a) > 1.0 for a in r.currents()[-1])


def test_estop_without_the_ramp_zeroes_the_currents_at_once():
    r = Rig("drivers.dji.estop_ramp=false")
    r.step(10)
    r.host.command("ENABLE")
    for _ in range(20):
        r.host.send_twist(0.5, 0.0, 0.0)
        r.step(1)
    r.host.estop()
    r.step(1)
    assert r.currents()[-1] == (0.0, 0.0, 0.0, 0.0)


def test_another_node_sending_0x200_is_an_id_clash():
    r = Rig()
    r.step(10)
    r.bus.inject(command(1, 3.0))
    r.step(1)
    assert r.ctl.state_name == "FAULT" and "id_clash" in r.ctl.faults


def test_frames_of_the_wrong_length_are_counted_and_change_nothing():
    drv, port, bus = esc(1)
    short = command(2, 5.0)
    short.data = short.data[:4]
    short.dlc = 4
    run(drv, port, 0.0, 0.003, [short])
    assert drv.rejected["bad_dlc"] == 1 and port.commanded_a == 0.0
    r = Rig()
    fb = djiesc.feedback_codec("c620", 1).message_seq([5, 0, 0.0, 25])
    fb.data, fb.dlc = fb.data[:6], 6
    r.bus.inject(fb)
    r.step(1)
    assert r.ctl.rejected["bad_dlc"] == 1 and r.ctl.feedback.count[0] == 1   # (the rig's own frame only)


def test_a_c610_reads_its_current_on_the_c610_scale():
    drv, port, bus = esc(1, "drivers.dji.esc=c610")
    msg = command(2, 0.0, "c610")
    msg.data = bytearray(msg.data[:2] + (2500).to_bytes(2, "big") + msg.data[4:])   # 2500 LSB
    run(drv, port, 0.0, 0.002, [msg])
    assert port.commanded_a == pytest.approx(2.5)     # (a C620 would read 2500 as 3.05 A)
    fb = bus.decoded(djiesc.feedback_codec("c610", 2))
    assert fb and fb[-1]["current"] == pytest.approx(port.measured_current(), abs=0.001)
