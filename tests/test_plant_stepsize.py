"""Claim 6, step-size independence: halving the plant step changes a 2 s trajectory by < 1 %.

The robot follows a twist profile (accelerations, turns, a reversal) under a 1 kHz wheel-speed
servo written here (P on the true wheel speeds -> currents through the ports), so both runs
see the same controller at the same rate, as in a lockstep run; only the plant step differs.
The profile's hard starts saturate the current limit and make the wheels slip briefly, so the
saturated friction path is part of the comparison.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from holocart.firmware.config import load_robot
from holocart.sim.plant.plant import Plant, with_plant

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
TICK_S = 0.001
GAIN_A_PER_RAD_S = 2.0


def profile(t: float) -> tuple[float, float, float]:
    if t < 0.6:
        return 0.8, 0.3, 1.5
    if t < 1.2:
        return 0.2, -0.6, -2.0
    if t < 1.6:
        return -0.5, 0.0, 0.5
    return 0.0, 0.0, 0.0


def trajectory(cfg, substeps: int = 1, duration: float = 2.0):
    kin = cfg.kinematics()
    plant = Plant(cfg, substeps=substeps)
    sign = [-1.0 if w.inverted else 1.0 for w in cfg.wheels]
    out = []
    slipped = 0.0
    while plant.time < duration - 1e-12:
        t = plant.truth()
        target = kin.ik(*profile(t.time))
        for port, s, w, ws in zip(plant.ports, sign, target, t.wheel_speeds):
            port.set_current(s * GAIN_A_PER_RAD_S * (w - ws))
        plant.advance(plant.time + TICK_S)
        t = plant.truth()
        slipped = max(slipped, max(abs(v) for v in t.slip))
        out.append((t.x, t.y, t.heading))
    return out, slipped


def _unwrapped_heading(traj):
    h = [traj[0][2]]
    for a, b in zip(traj, traj[1:]):
        h.append(h[-1] + math.remainder(b[2] - a[2], 2 * math.pi))
    return h


def compare(a, b):
    """(max position gap / path length, max heading gap / total turning)."""
    path = sum(math.hypot(q[0] - p[0], q[1] - p[1]) for p, q in zip(a, a[1:]))
    ha, hb = _unwrapped_heading(a), _unwrapped_heading(b)
    turn = sum(abs(q - p) for p, q in zip(ha, ha[1:]))
    dpos = max(math.hypot(p[0] - q[0], p[1] - q[1]) for p, q in zip(a, b))
    dhead = max(abs(p - q) for p, q in zip(ha, hb))
    return dpos / path, dhead / turn


@pytest.mark.parametrize("name", ["mecanum4", "kiwi3", "hex6"])
def test_halving_the_step_changes_a_2s_trajectory_by_less_than_1pct(name):
    cfg = load_robot(CONFIG_DIR / f"{name}.yaml")
    coarse, slipped = trajectory(cfg)
    fine, _ = trajectory(with_plant(cfg, step_s=cfg.plant.step_s / 2))
    assert len(coarse) == len(fine) == 2000
    assert slipped > 1e-3  # the run includes slipping phases
    dpos, dhead = compare(coarse, fine)
    assert dpos < 0.01 and dhead < 0.01, (dpos, dhead)


def test_substeps_are_the_same_as_a_smaller_step():
    """Plant(cfg, substeps=2) runs exactly the physics of step_s / 2, bit for bit."""
    cfg = load_robot(CONFIG_DIR / "xdrive4.yaml")
    a, _ = trajectory(cfg, substeps=2, duration=0.5)
    b, _ = trajectory(with_plant(cfg, step_s=cfg.plant.step_s / 2), duration=0.5)
    assert a == b


def test_same_seed_same_run():
    cfg = with_plant(load_robot(CONFIG_DIR / "mecanum4.yaml"), encoder_noise_counts=2.0)
    runs = []
    for seed in (3, 3, 4):
        plant = Plant(cfg, seed=seed)
        plant.set_encoder_fault(1, "missed", 0.3)
        counts = []
        for k in range(200):
            for i, port in enumerate(plant.ports):
                port.set_current(1.0 + 0.5 * math.sin(0.01 * k + i))
            plant.advance(plant.time + TICK_S)
            counts.append(tuple(p.encoder_count() for p in plant.ports))
        runs.append((plant.truth(), counts))
    assert runs[0] == runs[1]
    assert runs[0][0] == runs[2][0]   # the physics does not depend on the seed ...
    assert runs[0][1] != runs[2][1]   # ... the encoder noise and missed counts do
