"""Claim 2, traction limit: a wheel torque the floor cannot carry makes the wheel slip, and the
chassis never accelerates faster than mu*g; below the limit nothing slips.

The limit is computed outside the plant, from the rigid no-slip model (Lagrange with the wheels'
inertia): B xi_dot + J' Jw J xi_dot = J' T at rest, phi_ddot = J xi_dot, and the ground force
along wheel i's roller axis f_i = (T_i - Jw_i phi_ddot_i) / (r_i cos delta_i), which the floor
can carry while |f_i| <= mu N_i, N_i = M g / N (every shipped layout is symmetric).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from holocart.firmware.config import load_robot
from holocart.sim.plant.plant import Plant

G = 9.80665
CONFIGS = sorted(str(p) for p in (Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))


def rigid_model(cfg):
    """(J, Jw, B) of the rigid no-slip model."""
    jac = np.array(cfg.kinematics().jacobian)
    jw = np.array([cfg.wheel_motor(i).inertia_at_wheel_kgm2 for i in range(len(cfg.wheels))])
    b = np.diag([cfg.chassis.mass_kg, cfg.chassis.mass_kg, cfg.yaw_inertia_kgm2])
    return jac, jw, b


def no_slip_response(cfg, torques):
    """Body acceleration from rest and the ground force each wheel needs, if nothing slips."""
    jac, jw, b = rigid_model(cfg)
    t = np.asarray(torques, dtype=float)
    acc = np.linalg.solve(b + jac.T @ np.diag(jw) @ jac, jac.T @ t)
    lever = np.array([w.radius_m * math.cos(w.delta_rad) for w in cfg.wheels])
    return acc, (t - jw * (jac @ acc)) / lever


def currents_for(cfg, torques):
    """Motor-frame currents that make these wheel torques."""
    out = []
    for i, (w, t) in enumerate(zip(cfg.wheels, torques)):
        m = cfg.wheel_motor(i)
        amps = t / (m.torque_constant_nm_per_a * m.gear_ratio * m.gear_efficiency)
        out.append(-amps if w.inverted else amps)
    return out


def torques_at_traction_ratio(cfg, ratio, direction=(math.cos(0.5), math.sin(0.5), 0.0)):
    """Torques T = k J d scaled so the most loaded wheel needs `ratio` x mu N_i."""
    jac, _, _ = rigid_model(cfg)
    base = jac @ np.asarray(direction)
    _, f = no_slip_response(cfg, base)
    limit = cfg.plant.friction_mu * cfg.chassis.mass_kg * G / len(cfg.wheels)
    return base * (ratio * limit / np.max(np.abs(f)))


def run(cfg, torques, duration=0.03, t0=0.005):
    """Drive with constant torques; returns (world acceleration over [t0, duration], truths)."""
    plant = Plant(cfg)
    for port, amps in zip(plant.ports, currents_for(cfg, torques)):
        port.set_current(amps)
    truths = []
    v0 = None
    while plant.time < duration - 1e-12:
        plant.step()
        t = plant.truth()
        truths.append(t)
        if v0 is None and t.time >= t0 - 1e-12:
            v0 = (t.time, plant.body.velocity, t.wz)
    v1 = (plant.time, plant.body.velocity, plant.truth().wz)
    dt = v1[0] - v0[0]
    acc = ((v1[1][0] - v0[1][0]) / dt, (v1[1][1] - v0[1][1]) / dt, (v1[2] - v0[2]) / dt)
    return acc, truths, plant


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: Path(p).stem)
def test_torque_within_traction_does_not_slip(path):
    cfg = load_robot(path)
    torques = torques_at_traction_ratio(cfg, 0.8)
    acc, truths, plant = run(cfg, torques)
    assert plant.static_loads == pytest.approx([cfg.chassis.mass_kg * G / len(cfg.wheels)] * plant.n)
    assert max(abs(s) for t in truths for s in t.slip) < 1e-9
    # and it accelerates as the rigid model says (rolling resistance and bearing friction make
    # up the small difference)
    pred, _ = no_slip_response(cfg, torques)
    r = max(math.hypot(*w.position_m) for w in cfg.wheels)
    err = math.hypot(acc[0] - pred[0], acc[1] - pred[1], (acc[2] - pred[2]) * r)
    assert err < 0.03 * math.hypot(pred[0], pred[1], pred[2] * r)


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: Path(p).stem)
def test_torque_beyond_traction_slips_and_acceleration_stays_below_mu_g(path):
    cfg = load_robot(path)
    torques = torques_at_traction_ratio(cfg, 1.5)
    _, need = no_slip_response(cfg, torques)
    limit = cfg.plant.friction_mu * cfg.chassis.mass_kg * G / len(cfg.wheels)
    acc, truths, plant = run(cfg, torques)
    last = truths[-1]
    worst = int(np.argmax(np.abs(need)))
    assert abs(last.slip[worst]) > 1e-3, "the overloaded wheel must spin"
    for i, f in enumerate(need):
        if abs(f) > 1.05 * limit:  # clearly overloaded: slips, and friction is at mu N
            assert abs(last.slip[i]) > 1e-4
            assert abs(last.friction_forces[i]) == pytest.approx(limit, rel=1e-9)
    mu_g = cfg.plant.friction_mu * G
    assert math.hypot(acc[0], acc[1]) <= mu_g * (1 + 1e-9)
    for t in truths:  # the motors really delivered the commanded torques (no supply limit)
        assert t.wheel_torques == pytest.approx(list(torques), rel=1e-9, abs=1e-12)


def test_far_beyond_traction_acceleration_is_capped_by_friction():
    """Mecanum4 pushed forward 4x past traction: every wheel slips, each pushes mu N_i along its
    45 deg roller axis, so the chassis accelerates at exactly mu g cos 45 < mu g."""
    cfg = load_robot(CONFIGS[[Path(p).stem for p in CONFIGS].index("mecanum4")])
    torques = torques_at_traction_ratio(cfg, 4.0, direction=(1.0, 0.0, 0.0))
    acc, truths, _ = run(cfg, torques, duration=0.02)
    assert all(abs(s) > 1e-3 for s in truths[-1].slip)
    mu_g = cfg.plant.friction_mu * G
    assert acc[0] == pytest.approx(mu_g * math.cos(math.pi / 4), rel=1e-6)
    assert abs(acc[1]) < 1e-9 and abs(acc[2]) < 1e-9


def test_lower_friction_override_lowers_the_limit():
    """The same torque that grips at mu = 0.8 slips at mu = 0.3 (whole-floor override)."""
    cfg = load_robot(CONFIGS[[Path(p).stem for p in CONFIGS].index("xdrive4")])
    torques = torques_at_traction_ratio(cfg, 0.6)
    plant = Plant(cfg)
    for port, amps in zip(plant.ports, currents_for(cfg, torques)):
        port.set_current(amps)
    plant.advance(0.01)
    assert max(abs(s) for s in plant.truth().slip) < 1e-9
    plant.set_friction_override(0.3)
    plant.advance(0.03)
    t = plant.truth()
    assert max(abs(s) for s in t.slip) > 1e-3
    assert t.mu == (0.3,) * 4
    plant.set_friction_override(None)
    assert plant.truth().mu == (0.8,) * 4
