"""Claim 4, dynamics: the controller model's feed-forward torques (firmware.dynamics) for a
planned body acceleration produce that acceleration in the plant, within 5 %.

A 1 kHz test loop (no firmware, no feedback on the twist) reads the plant's true body twist and
wheel speeds, asks firmware.dynamics for T = (J')+ B a + T_roll + Jw phi_ddot with a the inertial
acceleration of the planned body-twist derivative, and commands the currents that make T. The
plant knows nothing of that model: its motion comes from the roller friction impulses. Its
bearing friction is not in the model; it is ~1 % of these torques.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from holocart.firmware.config import load_robot
from holocart.firmware.model.dynamics import Dynamics, inertial_accel
from holocart.sim.plant.plant import Plant

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
TICK_S = 0.001
DURATION_S = 0.3


def model_of(cfg) -> Dynamics:
    return Dynamics(cfg.kinematics(), cfg.chassis.mass_kg, cfg.yaw_inertia_kgm2,
                    cfg.plant.rolling_resistance_m,
                    [cfg.wheel_motor(i).inertia_at_wheel_kgm2 for i in range(len(cfg.wheels))])


def amps_per_nm(cfg):
    out = []
    for i, w in enumerate(cfg.wheels):
        m = cfg.wheel_motor(i)
        k = 1.0 / (m.torque_constant_nm_per_a * m.gear_ratio * m.gear_efficiency)
        out.append(-k if w.inverted else k)
    return out


def run_feedforward(cfg, start, plan, duration=DURATION_S):
    """Open-loop feed-forward for a constant body-twist derivative `plan` from twist `start`."""
    dyn = model_of(cfg)
    k = amps_per_nm(cfg)
    plant = Plant(cfg)
    plant.set_body_twist(*start)
    t0 = plant.truth()
    max_slip = 0.0
    torques = [0.0] * plant.n
    while plant.time < duration - 1e-12:
        t = plant.truth()
        ax, ay, al = inertial_accel(t.vx, t.vy, t.wz, *plan)
        dyn.feedforward(ax, ay, al, t.wheel_speeds, out=torques, kin_accel=plan)
        for port, tq, kk in zip(plant.ports, torques, k):
            port.set_current(tq * kk)
        plant.advance(plant.time + TICK_S)
        t = plant.truth()
        max_slip = max(max_slip, max(abs(s) for s in t.slip))
        assert t.wheel_torques == pytest.approx(torques, rel=1e-9, abs=1e-12), "motor saturated"
    t1 = plant.truth()
    meas = ((t1.vx - t0.vx) / duration, (t1.vy - t0.vy) / duration, (t1.wz - t0.wz) / duration)
    return meas, max_slip


def _cases(name, count, seed):
    load_robot(CONFIG_DIR / f"{name}.yaml")      # (the robot file must load)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        start = (float(rng.uniform(-0.4, 0.4)), float(rng.uniform(-0.4, 0.4)), float(rng.uniform(-1, 1)))
        ang = rng.uniform(0, 2 * math.pi)
        plan = (1.5 * math.cos(ang), 1.5 * math.sin(ang), float(rng.uniform(-3.0, 3.0)))
        out.append((name, start, plan))
    return out


CASES = (_cases("kiwi3", 3, 1) + _cases("mecanum4", 3, 2) + _cases("hex6", 3, 3)
         + _cases("xdrive4", 2, 4) + _cases("mecanum30", 2, 5))


@pytest.mark.parametrize("name,start,plan", CASES,
                         ids=[f"{c[0]}-{i}" for i, c in enumerate(CASES)])
def test_feedforward_torques_produce_planned_acceleration_within_5pct(name, start, plan):
    cfg = load_robot(CONFIG_DIR / f"{name}.yaml")
    meas, max_slip = run_feedforward(cfg, start, plan)
    r = max(math.hypot(*w.position_m) for w in cfg.wheels)
    err = math.hypot(meas[0] - plan[0], meas[1] - plan[1], (meas[2] - plan[2]) * r)
    size = math.hypot(plan[0], plan[1], plan[2] * r)
    assert err < 0.05 * size, f"planned {plan}, got {meas}"
    assert max_slip < 1e-6  # achieved by grip, not by skidding


def test_feedforward_without_the_wheel_inertia_term_falls_short():
    """The check has teeth: leaving out Jw phi_ddot (8.5 kg of the mecanum4's 20.5 kg effective
    mass along x) misses the planned acceleration by far more than 5 %."""
    cfg = load_robot(CONFIG_DIR / "mecanum4.yaml")
    cfg_light = cfg.model_copy(update={"motor": cfg.motor.model_copy(
        update={"rotor_inertia_kgm2": 0.0, "wheel_inertia_kgm2": 0.0})})
    dyn = model_of(cfg_light)  # the model forgets the wheels' inertia, the plant does not
    k = amps_per_nm(cfg)
    plant = Plant(cfg)
    plant.set_body_twist(0.3, 0.0, 0.0)
    torques = [0.0] * 4
    while plant.time < 0.2 - 1e-12:
        t = plant.truth()
        dyn.feedforward(1.5, 0.0, 0.0, t.wheel_speeds, out=torques)
        for port, tq, kk in zip(plant.ports, torques, k):
            port.set_current(tq * kk)
        plant.advance(plant.time + TICK_S)
    got = (plant.truth().vx - 0.3) / 0.2
    assert got < 0.7 * 1.5
