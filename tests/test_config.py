"""The YAML robot description: shipped configs load, and every validation rule says exactly why."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from holocart.firmware.config import ConfigError, load_robot

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
SHIPPED = sorted(CONFIGS.glob("*.yaml"))
KIWI = (CONFIGS / "kiwi3.yaml").read_text()
KIWI_FOOTPRINT = "footprint_m: [[0.18, 0.0], [-0.09, 0.156], [-0.09, -0.156]]"

TRIANGLE = """\
name: t
chassis: {mass_kg: 1}
wheels:
  - {name: a, position_m: [0, 0], radius_m: 0.05, rolling_direction_deg: 0, node_id: 1}
  - {name: b, position_m: [1, 0], radius_m: 0.05, rolling_direction_deg: 90, node_id: 2}
  - {name: c, position_m: [0, 1], radius_m: 0.05, rolling_direction_deg: 45, node_id: 3}
"""


def write(tmp_path: Path, text: str, name: str = "robot.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def error_of(path: Path) -> str:
    with pytest.raises(ConfigError) as exc:
        load_robot(path)
    msg = str(exc.value)
    assert "\n" not in msg, "errors are one line"
    return msg


def test_every_shipped_config_loads_with_a_full_rank_jacobian():
    names = {p.stem for p in SHIPPED}
    assert {"kiwi3", "mecanum4", "xdrive4", "hex6", "mecanum30"} <= names
    for path in SHIPPED:
        cfg = load_robot(path)
        assert cfg.kinematics().rank == 3, path


def test_shipped_configs_cover_the_layouts_the_issue_asks_for():
    kiwi, mec, xd, hex6, m30 = (load_robot(CONFIGS / f"{n}.yaml")
                                for n in ("kiwi3", "mecanum4", "xdrive4", "hex6", "mecanum30"))
    assert len(kiwi.wheels) == 3 and all(w.roller_angle_deg == 0 for w in kiwi.wheels)
    angles = sorted(math.degrees(math.atan2(w.position_m[1], w.position_m[0])) % 360 for w in kiwi.wheels)
    assert [round(b - a) for a, b in zip(angles, angles[1:])] == [120, 120]
    assert sorted(abs(w.roller_angle_deg) for w in mec.wheels) == [45] * 4
    assert len(xd.wheels) == 4 and {w.rolling_direction_deg % 90 for w in xd.wheels} == {45}
    assert len(hex6.wheels) == 6
    assert sorted(abs(w.roller_angle_deg) for w in m30.wheels) == [30] * 4


def test_yaw_inertia_defaults_to_half_m_r_squared(tmp_path):
    cfg = load_robot(write(tmp_path, TRIANGLE))
    # R = the largest |p_i| = 1 m (thesis eq. 3.3)
    assert cfg.yaw_inertia_kgm2 == pytest.approx(0.5 * 1.0 * 1.0**2)
    given = load_robot(write(tmp_path, TRIANGLE.replace("{mass_kg: 1}", "{mass_kg: 1, yaw_inertia_kgm2: 0.3}")))
    assert given.yaw_inertia_kgm2 == 0.3


def test_per_wheel_motor_override_changes_only_that_wheel_and_field():
    cfg = load_robot(CONFIGS / "hex6.yaml")
    assert cfg.wheel_motor(5).gear_ratio == 20.0
    assert cfg.wheel_motor(0).gear_ratio == cfg.motor.gear_ratio != 20.0
    assert cfg.wheel_motor(5).current_limit_a == cfg.motor.current_limit_a == 10.0


def test_configs_are_frozen():
    cfg = load_robot(CONFIGS / "mecanum4.yaml")
    with pytest.raises(Exception):
        cfg.chassis.mass_kg = 3.0


@pytest.mark.parametrize("text, expected", [
    (KIWI.replace("mass_kg: 6.0", "mas_kg: 6.0"),
     "robot.yaml:6: chassis.mas_kg: unknown key 'mas_kg' (did you mean 'mass_kg'?)"),
    (KIWI + "controler:\n  loop_rate_hz: 5\n",
     f"robot.yaml:{KIWI.count(chr(10)) + 1}: controler: unknown key 'controler' (did you mean 'controller'?)"),  # the line after the file
    (KIWI.replace("radius_m: 0.03, node_id: 2", "radus_m: 0.03, node_id: 2"),
     "robot.yaml:13: wheels[1].radus_m: unknown key 'radus_m' (did you mean 'radius_m'?)"),
    (KIWI.replace("mass_kg: 6.0", "mass_kg: heavy"),
     "robot.yaml:6: chassis.mass_kg: must be a number, got 'heavy'"),
    (KIWI.replace("radius_m: 0.03, node_id: 3", "radius_m: -0.05, node_id: 3"),
     "robot.yaml:14: wheels[2].radius_m: must be >= 0.005, got -0.05"),
    (KIWI.replace("gear_ratio: 14.0", "gear_ratio: 14.0\n  encoder_at: shaft"),
     "robot.yaml:10: motor.encoder_at: must be one of 'motor' or 'wheel', got 'shaft'"),
    (KIWI.replace("rolling_direction_deg: 30,", "rolling_direction_deg: 30, roller_angle_deg: 90,"),
     "robot.yaml:14: wheels[2].roller_angle_deg: |roller angle| must be <= 85 deg (90 is a plain wheel, which cannot drive along its roller axis), got 90"),
    (KIWI.replace("rolling_direction_deg: 30,", "rolling_direction_deg: 30, roller_angle_deg: -95,"),
     "robot.yaml:14: wheels[2].roller_angle_deg: |roller angle| must be <= 85 deg (90 is a plain wheel, which cannot drive along its roller axis), got -95"),
    (KIWI.replace("name: right", "name: left"),
     "robot.yaml:14: wheels[2].name: duplicate wheel name 'left' (also wheels[0])"),
    (KIWI.replace("node_id: 3", "node_id: 1"),
     "robot.yaml:14: wheels[2].node_id: duplicate CAN node id 1 (also wheels[0])"),
    (KIWI.replace("node_id: 3", "node_id: 42"),
     "robot.yaml:14: wheels[2].node_id: node id 42 has no frames in bus/holocart.dbc (defined: 1..8)"),
    (re.sub(r"  - \{name: right.*\n", "", KIWI),
     "robot.yaml:10: wheels: a holonomic robot needs at least 3 wheels, got 2"),
    (KIWI.replace("position_m: [-0.15, 0.0]", "position_m: [-0.15]"),
     "robot.yaml:13: wheels[1].position_m[1]: too few items (item 1 is missing)"),
    (KIWI.replace("chassis:", "chassis: [oops"),
     "robot.yaml:6: invalid YAML: expected ',' or ']', but got ':'"),
    ("- a\n- b\n", "robot.yaml: the file must hold a mapping of sections, got list"),
    (TRIANGLE.replace("position_m: [0, 1]", "position_m: [2, 0]"),
     "robot.yaml:3: wheels: contact points are collinear: the robot cannot be steered in yaw"),
    (TRIANGLE.replace("rolling_direction_deg: 90", "rolling_direction_deg: 0")
             .replace("rolling_direction_deg: 45", "rolling_direction_deg: 180"),
     "robot.yaml:3: wheels: all roller axes are parallel: no wheel can push across them"),
    # Not parallel, not collinear (the thesis's criterion holds), yet every wheel rolls radially:
    # no wheel can produce yaw, so rank J = 2.
    ("name: r\nchassis: {mass_kg: 1}\nwheels:\n"
     "  - {name: a, position_m: [1, 0], radius_m: 0.05, rolling_direction_deg: 0, node_id: 1}\n"
     "  - {name: b, position_m: [0, 1], radius_m: 0.05, rolling_direction_deg: 90, node_id: 2}\n"
     "  - {name: c, position_m: [-1, 0], radius_m: 0.05, rolling_direction_deg: 180, node_id: 3}\n",
     "robot.yaml:3: wheels: Jacobian rank is 2 < 3: some body twist cannot be produced by any wheel speeds"),
])
def test_each_validation_rule_reports_file_line_field_and_reason(tmp_path, text, expected):
    path = write(tmp_path, text)
    assert error_of(path) == f"{tmp_path}/{expected}"


def test_mecanum_with_every_roller_the_same_way_is_rejected_as_parallel(tmp_path):
    text = (CONFIGS / "mecanum4.yaml").read_text().replace("roller_angle_deg: -45", "roller_angle_deg: 45")
    assert error_of(write(tmp_path, text)).endswith("wheels: all roller axes are parallel: no wheel can push across them")


def test_square_o_configuration_mecanum_fails_only_the_rank_test(tmp_path):
    # O-configuration (rollers mirrored from X) on a square footprint: every roller axis passes
    # through the centre, so no wheel can make yaw. Not parallel, not collinear, but rank J = 2.
    text = ((CONFIGS / "mecanum4.yaml").read_text()
            .replace("0.17]", "0.20]").replace("-0.17]", "-0.20]")
            .replace("roller_angle_deg: -45", "roller_angle_deg: X").replace("roller_angle_deg: 45", "roller_angle_deg: -45")
            .replace("roller_angle_deg: X", "roller_angle_deg: 45"))
    assert "Jacobian rank is 2 < 3" in error_of(write(tmp_path, text))


def test_a_missing_file_is_a_one_line_error(tmp_path):
    msg = error_of(tmp_path / "nope.yaml")
    assert msg.startswith(f"{tmp_path}/nope.yaml: cannot read")


def test_a_key_written_twice_is_refused_naming_both_lines(tmp_path):
    # PyYAML keeps the last silently: the gear ratio the engineer read first would not be the one used
    text = KIWI.replace("gear_ratio: 14.0", "gear_ratio: 14.0\n  gear_ratio: 15.0")
    assert error_of(write(tmp_path, text)) == (f"{tmp_path}/robot.yaml:10: duplicate key 'gear_ratio' (also line 9): "
                                               "each key may appear once")
    wheel = KIWI.replace("radius_m: 0.03, node_id: 1}", "radius_m: 0.03, node_id: 1, node_id: 4}")
    assert error_of(write(tmp_path, wheel)).startswith(f"{tmp_path}/robot.yaml:12: duplicate key 'node_id' "
                                                        "(also line 12)")


@pytest.mark.parametrize("old, new, expected", [
    ("mass_kg: 6.0", "mass_kg: true", "robot.yaml:6: chassis.mass_kg: must be a number, got true"),
    ("mass_kg: 6.0", "mass_kg: '6.0'", "robot.yaml:6: chassis.mass_kg: must be a number, got '6.0'"),
    ("node_id: 1}", "node_id: true}", "robot.yaml:12: wheels[0].node_id: must be an integer, got true"),
    ("node_id: 1}", "node_id: \"1\"}", "robot.yaml:12: wheels[0].node_id: must be an integer, got '1'"),
    ("node_id: 1}", "node_id: 1.5}", "robot.yaml:12: wheels[0].node_id: must be an integer, got 1.5"),
    ("node_id: 1}", "node_id: 1, inverted: 1}", "robot.yaml:12: wheels[0].inverted: must be true or false, got 1"),
    ("node_id: 1}", "node_id: 1, inverted: \"yes\"}",
     "robot.yaml:12: wheels[0].inverted: must be true or false, got 'yes'"),
    ("position_m: [0.075, 0.129904]", "position_m: [0.075, false]",
     "robot.yaml:12: wheels[0].position_m[1]: must be a number, got false"),
    ("step_s: 0.001", "step_s: 0.001\n  load_transfer: 0",
     "robot.yaml:23: plant.load_transfer: must be true or false, got 0"),
])
def test_a_value_of_the_wrong_type_is_refused_not_converted(tmp_path, old, new, expected):
    assert old in KIWI
    assert error_of(write(tmp_path, KIWI.replace(old, new, 1))) == f"{tmp_path}/{expected}"


def test_what_yaml_writes_for_numbers_lists_and_booleans_still_loads(tmp_path):
    # an int for a float, a list for a tuple, 1e-4 (a string to YAML 1.1), yes/no (booleans to YAML 1.1)
    text = (KIWI.replace("mass_kg: 6.0", "mass_kg: 6").replace("step_s: 0.001", "step_s: 5e-4")
            .replace("node_id: 1}", "node_id: 1, inverted: yes}"))
    cfg = load_robot(write(tmp_path, text), ["controller.loop_rate_hz=500", "plant.initial_pose=[1, 2, 90]",
                                             "controller.command_timeout_s=1e-1", "controller.feedforward=false"])
    assert cfg.chassis.mass_kg == 6.0 and isinstance(cfg.chassis.mass_kg, float)
    assert cfg.plant.step_s == 5e-4 and cfg.wheels[0].inverted is True and cfg.wheels[0].position_m == (0.075, 0.129904)
    assert cfg.controller.loop_rate_hz == 500.0 and cfg.plant.initial_pose == (1.0, 2.0, 90.0)
    assert cfg.controller.command_timeout_s == 0.1 and cfg.controller.feedforward is False


@pytest.mark.parametrize("footprint", [
    "[[0.3, 0.3], [-0.3, 0.3], [0.0, 0.0], [-0.3, -0.3], [0.3, -0.3]]",     # concave (a notch)
    "[[0.3, 0.3], [-0.3, -0.3], [-0.3, 0.3], [0.3, -0.3]]",                   # self-intersecting (a bow tie)
    "[[0.0, 0.0], [0.1, 0.0], [0.2, 0.0]]",                                   # flat
    "[[0.3, 0.0], [-0.24, 0.18], [0.09, -0.29], [0.09, 0.29], [-0.24, -0.18]]",  # a star: twice around
])
def test_a_footprint_that_is_not_one_convex_polygon_is_refused(tmp_path, footprint):
    # pymunk collides the hull of any polygon: another shape than the one written, silently
    text = KIWI.replace(KIWI_FOOTPRINT, f"footprint_m: {footprint}")
    assert KIWI_FOOTPRINT not in text
    assert error_of(write(tmp_path, text)).startswith(f"{tmp_path}/robot.yaml:")
    assert "chassis.footprint_m: must be a convex polygon" in error_of(write(tmp_path, text))


@pytest.mark.parametrize("footprint", ["[[0.2, 0.2], [-0.2, 0.2], [-0.2, -0.2], [0.2, -0.2]]",
                                       "[[0.2, 0.2], [0.2, -0.2], [-0.2, -0.2], [-0.2, 0.2]]",
                                       "[[0.2, 0.0], [0.1, 0.17], [-0.1, 0.17], [-0.2, 0.0], [-0.1, -0.17]]"])
def test_a_convex_footprint_in_either_direction_loads(tmp_path, footprint):
    text = KIWI.replace(KIWI_FOOTPRINT, f"footprint_m: {footprint}")
    assert len(load_robot(write(tmp_path, text)).chassis.footprint_m) >= 4


def test_the_robot_starts_inside_the_arena_walls(tmp_path):
    cfg = load_robot(CONFIGS / "mecanum4.yaml")
    w, h = cfg.plant.arena.size_m
    msg = error_of_set(CONFIGS / "mecanum4.yaml", f"plant.initial_pose=[{w / 2 + 1}, 0, 0]")
    assert msg.endswith(f"plant.initial_pose: ({w / 2 + 1:g}, 0) m is outside the arena's walls "
                        f"(plant.arena.size_m {w:g} x {h:g} m around the origin)")
    assert "outside" in error_of_set(CONFIGS / "mecanum4.yaml", f"plant.initial_pose=[0, {-h / 2}, 0]")
    assert load_robot(CONFIGS / "mecanum4.yaml", [f"plant.initial_pose=[{w / 2 - 0.5}, 0, 90]"])
    assert load_robot(CONFIGS / "mecanum4.yaml", ["plant.arena.size_m=null", "plant.initial_pose=[100, 0, 0]"])


def error_of_set(path: Path, override: str) -> str:
    with pytest.raises(ConfigError) as exc:
        load_robot(path, [override])
    assert "\n" not in str(exc.value)
    return str(exc.value)
