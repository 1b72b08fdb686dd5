"""The motor/encoder port the firmware drives: motor frame signs, current and voltage limits,
the torque-speed curve, encoder resolution, 16-bit wrapping, and the fault hooks."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from holocart.firmware.config import load_robot
from holocart.firmware.runtime.port import MotorPort
from holocart.sim.plant.encoder import Encoder
from holocart.sim.plant.motor import DCMotor
from holocart.sim.plant.plant import Plant, with_plant

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
G = 9.80665


@pytest.fixture
def mecanum():
    return load_robot(CONFIG_DIR / "mecanum4.yaml")


def test_ports_implement_the_motor_port_protocol(mecanum):
    plant = Plant(mecanum)
    assert len(plant.ports) == 4
    for port in plant.ports:
        assert port.counter_bits == 16
        for name in ("set_current", "encoder_count", "measured_current"):
            assert callable(getattr(port, name))
        assert name in MotorPort.__dict__
        assert 0 <= port.encoder_count() < 2**16


def test_inverted_wheel_turns_and_counts_in_the_motor_frame(mecanum):
    """front_left is not inverted, front_right is: +1 A turns front_left positively and counts
    up; it turns front_right negatively and still counts up (its encoder is in the motor frame);
    turning front_right positively counts down."""
    plant = Plant(mecanum)
    fl, fr = plant.ports[0], plant.ports[1]
    c0 = (fl.encoder_count(), fr.encoder_count())
    fl.set_current(1.0)
    fr.set_current(1.0)
    plant.advance(0.05)
    t = plant.truth()
    assert t.wheel_speeds[0] > 0 and t.wheel_speeds[1] < 0
    assert t.wheel_torques[0] > 0 and t.wheel_torques[1] < 0
    up = lambda a, b: (b - a) % 2**16 < 2**15  # noqa: E731 - counter moved forward
    assert up(c0[0], fl.encoder_count()) and up(c0[1], fr.encoder_count())
    assert fl.measured_current() == pytest.approx(1.0) and fr.measured_current() == pytest.approx(1.0)
    plant2 = Plant(mecanum)
    start = plant2.ports[1].encoder_count()
    plant2.drive_wheel_speeds([0.0, 2.0, 0.0, 0.0])  # front_right turns positively
    plant2.advance(0.01)
    assert not up(start, plant2.ports[1].encoder_count())


@pytest.mark.parametrize("where", ["motor", "wheel"])
def test_encoder_counts_per_wheel_revolution(mecanum, where):
    cfg = mecanum.model_copy(update={"motor": mecanum.motor.model_copy(update={"encoder_at": where})})
    cpw = cfg.wheel_motor(0).counts_per_wheel_rev
    plant = Plant(cfg)
    enc = plant.encoders[0]
    plant.drive_wheel_speeds([2 * math.pi, 0, 0, 0])  # one wheel turn per second
    plant.advance(1.0)
    assert plant.truth().wheel_angles[0] == pytest.approx(2 * math.pi, rel=1e-9)
    assert abs(enc.count(plant.truth().wheel_angles[0]) - cpw) <= 1
    assert plant.ports[0].encoder_count() == enc.count(plant.truth().wheel_angles[0]) % 2**16


def test_encoder_wraps_at_16_bits():
    enc = Encoder(77824, bits=16)
    angles = [k * 0.01 for k in range(0, 2000)]
    reads = [enc.read(a) for a in angles]
    assert all(0 <= r < 2**16 for r in reads)
    assert any(b < a for a, b in zip(reads, reads[1:]))  # wrapped forward at least once
    unwrapped = reads[0]
    for a, b in zip(reads, reads[1:]):
        unwrapped += (b - a + 2**15) % 2**16 - 2**15
    assert unwrapped == math.floor(77824 / (2 * math.pi) * angles[-1])
    assert Encoder(100, sign=-1.0).read(0.01) == 2**16 - 1  # just below zero: all ones


def test_current_limit_and_supply_limit():
    m = DCMotor(kt=0.0385, r_ohm=0.6, v_supply=24.0, i_limit=8.0, gear=19.0)
    m.i_cmd = 20.0
    assert m.drive(0.0) == pytest.approx(8.0 * 0.0385 * 19) and m.current == 8.0
    free = 24.0 / (0.0385 * 19)
    assert m.free_speed == pytest.approx(free)
    # near free speed the back-EMF leaves (V - Ke w_m) / R
    w = 0.9 * free
    assert m.drive(w) == pytest.approx((24.0 - 0.0385 * 19 * w) / 0.6 * 0.0385 * 19)
    assert m.drive(free) == pytest.approx(0.0, abs=1e-12)
    m.i_cmd = 0.0
    assert m.drive(1.2 * free) < 0.0  # above free speed the bridge brakes
    m.i_cmd = -20.0
    assert m.drive(-0.95 * free) == pytest.approx(-(24.0 - 0.0385 * 19 * 0.95 * free) / 0.6 * 0.0385 * 19)
    m.powered = False
    assert m.drive(5.0) == 0.0 and m.current == 0.0
    inv = DCMotor(kt=0.0385, r_ohm=0.6, v_supply=24.0, i_limit=8.0, gear=19.0, sign=-1.0)
    inv.i_cmd = 1.0
    assert inv.drive(0.0) == pytest.approx(-0.0385 * 19)
    # the wheel turning negatively is the motor turning positively: back-EMF cuts the current
    assert inv.drive(-0.99 * free) == pytest.approx(-0.01 * 24.0 / 0.6 * 0.0385 * 19)
    assert inv.current == pytest.approx(0.4)
    eff = DCMotor(kt=0.0385, r_ohm=0.6, v_supply=24.0, i_limit=8.0, gear=19.0, efficiency=0.8)
    eff.i_cmd = 2.0
    assert eff.drive(0.0) == pytest.approx(2.0 * 0.0385 * 19 * 0.8)


def test_top_speed_follows_from_the_motor(mecanum):
    """Full current forward: the wheels run up to where the supply can only just push the
    rolling resistance and bearing torque: w = (V - R T_loss / (Kt g)) / (Kt g); the chassis
    rolls at w r (no slip at constant speed)."""
    plant = Plant(mecanum)
    sign = [-1.0 if w.inverted else 1.0 for w in mecanum.wheels]
    for port, s in zip(plant.ports, sign):
        port.set_current(100.0 * s)
    plant.advance(1.5)
    m = mecanum.motor
    k = m.torque_constant_nm_per_a * m.gear_ratio
    t_loss = mecanum.chassis.mass_kg * G / 4 * mecanum.plant.rolling_resistance_m + mecanum.plant.bearing_friction_nm
    w_top = (m.supply_voltage_v - m.resistance_ohm * t_loss / k) / k
    t = plant.truth()
    assert t.wheel_speeds == pytest.approx([w_top, w_top, w_top, w_top], rel=1e-3)
    assert t.vx == pytest.approx(w_top * mecanum.wheels[0].radius_m, rel=1e-3)
    assert [abs(c) for c in t.currents] == pytest.approx([t_loss / k] * 4, rel=0.05)


def test_motor_power_off_means_no_current(mecanum):
    plant = Plant(mecanum)
    for port in plant.ports:
        port.set_current(3.0)
    plant.advance(0.05)
    plant.set_motor_power(2, False)
    plant.advance(0.06)
    t = plant.truth()
    assert t.currents[2] == 0.0 and t.wheel_torques[2] == 0.0
    assert plant.ports[2].measured_current() == 0.0
    assert t.currents[0] == pytest.approx(3.0)
    plant.set_motor_power(2, True)
    plant.advance(0.07)
    assert plant.ports[2].measured_current() == pytest.approx(3.0)


def test_non_finite_current_is_rejected(mecanum):
    with pytest.raises(ValueError):
        Plant(mecanum).ports[0].set_current(float("nan"))


def _spin(plant, seconds, speed=10.0):
    plant.drive_wheel_speeds([speed] * plant.n)
    plant.advance(plant.time + seconds)


def test_dead_encoder_freezes_and_resumes_from_the_frozen_count(mecanum):
    plant = Plant(mecanum)
    port = plant.ports[0]
    _spin(plant, 0.01)
    plant.set_encoder_fault(0, "dead")
    frozen = port.encoder_count()
    _spin(plant, 0.05)
    assert port.encoder_count() == frozen
    plant.set_encoder_fault(0, None)
    _spin(plant, 0.001)
    moved = (port.encoder_count() - frozen) % 2**16
    expect = 10.0 * 0.001 * mecanum.wheel_motor(0).counts_per_wheel_rev / (2 * math.pi)
    assert abs(moved - expect) <= 2  # counted on from the frozen value, no jump


def test_noisy_encoder_jitters_around_the_true_count(mecanum):
    plant = Plant(mecanum, seed=7)
    plant.set_encoder_fault(0, "noise", 3.0)
    enc = plant.encoders[0]
    angle = plant.truth().wheel_angles[0]
    true = enc.count(angle)
    devs = [((plant.ports[0].encoder_count() - true + 2**15) % 2**16) - 2**15 for _ in range(2000)]
    mean = sum(devs) / len(devs)
    sd = math.sqrt(sum((d - mean) ** 2 for d in devs) / len(devs))
    assert abs(mean) < 0.3 and 2.5 < sd < 3.5
    plant.set_encoder_fault(0, None)
    assert plant.ports[0].encoder_count() == true % 2**16


def test_missed_counts_lose_the_configured_fraction(mecanum):
    plant = Plant(mecanum, seed=1)
    plant.set_encoder_fault(0, "missed", 0.25)
    port = plant.ports[0]
    c0 = port.encoder_count()
    a0 = plant.truth().wheel_angles[0]
    total = 0
    last = c0
    for _ in range(100):  # read every millisecond, as a driver would
        _spin(plant, 0.001)
        c = port.encoder_count()
        total += (c - last) % 2**16
        last = c
    cpw = mecanum.wheel_motor(0).counts_per_wheel_rev
    true = (plant.truth().wheel_angles[0] - a0) * cpw / (2 * math.pi)
    assert total / true == pytest.approx(0.75, abs=0.02)


def test_config_noise_applies_without_a_fault(mecanum):
    plant = Plant(with_plant(mecanum, encoder_noise_counts=2.0), seed=3)
    reads = {plant.ports[0].encoder_count() for _ in range(50)}
    assert len(reads) > 3
    quiet = Plant(mecanum)
    assert len({quiet.ports[0].encoder_count() for _ in range(50)}) == 1


def test_unknown_fault_mode_is_rejected(mecanum):
    with pytest.raises(ValueError):
        Plant(mecanum).set_encoder_fault(0, "melted")


@pytest.mark.parametrize("robot", ["mecanum4", "kiwi3", "hex6"])
def test_samples_derived_in_bulk_are_exactly_what_sample_gives(robot):
    """The bench logs raw_sample() every tick and derives the values at the end: element for
    element sample()'s, through turns past ±pi (the heading wraps) and wheels slipping."""
    import numpy as np

    plant = Plant(with_plant(load_robot(CONFIG_DIR / f"{robot}.yaml"), initial_pose=(0.0, 0.0, 179.0)))
    raw, want = [], []
    for k in range(1500):
        for i, port in enumerate(plant.ports):   # hard, changing currents: the chassis turns both ways and slips
            port.set_current(30.0 * math.sin(0.008 * k) * (1 if i % 2 else -1) + 10.0 * math.sin(0.02 * k + i))
        plant.step()
        raw.append(plant.raw_sample())
        want.append(plant.sample())
    got = plant.derive_samples(np.array(raw, dtype=float))
    heading = np.array([w[2] for w in want])
    assert heading.max() > 3.0 and heading.min() < -3.0          # it did turn past ±pi
    assert np.abs(np.array([w[7] for w in want])).max() > 1e-3   # and the wheels slipped
    for j, column in enumerate(got):
        assert np.array_equal(column, np.array([w[j] for w in want], dtype=float)), j
