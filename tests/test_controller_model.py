"""The controller's own model (controller.model): its feed-forward uses it, not the plant's true
parameters, so a controller whose model disagrees with the robot can be tested; the drivers'
velocity loops absorb the difference."""

from __future__ import annotations

from pathlib import Path

import pytest

from holocart.firmware.config import load_robot
from holocart.sim.bench.bench import Bench
from holocart.sim.bench.scenario import Scenario

ROOT = Path(__file__).resolve().parents[1]
MECANUM = ROOT / "configs" / "mecanum4.yaml"
RAMP = Scenario.model_validate({"name": "ramp", "phases": [
    {"name": "accelerate", "for_s": 1.0, "twist": [0.8, 0.0, 0.0]},
    {"name": "strafe", "for_s": 1.0, "twist": [0.0, 0.6, 0.8]}]})


def run(*sets: str):
    cfg = load_robot(MECANUM, list(sets))
    b = Bench(cfg, RAMP)
    r = b.run()
    return b, r


def test_by_default_the_controller_models_the_robot_itself():
    cfg = load_robot(MECANUM)
    b = Bench(cfg, RAMP)
    dyn = b.controller.dyn
    assert dyn.mass_kg == cfg.chassis.mass_kg and dyn.rolling_resistance_m == cfg.plant.rolling_resistance_m


def test_a_controller_with_a_wrong_model_commands_other_torques_and_the_robot_still_tracks():
    _, good = run()
    b, wrong = run("controller.model.mass_kg=20", "controller.model.yaw_inertia_kgm2=2.0",
                   "controller.model.rolling_resistance_m=0.002", "controller.model.wheel_inertia_kgm2=0.01")
    assert b.controller.dyn.mass_kg == 20.0 and b.plant.cfg.chassis.mass_kg != 20.0
    tq_good = good.telemetry["currents"]
    tq_wrong = wrong.telemetry["currents"]
    # the feed-forward differs (the drivers' currents during the ramps are not the same)...
    assert abs(tq_wrong - tq_good).max() > 0.1
    # ... and the robot still follows: the same true speed once settled, within 1 cm/s
    t = good.telemetry["t"]
    for a, c in ((0.6, 1.0), (1.6, 2.0)):
        m = (t > a) & (t < c)
        for k in ("true_vx", "true_vy", "true_wz"):
            assert wrong.telemetry[k][m].mean() == pytest.approx(good.telemetry[k][m].mean(), abs=0.01), k
