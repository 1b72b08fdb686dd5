"""Hostile and wrong robot configs and scenarios: each is refused with one line, before any work.

Every numeric field of every shipped config and scenario gets NaN and infinities (and, for the
reference config, numbers far out of any physical range), through `holocart check` and
`holocart run --duration 0.2`, in-process (holocart.sim.cli.main.main, hundreds of cases) and a handful as the
installed console script. Then encodings, nesting, alias bombs and `--set` oddities. "Refused"
means: exit 2, nothing on stdout, exactly one line on stderr naming the file, the line and the
field, and no output folder created.
"""

from __future__ import annotations

import codecs
import functools
import resource
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

import holocart.firmware.config as config
from holocart.firmware.config import ConfigError, format_loc, load_robot
from holocart.sim.bench.scenario import load_scenario
from holocart.sim.cli.main import main

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))
SCENARIOS = sorted((ROOT / "configs" / "scenarios").glob("*.yaml"))
MECANUM = ROOT / "configs" / "mecanum4.yaml"
KIWI = ROOT / "configs" / "kiwi3.yaml"


# --- helpers -------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def scalars_tagged(text: str, tags: tuple[str, ...]) -> tuple[tuple[tuple, yaml.ScalarNode], ...]:
    """(path, node) of every scalar of a YAML document resolved to one of `tags`. Cached by text:
    the hundreds of cases of one shipped file compose it once (read only)."""
    out = []

    def walk(node, path):
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                walk(v, path + (k.value,))
        elif isinstance(node, yaml.SequenceNode):
            for i, v in enumerate(node.value):
                walk(v, path + (i,))
        elif node.tag in tags:
            out.append((path, node))

    walk(yaml.compose(text, Loader=yaml.SafeLoader), ())
    return tuple(out)


def numeric_scalars(text: str) -> tuple[tuple[tuple, yaml.ScalarNode], ...]:
    """(path, node) of every int or float scalar of a YAML document."""
    return scalars_tagged(text, ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float"))


def splice(text: str, node: yaml.ScalarNode, value: str) -> str:
    return text[:node.start_mark.index] + value + text[node.end_mark.index:]


def cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_refused(code: int, out: str, err: str, prefix: str) -> str:
    """Exit 2, no stdout, one stderr line starting with `holocart: <prefix>`; returns the line."""
    lines = err.splitlines()
    assert code == 2, err
    assert out == ""
    assert len(lines) == 1, err
    assert lines[0].startswith(f"holocart: {prefix}"), (lines[0], prefix)
    return lines[0]


def holocart_command() -> list[str]:
    """The console script of the Python running the tests (not another holocart on PATH)."""
    exe = Path(sys.executable).with_name("holocart")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "holocart.sim.cli.main"]


def _limit_memory() -> None:  # a regression must fail the test, not exhaust the machine
    resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))


