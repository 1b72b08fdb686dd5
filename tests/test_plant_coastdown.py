"""Claim 3, coast-down: with the motors unpowered the robot decelerates as rolling resistance
predicts (thesis eq. 3.14: a force f_t = M g eta / (N r) at each wheel's rim, i.e. a torque
T_roll = (M g / N) eta sign(phi_dot) on the wheel), within 5 %.

Prediction, outside the plant: the rigid no-slip model with the wheels' inertia (eq. 3.13),
(B + J' Jw J) xi_dot = -J' T_loss, T_loss,i = (M g / N) eta sign(phi_dot_i) (+ the bearing
friction torque where the config has one), valid while no wheel speed changes sign. Directions
are chosen so the robot either translates without yaw or spins on the spot (a body-frame
prediction then needs no Coriolis terms).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from holocart.firmware.config import load_robot
from holocart.sim.plant.plant import Plant, with_plant

G = 9.80665
CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


def predicted_accel(cfg, twist, bearing: bool = True):
    jac = np.array(cfg.kinematics().jacobian)
    n = len(cfg.wheels)
    jw = np.array([cfg.wheel_motor(i).inertia_at_wheel_kgm2 for i in range(n)])
    b = np.diag([cfg.chassis.mass_kg, cfg.chassis.mass_kg, cfg.yaw_inertia_kgm2])
    sign = np.sign(jac @ np.asarray(twist))
    t_loss = (cfg.chassis.mass_kg * G / n * cfg.plant.rolling_resistance_m
              + (cfg.plant.bearing_friction_nm if bearing else 0.0)) * sign
    return np.linalg.solve(b + jac.T @ np.diag(jw) @ jac, -jac.T @ t_loss)


def coast(cfg, twist, duration):
    plant = Plant(cfg)
    for i in range(plant.n):
        plant.set_motor_power(i, False)
    plant.set_body_twist(*twist)
    plant.advance(duration)
    t = plant.truth()
    return plant, np.array([t.vx, t.vy, t.wz])


CASES = [  # (config, twist): pure translations / spin with every wheel rolling
    ("mecanum4", (0.6, 0.0, 0.0)),
    ("mecanum4", (0.0, -0.6, 0.0)),
    ("mecanum30", (0.5, 0.0, 0.0)),
    ("xdrive4", (0.0, 0.5, 0.0)),
    ("hex6", (0.0, 0.5, 0.0)),
    ("kiwi3", (0.0, 0.0, 3.0)),
]


@pytest.mark.parametrize("name,twist", CASES, ids=[f"{c}-{i}" for i, (c, _) in enumerate(CASES)])
def test_coast_down_follows_rolling_resistance_within_5pct(name, twist):
    cfg = load_robot(CONFIG_DIR / f"{name}.yaml")
    pred = predicted_accel(cfg, twist)
    r = max(math.hypot(*w.position_m) for w in cfg.wheels)
    scale = np.array([1.0, 1.0, r])
    # translation without yaw or spin without translation: the body-frame prediction holds
    # without Coriolis terms
    lin, yaw = math.hypot(pred[0], pred[1]), abs(pred[2] * r)
    assert min(lin, yaw) < 1e-2 * max(lin, yaw)
    duration = 1.0
    plant, v = coast(cfg, twist, duration)
    meas = (v - np.asarray(twist)) / duration
    assert np.linalg.norm((meas - pred) * scale) < 0.05 * np.linalg.norm(pred * scale)
    assert max(abs(s) for s in plant.truth().slip) < 1e-9  # it rolls, it does not skid


def test_mecanum_coast_down_is_thesis_eq_3_14():
    """No bearing friction: the total resisting force is N f_t = M g eta / r, spread over the
    chassis mass plus the wheels' inertia seen at the rim (sum Jw / r^2)."""
    cfg = with_plant(load_robot(CONFIG_DIR / "mecanum4.yaml"), bearing_friction_nm=0.0)
    m = cfg.chassis.mass_kg
    r = cfg.wheels[0].radius_m
    jw = sum(cfg.wheel_motor(i).inertia_at_wheel_kgm2 for i in range(4))
    f_t = m * G * cfg.plant.rolling_resistance_m / (4 * r)
    decel = 4 * f_t / (m + jw / r**2)
    assert predicted_accel(cfg, (0.6, 0, 0), bearing=False)[0] == pytest.approx(-decel, rel=1e-12)
    _, v = coast(cfg, (0.6, 0.0, 0.0), 1.0)
    assert (0.6 - v[0]) / 1.0 == pytest.approx(decel, rel=0.05)


