"""Claim 5, energy: with no motor torque and no losses configured, the kinetic energy of chassis
and wheels never grows, step by step, whatever the initial (slipping) state.

Without rolling resistance and bearing friction the only forces are the roller-friction
impulses (and wall contacts); a clamped Coulomb impulse can only remove energy. A spring-damper
contact or an unclamped / overshooting impulse would show up here as energy growth.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from holocart.firmware.config import load_robot
from holocart.sim.plant.plant import Plant, with_plant

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))


def lossless(cfg, **changes):
    return with_plant(cfg, rolling_resistance_m=0.0, bearing_friction_nm=0.0, **changes)


def check_energy_never_grows(plant, steps):
    e = plant.kinetic_energy()
    e0 = e
    for _ in range(steps):
        plant.step()
        e1 = plant.kinetic_energy()
        assert e1 <= e + 1e-12 * e0 + 1e-15, f"energy grew at t={plant.time:.4f}: {e} -> {e1}"
        e = e1
    return e0, e


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_kinetic_energy_never_grows_without_motor_torque_or_losses(path):
    rng = np.random.default_rng(11)
    base = lossless(load_robot(path), arena={"size_m": None})
    for case in range(6):
        cfg = base if case % 2 == 0 else with_plant(base, friction_mu=float(rng.uniform(0.05, 0.5)))
        plant = Plant(cfg)
        unpowered = case % 3 == 0  # power stage off, or on with zero current command
        for i, port in enumerate(plant.ports):
            plant.set_motor_power(i, not unpowered)
            port.set_current(0.0)
        vx, vy = rng.uniform(-1.0, 1.0, 2)
        plant.set_body_twist(float(vx), float(vy), float(rng.uniform(-4, 4)), roll_wheels=False)
        plant.set_wheel_speeds(rng.uniform(-20.0, 20.0, plant.n).tolist())
        e0, e1 = check_energy_never_grows(plant, 400)
        assert e1 < e0  # the slipping start really dissipated something
        assert max(abs(c) for c in plant.truth().currents) == 0.0


def test_energy_never_grows_across_friction_patches_and_wall_hits():
    cfg = lossless(load_robot(CONFIGS[[p.stem for p in CONFIGS].index("mecanum4")]),
                   arena={"size_m": [2.0, 2.0],
                          "obstacles": [{"circle": {"center_m": [0.0, -0.7], "radius_m": 0.1}}],
                          "patches": [{"polygon_m": [[0.1, -1], [0.5, -1], [0.5, 1], [0.1, 1]],
                                       "friction_mu": 0.05}]})
    plant = Plant(cfg)
    for i in range(plant.n):
        plant.set_motor_power(i, False)
    plant.set_body_twist(2.0, -1.0, 3.0)
    plant.set_wheel_speeds([30.0, -10.0, 5.0, 25.0])
    e0, e1 = check_energy_never_grows(plant, 3000)
    assert e1 < 0.9 * e0
    assert abs(plant.truth().x) < 1.0 and abs(plant.truth().y) < 1.0  # stayed inside the walls


def test_check_would_catch_an_energy_source():
    """Sanity of the check itself: a motor current is an energy source and is caught."""
    plant = Plant(lossless(load_robot(CONFIGS[0])))
    for port in plant.ports:
        port.set_current(2.0)
    with pytest.raises(AssertionError, match="energy grew"):
        check_energy_never_grows(plant, 10)