def holocart(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(holocart_command() + [str(a) for a in args], capture_output=True, text=True,
                          cwd=ROOT, timeout=120, preexec_fn=_limit_memory, **kw)


# --- every numeric field -------------------------------------------------------------------------

MUTATIONS = [".nan", ".inf", "-.inf"]
FAR = ["1.0e+300", "-1.0e+300"]


def _cases(paths, values):
    for path in paths:
        text = path.read_text()
        for loc, node in numeric_scalars(text):
            for value in values:
                yield pytest.param(path, loc, node.start_mark.line + 1, value,
                                   id=f"{path.stem}:{format_loc(loc)}={value}")


@pytest.mark.parametrize("path, loc, line, value", list(_cases(CONFIGS, MUTATIONS)))
def test_nan_and_infinity_in_any_config_field_are_refused_by_check(tmp_path, capsys, path, loc, line, value):
    bad = tmp_path / path.name
    node = dict(numeric_scalars(path.read_text()))[loc]
    bad.write_text(splice(path.read_text(), node, value))
    msg = assert_refused(*cli(capsys, "check", bad), f"{bad}:{line}: {format_loc(loc)}: ")
    assert "finite number" in msg


@pytest.mark.parametrize("path, loc, line, value", list(_cases([MECANUM], MUTATIONS + FAR)))
def test_any_reference_config_field_out_of_range_is_refused_by_check_and_run(tmp_path, capsys, path, loc,
                                                                             line, value):
    bad = tmp_path / path.name
    node = dict(numeric_scalars(path.read_text()))[loc]
    bad.write_text(splice(path.read_text(), node, value))
    prefix = f"{bad}:{line}: {format_loc(loc)}: "
    assert_refused(*cli(capsys, "check", bad), prefix)
    out = tmp_path / "out"
    assert_refused(*cli(capsys, "run", bad, "--duration", "0.2", "--out", out), prefix)
    assert not out.exists()


def _model_leaves(value, path=()):
    """Every numeric leaf of the validated config, defaults included (model_dump)."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _model_leaves(v, path + (k,))
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            yield from _model_leaves(v, path + (i,))
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        yield path


@pytest.mark.parametrize("loc", list(_model_leaves(load_robot(MECANUM).model_dump())), ids=format_loc)
def test_nan_through_set_in_any_field_defaults_included_names_the_set(capsys, loc):
    item = ".".join(map(str, loc)) + "=.nan"
    msg = assert_refused(*cli(capsys, "check", MECANUM, "--set", item), f"{MECANUM}: --set {item}: ")
    assert "finite number" in msg or "must be" in msg


@pytest.mark.parametrize("path, loc, line, value", list(_cases(SCENARIOS, MUTATIONS + FAR)))
def test_nan_infinity_and_huge_numbers_in_any_scenario_field_are_refused(tmp_path, capsys, path, loc, line,
                                                                          value):
    bad = tmp_path / path.name
    node = dict(numeric_scalars(path.read_text()))[loc]
    bad.write_text(splice(path.read_text(), node, value))
    out = tmp_path / "out"
    assert_refused(*cli(capsys, "run", MECANUM, "--scenario", bad, "--duration", "0.2", "--out", out),
                   f"{bad}:{line}: {format_loc(loc)}: ")
    assert not out.exists()


# --- every field's type ------------------------------------------------------------------------

def bool_scalars(text: str) -> tuple[tuple[tuple, yaml.ScalarNode], ...]:
    """(path, node) of every boolean scalar of a YAML document."""
    return scalars_tagged(text, ("tag:yaml.org,2002:bool",))


def _type_cases(paths, quoted: bool):
    """Every number of each file as `true` (and as its own text quoted), every boolean as 1 (and "true")."""
    for path in paths:
        text = path.read_text()
        for scalars, values in ((numeric_scalars, lambda n: ["true"] + [f"'{n.value}'"] * quoted),
                                (bool_scalars, lambda n: ["1"] + ['"true"'] * quoted)):
            for loc, node in scalars(text):
                for value in values(node):
                    yield pytest.param(path, loc, node.start_mark.line + 1, value,
                                       id=f"{path.stem}:{format_loc(loc)}={value}")


@pytest.mark.parametrize("path, loc, line, value",
                         list(_type_cases(CONFIGS, False)) + list(_type_cases([MECANUM], True)))
def test_a_value_of_another_type_in_any_config_field_is_refused_not_converted(tmp_path, capsys, path, loc, line,
                                                                              value):
    # pydantic's lax mode read `true` as 1 kg and "1" as node 1, and 1 or "yes" as true
    bad = tmp_path / path.name
    node = dict(numeric_scalars(path.read_text()) + bool_scalars(path.read_text()))[loc]
    bad.write_text(splice(path.read_text(), node, value))
    msg = assert_refused(*cli(capsys, "check", bad), f"{bad}:{line}: {format_loc(loc)}: must be ")
    assert msg.endswith(f", got {yaml.safe_load(value)!r}" if value.startswith(("'", '"')) else f", got {value}"), msg


@pytest.mark.parametrize("path, loc, line, value", list(_type_cases(SCENARIOS, False)))
def test_a_value_of_another_type_in_any_scenario_field_is_refused(tmp_path, path, loc, line, value):
    bad = tmp_path / path.name
    node = dict(numeric_scalars(path.read_text()) + bool_scalars(path.read_text()))[loc]
    bad.write_text(splice(path.read_text(), node, value))
    with pytest.raises(ConfigError) as exc:
        load_scenario(bad, load_robot(MECANUM))
    assert str(exc.value).startswith(f"{bad}:{line}: {format_loc(loc)}: must be ") and "\n" not in str(exc.value)


def test_a_nan_twist_is_refused_not_sent_as_zero(tmp_path, capsys):
    # it used to go on the wire as 0 and the run reported "all passed"
    sc = tmp_path / "s.yaml"
    sc.write_text("name: nan\nphases:\n  - {name: a, for_s: 1, twist: [.nan, 0, 0]}\n")
    assert_refused(*cli(capsys, "run", MECANUM, "--scenario", sc, "--out", tmp_path / "o"),
                   f"{sc}:3: phases[0].twist[0]: must be a finite number, got nan")


def test_mutation_cases_cover_every_section_of_the_reference_config():
    sections = {loc[0] for loc, _ in numeric_scalars(MECANUM.read_text())}
    assert sections == {"chassis", "motor", "wheels", "controller", "drivers", "bus", "plant"}
    assert len(numeric_scalars(MECANUM.read_text())) >= 60


# --- ranges and rules across fields ---------------------------------------------------------------

def test_the_fields_that_switched_supervision_off_are_bounded():
    for field in ("watchdog_timeout_s", "feedback_timeout_s", "command_timeout_s"):
        section = "drivers" if field == "watchdog_timeout_s" else "controller"
        for value, reason in ((".inf", "must be a finite number"), ("1e6", "must be <= 3600")):
            with pytest.raises(ConfigError, match=reason):
                load_robot(MECANUM, [f"{section}.{field}={value}"])


@pytest.mark.parametrize("value, reason", [
    ("1e-9", "must be >= 1e-05"), ("1e-300", "must be >= 1e-05"),
    ("0.002", "must be <= the driver period 1 ms (drivers.loop_rate_hz 1000), got 0.002"),
])
def test_a_plant_step_too_short_to_finish_or_longer_than_the_driver_period_is_refused(tmp_path, value, reason):
    bad = tmp_path / "m.yaml"
    text = MECANUM.read_text()
    assert text.count("step_s: 0.001 ") == 1                 # (the reference config's one plant step)
    bad.write_text(text.replace("step_s: 0.001 ", f"step_s: {value} "))
    line = next(i for i, l in enumerate(bad.read_text().splitlines(), 1) if "step_s:" in l)
    with pytest.raises(ConfigError) as exc:
        load_robot(bad)
    assert str(exc.value).startswith(f"{bad}:{line}: plant.step_s: ") and reason in str(exc.value)


def test_a_faster_driver_loop_that_the_plant_step_no_longer_resolves_points_at_the_step():
    msg = str(pytest.raises(ConfigError, load_robot, MECANUM, ["drivers.loop_rate_hz=4000"]).value)
    line = next(i for i, l in enumerate(Path(MECANUM).read_text().splitlines(), 1) if l.strip().startswith("step_s:"))
    assert "plant.step_s: must be <= the driver period 0.25 ms" in msg and f"{MECANUM}:{line}:" in msg


def test_a_motor_too_stiff_for_the_plant_step_is_refused_not_run_into_nan():
    # Kt 0.3 N·m/A through 19:1: the back-EMF brake of a slipping wheel diverges at 0.5 ms steps
    msg = str(pytest.raises(ConfigError, load_robot, MECANUM, ["motor.torque_constant_nm_per_a=0.3"]).value)
    assert "plant.step_s: must be <=" in msg and "front_left's motor" in msg
    assert load_robot(MECANUM, ["motor.torque_constant_nm_per_a=0.3", "plant.step_s=0.00005"])
    msg = str(pytest.raises(ConfigError, load_robot, MECANUM,
                            ["motor.wheel_inertia_kgm2=0", "motor.rotor_inertia_kgm2=0"]).value)
    assert "motor: wheel front_left has no inertia" in msg


def test_a_roller_angle_next_to_90_degrees_names_the_wheel_field_and_its_line(tmp_path):
    bad = tmp_path / "m.yaml"
    text = MECANUM.read_text()
    bad.write_text(text.replace("roller_angle_deg: -45, inverted: false, node_id: 1",
                                "roller_angle_deg: 89.9999999, inverted: false, node_id: 1"))
    line = next(i for i, l in enumerate(text.splitlines(), 1) if "node_id: 1}" in l)
    msg = str(pytest.raises(ConfigError, load_robot, bad).value)
    assert msg.startswith(f"{bad}:{line}: wheels[0].roller_angle_deg: |roller angle| must be <= 85 deg")
    assert "89.9999999" in msg


@pytest.mark.parametrize("edit, field", [
    ("rolling_direction_deg: 0, radius_m: 0.05, roller_angle_deg: -45",
     "wheels[0].rolling_direction_deg"),
    ("position_m: [0.20, 0.17],  rolling_direction_deg: 0, radius_m: 0.05, roller_angle_deg: -45",
     "wheels[0].position_m[0]"),
])
def test_nan_in_wheel_geometry_names_the_field_not_the_top_level(tmp_path, edit, field):
    text = MECANUM.read_text()
    assert edit in text
    bad_edit = edit.replace("rolling_direction_deg: 0,", "rolling_direction_deg: .nan,", 1) \
        if field.endswith("rolling_direction_deg") else edit.replace("[0.20,", "[.nan,")
    bad = tmp_path / "m.yaml"
    bad.write_text(text.replace(edit, bad_edit, 1))
    msg = str(pytest.raises(ConfigError, load_robot, bad).value)
    assert f": {field}: must be a finite number, got nan" in msg and "(top level)" not in msg


def test_a_nearly_degenerate_layout_is_refused_by_its_condition_number(tmp_path):
    # three omni wheels rolling almost the same way: not parallel, rank 3, but a twist along x
    # needs wheel speeds ~10^5 times those of a twist along y
    text = ("name: thin\nchassis: {mass_kg: 5}\nwheels:\n"
            "  - {name: a, position_m: [0.2, 0.0], radius_m: 0.05, rolling_direction_deg: 90, node_id: 1}\n"
            "  - {name: b, position_m: [-0.2, 0.0], radius_m: 0.05, rolling_direction_deg: 90, node_id: 2}\n"
            "  - {name: c, position_m: [0.0, 0.1], radius_m: 0.05, rolling_direction_deg: 89.999, node_id: 3}\n")
    bad = tmp_path / "thin.yaml"
    bad.write_text(text)
    msg = str(pytest.raises(ConfigError, load_robot, bad).value)
    assert msg.startswith(f"{bad}:3: wheels: Jacobian condition number") and "> 10000" in msg


def test_bus_options_are_checked_like_any_other_field(tmp_path):
    text = MECANUM.read_text()
    line = next(i for i, l in enumerate(text.splitlines(), 1) if l.strip().startswith("options:"))
    for options, reason in (("{clock: 1}", "bus.options.clock: cannot be set"),
                            ("{bitrate: 500000}", "bus.options.bitrate: is set by bus.bitrate"),
                            ("{tx_queue_len: .nan}", "bus.options.tx_queue_len: must be a finite number"),
                            ("{filters: [{a: .inf}]}", "bus.options.filters[0].a: must be a finite number")):
        bad = tmp_path / "m.yaml"
        bad.write_text(text.replace("options: {}", f"options: {options}"))
        msg = str(pytest.raises(ConfigError, load_robot, bad).value)
        assert msg.startswith(f"{bad}:{line}: ") and reason in msg, msg


def test_a_reference_to_a_missing_event_names_the_field_and_its_line(tmp_path, capsys):
    sc = tmp_path / "s.yaml"
    sc.write_text("name: x\nphases:\n  - {name: a, for_s: 1}\nevents:\n  - {at_s: 0.5, do: estop}\n"
                  "expect:\n  - {name: ok, controller_state: FAULT}\n"
                  "  - {name: stops, wheels_stopped_within_ms: 100,\n     after: 3}\n")
    assert_refused(*cli(capsys, "run", MECANUM, "--scenario", sc, "--out", tmp_path / "o"),
                   f"{sc}:9: expect[1].after: no event 3 (there are 1: 0..0)")
    sc.write_text("name: x\nphases:\n  - {name: a, for_s: 1}\nexpect:\n  - {max_twist_error: 0.1,\n"
                  "     phase: b}\n")
    assert_refused(*cli(capsys, "run", MECANUM, "--scenario", sc, "--out", tmp_path / "o"),
                   f"{sc}:6: expect[0].phase: no phase named 'b'")


def test_check_prints_each_warning_once(capsys):
    code, out, err = cli(capsys, "check", MECANUM, "--set", "drivers.feedback_rate_hz=900",
                         "--set", "controller.max_wheel_speed_rad_s=40")
    assert code == 0 and err == ""
    warnings = [l for l in out.splitlines() if l.startswith("warning:")]
    assert len(warnings) == 2 and len(set(warnings)) == 2
    assert any("worst-case bus load" in w for w in warnings) and any("free speed" in w for w in warnings)


# --- encodings ------------------------------------------------------------------------------------

def test_a_latin1_file_is_refused_at_the_line_of_its_first_non_utf8_byte(tmp_path, capsys):
    bad = tmp_path / "latin1.yaml"
    bad.write_bytes(KIWI.read_text().replace("description: ", "description: café ").encode("latin-1"))
    line = next(i for i, l in enumerate(KIWI.read_text().splitlines(), 1) if l.startswith("description:"))
    msg = assert_refused(*cli(capsys, "check", bad), f"{bad}:{line}: not UTF-8 text: byte 0xe9")
    assert_refused(*cli(capsys, "run", bad, "--duration", "0.2", "--out", tmp_path / "o"), msg[10:])


@pytest.mark.parametrize("encoding", ["utf-16", "utf-16-le", "utf-16-be", "utf-32", "utf-32-be", "utf-8-sig"])
def test_utf16_and_utf32_files_load_as_yaml_allows(tmp_path, encoding):
    # with a byte-order mark (utf-16, utf-32, utf-8-sig) or recognised by their zero bytes
    p = tmp_path / "robot.yaml"
    p.write_bytes(KIWI.read_text().encode(encoding))
    assert load_robot(p) == load_robot(KIWI)


@pytest.mark.parametrize("raw, reason", [
    (codecs.BOM_UTF16_LE + "name: x\n".encode("utf-16-le")[:-1], "not UTF-16 text"),
    (b"name: x\n\x00\n", "invalid YAML: character U+0000 is not allowed"),
    (b"name: x\nchassis: {mass_kg: \x07}\n", "invalid YAML: character U+0007 is not allowed"),
])
def test_broken_encodings_and_control_characters_are_one_line(tmp_path, capsys, raw, reason):
    bad = tmp_path / "bad.yaml"
    bad.write_bytes(raw)
    msg = assert_refused(*cli(capsys, "check", bad), f"{bad}:")
    assert reason in msg


# --- size, nesting, aliases -----------------------------------------------------------------------

def test_a_file_larger_than_the_bound_is_refused_without_reading_it_all(tmp_path, capsys):
    big = tmp_path / "big.yaml"
    big.write_text("name: x\ndescription: '" + "x" * config.MAX_FILE_BYTES + "'\n")
    assert_refused(*cli(capsys, "check", big), f"{big}: larger than 1024 KiB")


def test_a_device_that_never_ends_is_refused_by_the_size_bound(capsys):
    assert_refused(*cli(capsys, "check", "/dev/zero"), "/dev/zero: larger than")


@pytest.mark.parametrize("depth", [600, 100_000])
def test_deep_nesting_is_refused_on_the_event_stream_not_by_recursion(tmp_path, capsys, depth):
    # the composer recurses per level: 100 000 levels would be a RecursionError (or a crash)
    bad = tmp_path / "deep.yaml"
    bad.write_text("name: x\nchassis: " + "[" * depth + "]" * depth + "\n")
    assert_refused(*cli(capsys, "check", bad), f"{bad}:2: nested more than 32 levels deep")
    deep_map = tmp_path / "deep_map.yaml"
    deep_map.write_text("".join("  " * i + f"k{i}:\n" for i in range(40)) + "  " * 40 + "v: 1\n")
    assert_refused(*cli(capsys, "check", deep_map), f"{deep_map}:33: nested more than 32 levels deep")


def billion_laughs(levels: int, fan: int = 9) -> str:
    lines = ["name: bomb", f"a0: &a0 [{', '.join(['lol'] * fan)}]"]
    for i in range(1, levels):
        lines.append(f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * fan)}]")
    return "\n".join(lines) + "\n"


def test_an_alias_bomb_is_refused_before_anything_is_expanded_or_composed(tmp_path, capsys, monkeypatch):
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text(billion_laughs(9))   # 9^9 = 387 million strings once expanded
    composed = []
    monkeypatch.setattr(yaml.SafeLoader, "compose_node",
                        lambda self, *a: composed.append(1) or pytest.fail("composed a bomb"))
    assert_refused(*cli(capsys, "check", bomb), f"{bomb}:7: the file expands to more than 100000 values")
    assert composed == []


def test_the_structure_check_reads_each_event_once_and_stops_at_the_bound(tmp_path, monkeypatch):
    # the work is bounded by the file, not by what it would expand to: count the parser's events
    counted = []
    real_parse = yaml.parse

    def counting(stream, Loader):
        for ev in real_parse(stream, Loader=Loader):
            counted.append(ev)
            yield ev

    text = billion_laughs(12)    # 9^12 once expanded
    monkeypatch.setattr(yaml, "parse", counting)
    with pytest.raises(ConfigError, match="expands to more than"):
        config._check_structure(text, "bomb.yaml")
    total = sum(1 for _ in real_parse(text, Loader=yaml.SafeLoader))
    assert len(counted) < total     # refused part-way through the file


def test_the_line_map_does_not_follow_aliases(tmp_path):
    # accepted (9^4 = 6561 values), but the line map stays the size of the file
    text = billion_laughs(4)
    data = yaml.safe_load(text)
    assert len(data["a3"]) == 9 and len(data["a3"][0][0]) == 9
    lines = config.line_map(text)
    assert len(lines) < 60
    assert lines[("a3",)] == 5 and ("a3", 8) in lines
    assert ("a3", 0, 0) not in lines and ("a2", 0, 0) not in lines   # nothing walked through an alias


def test_a_recursive_alias_is_refused(tmp_path, capsys):
    bad = tmp_path / "rec.yaml"
    bad.write_text("name: x\nchassis: &c {mass_kg: 5, more: *c}\n")
    assert_refused(*cli(capsys, "check", bad), f"{bad}:2: alias *c is inside the node it names")


def test_aliases_within_bounds_still_work_and_an_override_changes_one_copy(tmp_path):
    # wheels sharing settings through a merge key and one motor section through an alias
    p = tmp_path / "shared.yaml"
    p.write_text("name: t\nchassis: {mass_kg: 1}\nwheels:\n"
                 "  - &w {name: a, position_m: [0, 0], radius_m: 0.05, node_id: 1, motor: &m {gear_ratio: 20}}\n"
                 "  - {<<: *w, name: b, position_m: [1, 0], rolling_direction_deg: 90, node_id: 2, motor: *m}\n"
                 "  - {<<: *w, name: c, position_m: [0, 1], rolling_direction_deg: 45, node_id: 3, motor: *m}\n")
    cfg = load_robot(p)
    assert [w.radius_m for w in cfg.wheels] == [0.05] * 3
    assert [cfg.wheel_motor(i).gear_ratio for i in range(3)] == [20.0] * 3
    cfg = load_robot(p, ["wheels.1.motor.gear_ratio=30", "wheels.2.radius_m=0.06"])
    assert [cfg.wheel_motor(i).gear_ratio for i in range(3)] == [20.0, 30.0, 20.0]
    assert [w.radius_m for w in cfg.wheels] == [0.05, 0.05, 0.06]


def test_several_documents_or_no_mapping_are_one_line(tmp_path, capsys):
    two = tmp_path / "two.yaml"
    two.write_text(KIWI.read_text() + "---\nname: other\n")
    line = assert_refused(*cli(capsys, "check", two), f"{two}:")
    assert "expected a single document in the stream, but found another document" in line
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert_refused(*cli(capsys, "check", empty), f"{empty}: the file is empty")
    listed = tmp_path / "list.yaml"
    listed.write_text("- a\n")
    assert_refused(*cli(capsys, "check", listed), f"{listed}: the file must hold a mapping of sections, got list")


# --- --set oddities -------------------------------------------------------------------------------

@pytest.mark.parametrize("item, message", [
    ("controller.loop_rate_hz", "--set controller.loop_rate_hz: expected PATH=VALUE"),
    ("=5", "--set =5: expected PATH=VALUE"),
    ("controller..loop_rate_hz=5", "--set controller..loop_rate_hz=5: empty name in the path"),
    (".x=1", "--set .x=1: empty name in the path"),
    ("wheels.9.radius_m=0.1", "--set wheels.9.radius_m=0.1: wheels is a list: no item '9' (items: 0..3)"),
    ("wheels.-1.radius_m=0.1", "--set wheels.-1.radius_m=0.1: wheels is a list: no item '-1'"),
    ("wheels.left.radius_m=0.1", "--set wheels.left.radius_m=0.1: wheels is a list: no item 'left'"),
    ("chassis.mass_kg.x=1", "--set chassis.mass_kg.x=1: chassis.mass_kg is a value (12.0), not a section"),
    ("name.x=1", "--set name.x=1: name is a value ('mecanum4'), not a section"),
    ("controller.loop_rate_hz=[1", "--set controller.loop_rate_hz=[1: the value is not valid YAML"),
    ("controller.loop_rate_hz=!!python/object:os.system x", "the value is not valid YAML"),
    ("controller.loop_rate_hz=*a", "the value is not valid YAML: found undefined alias"),
    ("chassis=5", "--set chassis=5: chassis: must be a mapping, got 5"),
    ("wheels=5", "--set wheels=5: wheels: must be a list, got 5"),
    ("wheels.0=5", "--set wheels.0=5: wheels[0]: must be a mapping, got 5"),
    ("controller={loop_rate_hz: .inf}", "--set controller={loop_rate_hz: .inf}: controller.loop_rate_hz: "
                                        "must be a finite number"),
    ("controler.loop_rate_hz=5", "--set controler.loop_rate_hz=5: controler: unknown key 'controler' "
                                 "(did you mean 'controller'?)"),
    ("plant.initial_pose.3=1", "--set plant.initial_pose.3=1: plant.initial_pose is a list: no item '3'"),
    ("chassis.mass_kg=" + "[" * 50 + "]" * 50, "the value is not valid YAML: nested more than 32 levels"),
    ("." * 40 + "x=1", "empty name in the path"),
    (".".join(["a"] * 20) + "=1", "path deeper than 16 names"),
])
def test_set_oddities_are_one_line_naming_the_set(tmp_path, capsys, item, message):
    for argv in (["check", MECANUM], ["run", MECANUM, "--duration", "0.2", "--out", tmp_path / "o"]):
        line = assert_refused(*cli(capsys, *argv, "--set", item), f"{MECANUM}: --set ")
        assert message in line, line
    assert not (tmp_path / "o").exists()


def test_a_huge_wrong_value_is_quoted_short(tmp_path, capsys):
    bad = tmp_path / "m.yaml"
    bad.write_text(MECANUM.read_text().replace("mass_kg: 12.0", "mass_kg: " + "x" * 100_000))
    line = assert_refused(*cli(capsys, "check", bad), f"{bad}:8: chassis.mass_kg: must be a number, got 'xxx")
    assert line.endswith("...") and len(line) < 200 + len(str(bad))


def test_an_error_in_a_set_value_names_the_set_not_the_old_line(capsys):
    line = assert_refused(*cli(capsys, "check", MECANUM, "--set", "chassis.mass_kg=-1"),
                          f"{MECANUM}: --set chassis.mass_kg=-1: chassis.mass_kg: must be >= 0.1, got -1")
    assert ":8:" not in line


def test_a_rule_across_fields_broken_by_a_set_names_the_section_line_and_the_set(capsys):
    line = next(i for i, l in enumerate(KIWI.read_text().splitlines(), 1) if l.startswith("wheels:"))
    assert_refused(*cli(capsys, "check", KIWI, "--set", "wheels.0.rolling_direction_deg=30",
                        "--set", "wheels.1.rolling_direction_deg=210"),
                   f"{KIWI}:{line} (after --set wheels.0.rolling_direction_deg=30): wheels: all roller axes "
                   "are parallel")


# --- end to end, as the installed console script --------------------------------------------------

@pytest.mark.parametrize("name, content, expected", [
    ("inf.yaml", lambda: MECANUM.read_text().replace("mass_kg: 12.0", "mass_kg: .inf"),
     ":8: chassis.mass_kg: must be a finite number, got inf"),
    ("watchdog.yaml", lambda: MECANUM.read_text().replace("watchdog_timeout_s: 0.1", "watchdog_timeout_s: .inf"),
     "drivers.watchdog_timeout_s: must be a finite number, got inf"),
    ("latin1.yaml", lambda: KIWI.read_text().replace("description: ", "description: é").encode("latin-1"),
     ": not UTF-8 text: byte 0xe9"),
    ("deep.yaml", lambda: "name: x\nchassis: " + "[" * 600 + "]" * 600 + "\n", ":2: nested more than 32"),
    ("bomb.yaml", lambda: billion_laughs(9), ":7: the file expands to more than 100000 values"),
    ("twice.yaml", lambda: MECANUM.read_text().replace("  gear_ratio: 19.0\n",
                                                       "  gear_ratio: 14.0\n  gear_ratio: 15.0\n"),
     (f":{MECANUM.read_text().splitlines().index('  gear_ratio: 19.0') + 2}: duplicate key 'gear_ratio' (also line "
      f"{MECANUM.read_text().splitlines().index('  gear_ratio: 19.0') + 1}): each key may appear once")),
])
@pytest.mark.parametrize("command", ["check", "run"])
def test_the_console_script_refuses_with_exit_2_and_one_line(tmp_path, name, content, expected, command):
    bad = tmp_path / name
    data = content()
    bad.write_bytes(data if isinstance(data, bytes) else data.encode())
    extra = ["--duration", "0.2", "--out", str(tmp_path / "o")] if command == "run" else []
    r = holocart(command, str(bad), *extra)
    assert r.returncode == 2 and r.stdout == "" and "Traceback" not in r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"holocart: {bad}") and expected in lines[0], r.stderr
    assert not (tmp_path / "o").exists()