def test_coast_down_stops_and_does_not_reverse():
    cfg = load_robot(CONFIG_DIR / "mecanum4.yaml")
    pred = -predicted_accel(cfg, (0.2, 0, 0))[0]
    t_stop = 0.2 / pred
    plant, v = coast(cfg, (0.2, 0.0, 0.0), 0.9 * t_stop)
    assert v[0] == pytest.approx(0.2 - pred * 0.9 * t_stop, rel=0.05)
    plant.advance(t_stop + 0.5)
    t = plant.truth()
    assert abs(t.vx) < 1e-9 and abs(t.vy) < 1e-9 and abs(t.wz) < 1e-9
    assert all(abs(w) < 1e-9 for w in t.wheel_speeds)
    x_stop = plant.truth().x
    plant.advance(t_stop + 1.0)
    assert plant.truth().x == x_stop  # rolling resistance holds it


def test_without_losses_it_coasts_forever():
    cfg = with_plant(load_robot(CONFIG_DIR / "xdrive4.yaml"), rolling_resistance_m=0.0,
                     bearing_friction_nm=0.0)
    _, v = coast(cfg, (0.3, 0.2, 0.0), 0.5)
    assert v == pytest.approx([0.3, 0.2, 0.0], abs=1e-12)


def roller_generalized_force(cfg, twist, coef):
    """Roller rolling resistance c N_i against each roller's rolling speed
    u_i = v_p . n_i + r sin(delta) phi_dot_i (n_i = z x l_i), as a force on (vx, vy, wz)."""
    jac = np.array(cfg.kinematics().jacobian)
    xi = np.asarray(twist, dtype=float)
    n_load = cfg.chassis.mass_kg * G / len(cfg.wheels)
    q = np.zeros(3)
    for i, w in enumerate(cfg.wheels):
        a = w.beta_rad + w.delta_rad
        nx, ny = -math.sin(a), math.cos(a)
        x, y = w.position_m
        du = np.array([nx, ny, x * ny - y * nx]) + w.radius_m * math.sin(w.delta_rad) * jac[i]
        q -= coef * n_load * np.sign(du @ xi) * du
    return q


@pytest.mark.parametrize("name,twist", [("xdrive4", (0.5, 0.0, 0.0)), ("mecanum4", (0.0, 0.5, 0.0))])
def test_optional_roller_resistance_brakes_as_predicted(name, twist):
    """Switched on, the rollers' own rolling resistance adds c N_i at each roller (0 by default)."""
    cfg = load_robot(CONFIG_DIR / f"{name}.yaml")
    coef = 0.01
    jac = np.array(cfg.kinematics().jacobian)
    jw = np.array([cfg.wheel_motor(i).inertia_at_wheel_kgm2 for i in range(len(cfg.wheels))])
    b = np.diag([cfg.chassis.mass_kg, cfg.chassis.mass_kg, cfg.yaw_inertia_kgm2])
    m_eff = b + jac.T @ np.diag(jw) @ jac
    pred = predicted_accel(cfg, twist) + np.linalg.solve(m_eff, roller_generalized_force(cfg, twist, coef))
    plant = Plant(cfg, roller_resistance=coef)
    for i in range(plant.n):
        plant.set_motor_power(i, False)
    plant.set_body_twist(*twist)
    plant.advance(0.5)
    t = plant.truth()
    meas = (np.array([t.vx, t.vy, t.wz]) - np.asarray(twist)) / 0.5
    assert np.linalg.norm(meas - pred) < 0.05 * np.linalg.norm(pred)
    assert np.linalg.norm(pred) > 1.5 * np.linalg.norm(predicted_accel(cfg, twist))  # it matters
