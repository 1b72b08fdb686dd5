"""Claim 1, no-slip agreement: wheels turning at the inverse-kinematics speeds move the plant's
chassis at the commanded body twist.

The wheels are held at prescribed speeds by `Plant.drive_wheel_speeds` (an infinitely stiff speed
source: the motors are bypassed, nothing sets the chassis velocity). The chassis starts at rest
and is accelerated only by the clamped roller-friction impulses, so it reaches the twist through
the plant's own contact geometry, independent of firmware.kinematics; the comparison is in
steady state. Twist error is measured as |(dvx, dvy, dwz * R)| against |(vx, vy, wz * R)|, R the
largest wheel distance (a length that puts yaw rate in m/s).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from holocart.firmware.config import load_robot
from holocart.sim.plant.plant import Plant

CONFIGS = sorted(str(p) for p in (Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))
SETTLE_S = 0.4


def _radius(cfg) -> float:
    return max(math.hypot(*w.position_m) for w in cfg.wheels)


def _twist_error(cfg, truth, vx, vy, wz) -> float:
    r = _radius(cfg)
    err = math.sqrt((truth.vx - vx) ** 2 + (truth.vy - vy) ** 2 + ((truth.wz - wz) * r) ** 2)
    return err / math.sqrt(vx * vx + vy * vy + (wz * r) ** 2)


def _random_twists(cfg, count: int, seed: int):
    """Twists within the controller's limits (speed, yaw rate, every wheel's speed limit) and
    within traction: turning at wz needs a centripetal force M |v| |wz| that the wheels can only
    push along their roller axes; |v| |wz| <= 0.4 mu g is below the weakest direction of every
    shipped layout (mecanum30 carries 0.5 mu M g sideways). Beyond traction see
    test_twist_beyond_traction_slips."""
    kin = cfg.kinematics()
    c = cfg.controller
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        vx, vy = rng.uniform(-1.0, 1.0, 2) * c.max_linear_speed_m_s
        wz = rng.uniform(-1.0, 1.0) * c.max_angular_speed_rad_s
        lin = math.hypot(vx, vy)
        if lin > c.max_linear_speed_m_s:
            vx, vy = vx * c.max_linear_speed_m_s / lin, vy * c.max_linear_speed_m_s / lin
        vx, vy, wz, _ = kin.saturate(float(vx), float(vy), float(wz), c.max_wheel_speed_rad_s)
        if math.hypot(vx, vy) * abs(wz) > 0.4 * cfg.plant.friction_mu * 9.80665:
            continue
        if math.sqrt(vx * vx + vy * vy + (wz * _radius(cfg)) ** 2) > 0.05:
            out.append((vx, vy, wz))
    return out


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: Path(p).stem)
def test_ik_wheel_speeds_move_chassis_at_commanded_twist_within_1pct(path):
    cfg = load_robot(path)
    kin = cfg.kinematics()
    worst = 0.0
    for vx, vy, wz in _random_twists(cfg, 100, seed=5):
        plant = Plant(cfg, seed=0)
        plant.drive_wheel_speeds(kin.ik(vx, vy, wz))
        plant.advance(SETTLE_S)
        t = plant.truth()
        err = _twist_error(cfg, t, vx, vy, wz)
        worst = max(worst, err)
        assert err < 0.01, f"twist ({vx:.3f}, {vy:.3f}, {wz:.3f}) -> ({t.vx:.3f}, {t.vy:.3f}, {t.wz:.3f})"
        assert max(abs(s) for s in t.slip) < 1e-6, "wheels still slipping in steady state"
    assert worst > 0.0


def test_chassis_is_moved_by_friction_not_set_kinematically():
    """The prescribed speeds accelerate the chassis at most at mu*g: it lags, slips, then grips."""
    cfg = load_robot(CONFIGS[[Path(p).stem for p in CONFIGS].index("mecanum4")])
    kin = cfg.kinematics()
    plant = Plant(cfg)
    plant.drive_wheel_speeds(kin.ik(1.0, 0.0, 0.0))
    plant.advance(0.02)
    t = plant.truth()
    mu_g = cfg.plant.friction_mu * 9.80665
    assert 0.0 < t.vx <= mu_g * 0.02 * (1 + 1e-6)
    assert min(abs(s) for s in t.slip) > 0.1  # every wheel still slips
    plant.advance(0.3)
    assert abs(plant.truth().vx - 1.0) < 0.01


def test_pure_strafe_on_mecanum_hand_checked():
    """X-Mecanum, wheels at (+-a, +-b): model.md's FL = (vx - vy - (a+b) wz)/r etc. with
    vx = wz = 0 and vy = 0.5 gives FL = RR = -vy/r, FR = RL = +vy/r: the cart moves left."""
    cfg = load_robot(CONFIGS[[Path(p).stem for p in CONFIGS].index("mecanum4")])
    r = cfg.wheels[0].radius_m
    vy = 0.5
    speeds = {"front_left": -vy / r, "front_right": vy / r, "rear_left": vy / r, "rear_right": -vy / r}
    plant = Plant(cfg)
    plant.drive_wheel_speeds([speeds[w.name] for w in cfg.wheels])
    plant.advance(0.5)
    t = plant.truth()
    assert abs(t.vy - vy) < 0.005 * vy
    assert abs(t.vx) < 1e-3 * vy and abs(t.wz) < 1e-3
    assert abs(t.heading) < 1e-6 and t.y > 0.15 and abs(t.x) < 1e-4


def test_pure_spin_on_kiwi_hand_checked():
    """Kiwi: every wheel rolls tangentially at R = 0.15 m, so wz needs phi_dot = R wz / r on
    every wheel, and the centre stays put."""
    cfg = load_robot(CONFIGS[[Path(p).stem for p in CONFIGS].index("kiwi3")])
    wz = 2.0
    speeds = [math.hypot(*w.position_m) * wz / w.radius_m for w in cfg.wheels]
    plant = Plant(cfg)
    plant.drive_wheel_speeds(speeds)
    plant.advance(0.5)
    t = plant.truth()
    assert abs(t.wz - wz) < 0.005 * wz
    assert math.hypot(t.vx, t.vy) < 1e-3
    assert math.hypot(t.x, t.y) < 1e-3


def test_twist_beyond_traction_slips():
    """Kiwi at 1 m/s turning at 5 rad/s needs 30 N centripetal force; a tangential omni wheel
    can give only mu N_i = 15.7 N and the three must also cancel their moment (|f_i| = 2/3 |F|
    in the worst case), so prescribed IK speeds cannot be followed: the plant slips."""
    cfg = load_robot(CONFIGS[[Path(p).stem for p in CONFIGS].index("kiwi3")])
    kin = cfg.kinematics()
    plant = Plant(cfg)
    plant.drive_wheel_speeds(kin.ik(1.0, 0.0, 5.0))
    plant.advance(SETTLE_S)
    t = plant.truth()
    assert max(abs(s) for s in t.slip) > 1e-3
    mu_n = [cfg.plant.friction_mu * n for n in t.normal_loads]
    assert any(abs(f) >= 0.999 * m for f, m in zip(t.friction_forces, mu_n))
