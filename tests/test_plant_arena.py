"""The arena and the floor: walls and obstacles stop the chassis, friction patches change the
grip under each wheel, load transfer shifts normal loads, the start pose comes from the config."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from holocart.firmware.config import load_robot
from holocart.sim.plant.arena import FrictionMap, point_in_polygon
from holocart.sim.plant.plant import GRAVITY, Plant, with_plant

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
FRONT_M = 0.26  # mecanum4 footprint reaches x = +0.26


@pytest.fixture
def mecanum():
    return load_robot(CONFIG_DIR / "mecanum4.yaml")


def drive_forward(plant, cfg, speed=1.0):
    plant.drive_wheel_speeds(cfg.kinematics().ik(speed, 0.0, 0.0))


def test_start_pose_comes_from_the_config(mecanum):
    plant = Plant(with_plant(mecanum, initial_pose=(1.5, -2.0, 30.0)))  # heading in degrees
    t = plant.truth()
    assert (t.x, t.y) == (1.5, -2.0) and t.heading == pytest.approx(math.radians(30.0))
    # body twist is in the body frame: driving "forward" moves along the heading
    drive_forward(plant, mecanum)
    plant.advance(0.5)
    t = plant.truth()
    assert t.vx == pytest.approx(1.0, rel=1e-3) and abs(t.vy) < 1e-3
    assert math.atan2(t.y + 2.0, t.x - 1.5) == pytest.approx(math.radians(30.0), abs=0.02)


def test_wall_stops_the_chassis_and_the_wheels_skid(mecanum):
    cfg = with_plant(mecanum, initial_pose=(5.0, 0.0, 0.0))  # walls at +-6 m
    plant = Plant(cfg)
    drive_forward(plant, cfg)
    plant.advance(2.0)
    t = plant.truth()
    assert t.x == pytest.approx(6.0 - FRONT_M, abs=0.002)
    assert abs(t.vx) < 0.01
    assert min(abs(s) for s in t.slip) > 0.5  # pushing against the wall: all wheels skid


def test_circle_and_polygon_obstacles_block_the_way(mecanum):
    arena = {"size_m": None, "obstacles": [
        {"circle": {"center_m": [2.0, 0.0], "radius_m": 0.3}},
        {"polygon_m": [[-1.5, -1.0], [-1.2, -1.0], [-1.2, 1.0], [-1.5, 1.0]]}]}
    cfg = with_plant(mecanum, arena=arena)
    plant = Plant(cfg)
    drive_forward(plant, cfg)
    plant.advance(3.0)
    assert plant.truth().x == pytest.approx(2.0 - 0.3 - FRONT_M, abs=0.01)
    plant = Plant(cfg)
    drive_forward(plant, cfg, -1.0)
    plant.advance(2.0)
    assert plant.truth().x == pytest.approx(-1.2 + FRONT_M, abs=0.005)


def test_open_floor_has_no_walls(mecanum):
    cfg = with_plant(mecanum, arena={"size_m": None}, initial_pose=(5.5, 0.0, 0.0))
    plant = Plant(cfg)
    assert plant.arena_shapes == []
    drive_forward(plant, cfg)
    plant.advance(1.5)
    assert plant.truth().x > 6.5


def test_low_friction_patch_makes_the_wheels_on_it_slip(mecanum):
    """Torques at half the traction of mu = 0.8 grip on the floor; the front wheels slip as
    soon as they are on a mu = 0.2 patch, the rear ones only when they get there too."""
    patch = {"polygon_m": [[0.6, -2.0], [3.0, -2.0], [3.0, 2.0], [0.6, 2.0]], "friction_mu": 0.2}
    cfg = with_plant(mecanum, arena={"size_m": None, "patches": [patch]})
    plant = Plant(cfg)
    # forward torque: f_i = T / (r cos 45) along each roller axis at half of mu N_i
    torque = 0.5 * 0.8 * mecanum.chassis.mass_kg * GRAVITY / 4 * 0.05 * math.cos(math.pi / 4)
    k = mecanum.motor.torque_constant_nm_per_a * mecanum.motor.gear_ratio
    for port, w in zip(plant.ports, mecanum.wheels):
        port.set_current((-1 if w.inverted else 1) * torque / k)
    seen = []
    while plant.time < 1.2:
        x = plant.truth().x  # mu is looked up where the wheels are at the start of the step
        on = [x + 0.2 >= 0.6] * 2 + [x - 0.2 >= 0.6] * 2
        plant.step()
        t = plant.truth()
        assert abs(t.heading) < 1e-9 and abs(t.y) < 1e-9
        assert list(t.mu) == [0.2 if o else 0.8 for o in on]
        seen.append((tuple(on), tuple(abs(s) > 1e-6 for s in t.slip)))
    before = [s for o, s in seen if not any(o)]
    front_only = [s for o, s in seen if o[0] and not o[2]]
    assert before and not any(any(s) for s in before)
    assert front_only and front_only[-1][:2] == (True, True)
    assert all(not s[2] and not s[3] for s in front_only)


def test_patch_lookup_uses_the_last_listed_patch():
    class P:
        def __init__(self, poly, mu):
            self.polygon_m, self.friction_mu = poly, mu

    fm = FrictionMap(0.8, [P([(0, 0), (2, 0), (2, 2), (0, 2)], 0.3), P([(1, 1), (3, 1), (3, 3)], 0.1)])
    assert fm.mu_at(0.5, 0.5) == 0.3
    assert fm.mu_at(2.5, 1.2) == 0.1
    assert fm.mu_at(1.8, 1.2) == 0.1
    assert fm.mu_at(-1.0, 0.0) == 0.8
    assert point_in_polygon(0.5, 0.1, [(0, 0), (1, 0), (0.5, 1)])
    assert not point_in_polygon(0.9, 0.9, [(0, 0), (1, 0), (0.5, 1)])


def test_override_beats_patches(mecanum):
    patch = {"polygon_m": [[-1, -1], [1, -1], [1, 1], [-1, 1]], "friction_mu": 0.1}
    plant = Plant(with_plant(mecanum, arena={"patches": [patch]}))
    assert plant.truth().mu == (0.1,) * 4
    plant.set_friction_override(0.5)
    plant.step()
    assert plant.truth().mu == (0.5,) * 4
    plant.set_friction_override(None)
    plant.step()
    assert plant.truth().mu == (0.1,) * 4


def test_load_transfer_shifts_load_to_the_rear_when_accelerating(mecanum):
    """Wheels at x = +-0.2 m: a forward ground force Fx at centre-of-mass height h moves
    h Fx / 0.8 m of load from each front wheel to each rear one; the total stays M g."""
    cfg = with_plant(mecanum, load_transfer=True)
    plant = Plant(cfg, com_height_m=0.15)
    torque = 0.8
    k = mecanum.motor.torque_constant_nm_per_a * mecanum.motor.gear_ratio
    for port, w in zip(plant.ports, mecanum.wheels):
        port.set_current((-1 if w.inverted else 1) * torque / k)
    plant.advance(0.1)
    t = plant.truth()
    fx = sum(f * math.cos(w.delta_rad) for f, w in zip(t.friction_forces, mecanum.wheels))
    assert fx > 10.0
    static = mecanum.chassis.mass_kg * GRAVITY / 4
    shift = 0.15 * fx / 0.8
    # one substep of lag: compare with the force of the previous substep (constant here)
    assert t.normal_loads == pytest.approx([static - shift, static - shift,
                                            static + shift, static + shift], rel=1e-3)
    assert sum(t.normal_loads) == pytest.approx(mecanum.chassis.mass_kg * GRAVITY)
    assert Plant(mecanum).truth().normal_loads == pytest.approx((static,) * 4, rel=1e-12)  # off by default
