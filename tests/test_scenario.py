"""Scenario files: nothing after the end, wheels by slot, name or role, twist warnings, `--duration`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from holocart.firmware.config import ConfigError, load_robot
from holocart.sim.cli.main import main
from holocart.sim.bench.scenario import ROLES, Scenario, load_scenario, role_slot, twist_warnings, wheel_slot

ROOT = Path(__file__).resolve().parent.parent
MECANUM = str(ROOT / "configs" / "mecanum4.yaml")
ESTOP = str(ROOT / "configs" / "scenarios" / "estop.yaml")


def robot(name: str):
    return load_robot(ROOT / "configs" / f"{name}.yaml")


def write(tmp_path: Path, text: str) -> str:
    p = tmp_path / "s.yaml"
    p.write_text(text)
    return str(p)


# --- nothing after the end ----------------------------------------------------------------------

@pytest.mark.parametrize("text, line, message", [
    ("name: x\nphases:\n  - {name: a, for_s: 1}\nexpect:\n  - {at_s: 5, controller_state: ACTIVE}\n",
     5, "expect[0].at_s: 5 s is after the end of the scenario (1 s"),
    ("name: x\nphases:\n  - {name: a, for_s: 0.5}\n  - {name: b, for_s: 0.5}\nevents:\n  - {at_s: 0.2, do: estop}\n"
     "  - {at_s: 1.5, do: reset}\n", 7, "events[1].at_s: 1.5 s is not before the end of the scenario (1 s"),
    ("name: x\nphases:\n  - {name: a, for_s: 1}\nevents:\n  - {at_s: 1.0, do: estop}\n",
     5, "events[0].at_s: 1 s is not before the end"),
    ("name: x\nphases:\n  - {name: a, for_s: 1}\nevents:\n  - {at_s: 0.5, do: estop}\nexpect:\n"
     "  - {wheels_stopped_within_ms: 800, after: 0}\n",
     7, "expect[0].wheels_stopped_within_ms: the deadline 1.3 s (event 0 at 0.5 s + 800 ms) is after the end"),
])
def test_a_time_after_the_end_is_refused_with_file_line_and_field(tmp_path, capsys, text, line, message):
    path = write(tmp_path, text)
    assert main(["run", MECANUM, "--scenario", path, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"holocart: {path}:{line}: {message}"), err
    assert not (tmp_path / "o").exists()


def test_an_expectation_at_the_very_end_is_fine():
    sc = Scenario.model_validate({"name": "x", "phases": [{"name": "a", "for_s": 1.5}, {"name": "b", "for_s": 1.5}],
                                  "expect": [{"at_s": 3.0, "controller_state": "ACTIVE"}]})
    assert sc.duration_s == 3.0


def test_a_shorter_duration_says_what_it_leaves_out_and_does_not_judge_it(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["run", MECANUM, "--scenario", ESTOP, "--duration", "3", "--out", str(out), "--no-plot"]) == 0
    cap = capsys.readouterr()
    warning = [l for l in cap.err.splitlines() if l.startswith("holocart run: warning: --duration")]
    assert len(warning) == 1
    assert "events[1] (reset at 4 s)" in warning[0]
    assert "expect[2] (still latched before the reset)" in warning[0] and "expect[3] (reset clears the latch)" in warning[0]
    assert "[NOT JUDGED] still latched before the reset: at 3.9 s, after the end of this run (3 s)" in cap.out
    assert "[NOT JUDGED] reset clears the latch" in cap.out and "[PASS] every wheel stops" in cap.out
    checks = json.loads((out / "summary.json").read_text())["expectations"]
    assert [c["judged"] for c in checks["checks"]] == [True, True, False, False]
    assert checks["passed"] is True and checks["not_judged"] == 2
    # a run that ends before anything can be judged does not pass by judging nothing
    assert main(["run", MECANUM, "--scenario", ESTOP, "--duration", "1.5", "--out", str(tmp_path / "p"),
                 "--no-plot"]) == 1
    assert "expectations: FAILED (4 not judged" in capsys.readouterr().out


def test_the_full_length_judges_everything(tmp_path, capsys):
    assert main(["run", MECANUM, "--scenario", ESTOP, "--out", str(tmp_path), "--no-plot"]) == 0
    cap = capsys.readouterr()
    assert "NOT JUDGED" not in cap.out and "--duration" not in cap.err


# --- wheels by slot, name or role ----------------------------------------------------------------

@pytest.mark.parametrize("name, expected", [
    ("mecanum4", {"front_left": "front_left", "front_right": "front_right", "rear_left": "rear_left",
                  "rear_right": "rear_right", "front": "front_left", "left": "front_left"}),
    ("kiwi3", {"front_left": "left", "front_right": "right", "rear_left": "rear", "rear_right": "rear",
               "front": "left", "rear": "rear", "right": "right"}),
    ("hex6", {"front_left": "w1", "front_right": "w5", "rear_left": "w2", "rear_right": "w4",
              "front": "w0", "rear": "w3", "left": "w1", "right": "w4"}),
    ("xdrive4", {"front_left": "front_left", "rear_right": "rear_right", "rear_left": "rear_left"}),
])
def test_a_role_names_the_wheel_furthest_in_its_direction(name, expected):
    cfg = robot(name)
    names = [w.name for w in cfg.wheels]
    got = {role: names[role_slot(role, cfg)] for role in expected}
    assert got == expected


def test_a_name_wins_over_a_role_and_slots_are_checked():
    cfg = robot("kiwi3")   # has a wheel named "left" (slot 0), and "left" is also a role
    assert wheel_slot("left", cfg) == 0 and wheel_slot("rear", cfg) == 1
    assert wheel_slot(2, cfg) == 2 and wheel_slot(3, cfg) is None and wheel_slot("middle", cfg) is None
    assert set(ROLES) >= {"front_left", "front_right", "rear_left", "rear_right"}


def test_a_wheel_that_is_no_name_slot_or_role_is_refused_listing_all_three(tmp_path):
    path = write(tmp_path, "name: x\nphases:\n  - {name: a, for_s: 1}\nevents:\n  - {at_s: 0.5, do: encoder_dead, wheel: middle}\n")
    with pytest.raises(ConfigError) as e:
        load_scenario(path, robot("hex6"))
    msg = str(e.value)
    assert msg.startswith(f"{path}:5: events[0].wheel: no wheel 'middle' on hex6")
    assert "w0, w1" in msg and "slot 0..5" in msg and "front_left" in msg


def test_the_run_says_which_wheel_a_role_chose(tmp_path, capsys):
    text = ("name: x\nphases:\n  - {name: a, for_s: 0.3, twist: [0.2, 0, 0]}\nevents:\n"
            "  - {at_s: 0.1, do: encoder_noise, wheel: rear_left, for_s: 0.1}\n")
    assert main(["run", str(ROOT / "configs" / "kiwi3.yaml"), "--scenario", write(tmp_path, text),
                 "--out", str(tmp_path / "o"), "--no-plot"]) == 0
    assert "wheels by role on kiwi3: events[0] rear_left = rear (slot 1)" in capsys.readouterr().out
    assert main(["run", MECANUM, "--scenario", str(tmp_path / "s.yaml"), "--out", str(tmp_path / "p"),
                 "--no-plot"]) == 0
    assert "wheels by role" not in capsys.readouterr().out     # mecanum4 has a wheel of that name


def test_wheels_others_leaves_out_the_wheel_of_its_event():
    base = {"name": "x", "phases": [{"name": "a", "for_s": 2.0}],
            "events": [{"at_s": 0.5, "do": "estop"}, {"at_s": 0.6, "do": "driver_reset", "wheel": 1}]}
    Scenario.model_validate({**base, "expect": [{"wheels_stopped_within_ms": 500, "after": 1, "wheels": "others"}]})
    with pytest.raises(ValueError, match="'others' means every wheel but the one event `after` names"):
        Scenario.model_validate({**base, "expect": [{"wheels_stopped_within_ms": 500, "after": 0, "wheels": "others"}]})


def test_wheels_others_is_judged_without_that_wheel():
    import numpy as np

    from holocart.sim.bench import metrics

    sc = Scenario.model_validate({"name": "x", "phases": [{"name": "a", "for_s": 2.0}],
                                  "events": [{"at_s": 0.5, "do": "driver_reset", "wheel": 2}],
                                  "expect": [{"wheels_stopped_within_ms": 500, "after": 0, "wheels": "others"},
                                             {"wheels_stopped_within_ms": 500, "after": 0}]})
    t = np.arange(0.0, 2.0, 0.01)
    speeds = np.zeros((t.size, 3))
    speeds[:, 2] = 1.0                  # the reset wheel coasts on; the others are at rest
    tel = {"t": t, "true_wheel_speeds": speeds}
    others, every = (metrics.check(e, tel, sc, [0.5], (0, 0, 0), {}, [2]) for e in sc.expect)
    assert others["passed"] and "every wheel but slot 2" in others["detail"]
    assert not every["passed"] and "a wheel still turns at 1.000 s" in every["detail"]


# --- twists the robot cannot follow --------------------------------------------------------------

def test_a_twist_beyond_the_wire_and_the_limits_warns_in_one_line(tmp_path, capsys):
    # (a 1e9 m/s twist is not physical: the file is refused, see test_hostile_configs)
    text = "name: x\nphases:\n  - {name: ok, for_s: 0.2, twist: [0.3, 0, 0]}\n  - {name: fast, for_s: 0.2, twist: [40, 0, 0]}\n"
    path = write(tmp_path, text)
    assert main(["run", MECANUM, "--scenario", path, "--out", str(tmp_path / "o"), "--no-plot"]) == 0
    warns = [l for l in capsys.readouterr().err.splitlines() if "warning" in l]
    assert len(warns) == 1
    w = warns[0]
    assert w.startswith(f"holocart run: warning: {path}:4: phases[1].twist: (40, 0, 0) on mecanum4:")
    assert "vx beyond the wire range of TwistCommand (vx -32.768..32.767)" in w
    assert "max_linear_speed_m_s 1" in w


@pytest.mark.parametrize("twist, frame, words", [
    ((1.5, 0.0, 0.0), "body", "speed 1.5 m/s > controller.max_linear_speed_m_s 1"),
    ((0.0, 0.0, 4.0), "body", "|wz| 4 rad/s > controller.max_angular_speed_rad_s 3"),
    ((0.9, 0.0, 2.5), "body", "needs a wheel at 36.5 rad/s > controller.max_wheel_speed_rad_s 25"),
    ((0.0, 0.9, 1.5), "field", "(at the worst heading)"),
])
def test_each_limit_has_its_warning(twist, frame, words):
    sc = Scenario.model_validate({"name": "x", "phases": [{"name": "a", "for_s": 1, "twist": list(twist), "frame": frame}]})
    w = twist_warnings(sc, robot("mecanum4"))
    assert len(w) == 1 and words in w[0], w


def test_shipped_twists_within_every_limit_do_not_warn():
    sc = Scenario.model_validate({"name": "x", "phases": [{"name": "a", "for_s": 1, "twist": [0.5, 0.3, 1.0]},
                                                          {"name": "b", "for_s": 1, "twist": [9, 9, 9], "stream": False}]})
    assert twist_warnings(sc, robot("mecanum4")) == []


# --- what a file may not say twice, and fields an event kind does not take -----------------------

def refused_by_run(tmp_path, capsys, text: str) -> str:
    """`holocart run` on the scenario `text`: exit 2, one stderr line (returned), no output folder."""
    path = write(tmp_path, text)
    assert main(["run", MECANUM, "--scenario", path, "--out", str(tmp_path / "o"), "--no-plot"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and not (tmp_path / "o").exists(), err
    return err.removeprefix(f"holocart: {path}")


def test_a_key_written_twice_in_a_scenario_is_refused(tmp_path, capsys):
    text = "name: x\nphases:\n  - name: a\n    for_s: 1.0\n    for_s: 2.0\n"
    assert refused_by_run(tmp_path, capsys, text) == ":5: duplicate key 'for_s' (also line 4): each key may appear once"


def test_two_phases_of_one_name_are_refused(tmp_path, capsys):
    # expectations name a phase, and a sweep's phases.<name>.* columns would keep one of the two
    text = ("name: x\nphases:\n  - {name: drive, for_s: 0.5, twist: [0.3, 0, 0]}\n  - {name: turn, for_s: 0.5}\n"
            "  - {name: drive, for_s: 0.5, twist: [0, 0.3, 0]}\n")
    assert refused_by_run(tmp_path, capsys, text) == ":5: phases[2].name: duplicate phase name 'drive' (also phases[0])"


@pytest.mark.parametrize("event, message", [
    ("{at_s: 0.5, do: estop, wheel: front_left}", "events[0]: `wheel` does not apply to `estop` (it takes at_s)"),
    ("{at_s: 0.5, do: estop, friction_mu: 0.1, probability: 0.5, frame_id: 5}",
     "events[0]: `probability`, `friction_mu`, `frame_id` do not apply to `estop` (it takes at_s)"),
    ("{at_s: 0.5, do: reset, for_s: 0.2}", "events[0]: `for_s` does not apply to `reset` (it takes at_s)"),
    ("{at_s: 0.5, do: driver_reset, wheel: 0, for_s: 0.2}",
     "events[0]: `for_s` does not apply to `driver_reset` (it takes at_s, wheel)"),
    ("{at_s: 0.5, do: drop, delay_s: 0.01}",
     "events[0]: `delay_s` does not apply to `drop` (it takes at_s, for_s, ids"),
    ("{at_s: 0.5, do: bus_off, ids: [0x10], for_s: 0.1}",
     "events[0]: `ids` does not apply to `bus_off` (it takes at_s, for_s)"),
    ("{at_s: 0.5, do: friction, friction_mu: 0.1, wheel: 0}", "events[0]: `wheel` does not apply to `friction`"),
    ("{at_s: 0.5, do: encoder_dead, wheel: 0, probability: 0.5}",
     "events[0]: `probability` does not apply to `encoder_dead`"),
    ("{at_s: 0.5, do: inject, frame_id: 0x10, data: '00', probability: 0.5}",
     "events[0]: `probability` does not apply to `inject`"),
    ("{at_s: 0.5, do: inject, frame_id: 0x10, data: '00', for_s: 0.2}",
     "events[0]: `for_s:` ends a repeated 'inject': give `period_s:` too"),
    ("{at_s: 0.5, do: inject, frame_id: 0x10, data: '00', wheels: [0]}",
     "events[0]: `wheels:` says whose setpoint frames `setpoint_rad_s:` sends"),
])
def test_a_field_the_event_kind_does_not_take_is_refused(tmp_path, capsys, event, message):
    text = f"name: x\nphases:\n  - {{name: a, for_s: 1.0}}\nevents:\n  - {event}\n"
    assert refused_by_run(tmp_path, capsys, text).startswith(f":5: {message}")


def test_every_kind_takes_the_fields_the_readme_gives_it(tmp_path):
    events = ["{at_s: 0.1, do: drop, ids: [0x10], probability: 0.5, for_s: 0.1}",
              "{at_s: 0.1, do: delay, frames: [feedback], wheels: [0], delay_s: 0.005, probability: 1.0, for_s: 0.1}",
              "{at_s: 0.1, do: duplicate, ids: [0x10]}", "{at_s: 0.1, do: corrupt, frames: [setpoint], for_s: 0.1}",
              "{at_s: 0.1, do: bus_off, for_s: 0.1}", "{at_s: 0.1, do: driver_silent, wheel: 0, for_s: 0.1}",
              "{at_s: 0.1, do: driver_reset, wheel: rear_left}", "{at_s: 0.1, do: encoder_dead, wheel: 1, for_s: 0.1}",
              "{at_s: 0.1, do: encoder_noise, wheel: 1}", "{at_s: 0.1, do: encoder_missed, wheel: 1}",
              "{at_s: 0.1, do: friction, friction_mu: 0.2, for_s: 0.1}", "{at_s: 0.1, do: estop}",
              "{at_s: 0.2, do: reset}", "{at_s: 0.2, do: enable}", "{at_s: 0.3, do: disable}",
              "{at_s: 0.1, do: inject, frame_id: 0x10, data: '0102', period_s: 0.01, for_s: 0.1}",
              "{at_s: 0.1, do: inject, setpoint_rad_s: 5.0, wheels: [0, 1], frames: [setpoint]}"]
    text = "name: x\nphases:\n  - {name: a, for_s: 1.0}\nevents:\n" + "".join(f"  - {e}\n" for e in events)
    sc = load_scenario(write(tmp_path, text), robot("mecanum4"))
    assert [e.do for e in sc.events][:5] == ["drop", "delay", "duplicate", "corrupt", "bus_off"]
    assert len(sc.events) == 17


def test_a_fault_window_running_past_the_end_is_kept_the_run_ends_it(tmp_path):
    # unlike a time after the end, the fault does act: from at_s to the end of the run (as when
    # --duration cuts a scenario short, or as an event without for_s that never ends)
    path = write(tmp_path, "name: x\nphases:\n  - {name: a, for_s: 1.0}\nevents:\n"
                           "  - {at_s: 0.5, do: drop, for_s: 10}\n")
    assert load_scenario(path).events[0].for_s == 10


@pytest.mark.parametrize("field, message", [
    ("twist: [0.3, true, 0]", "phases[0].twist[1]: must be a number, got true"),
    ("for_s: '1.0'", "phases[0].for_s: must be a number, got '1.0'"),
    ("stream: 0", "phases[0].stream: must be true or false, got 0"),
])
def test_a_scenario_value_of_the_wrong_type_is_refused_not_converted(tmp_path, capsys, field, message):
    phase = "{name: a, for_s: 1.0, " + field + "}" if not field.startswith("for_s") else "{name: a, " + field + "}"
    assert refused_by_run(tmp_path, capsys, f"name: x\nphases:\n  - {phase}\n") == f":3: {message}"


@pytest.mark.parametrize("expect, message", [
    ("{controller_state: FAULT, tolerance_m: 0.1}",
     "expect[0]: `tolerance_m` does not apply to `controller_state` (it takes name, at_s)"),
    ("{max_odometry_error_m: 0.1, phase: a}", "expect[0]: `phase` does not apply to `max_odometry_error_m`"),
    ("{pose: [0, 0, 0], settle_s: 0.2, after: 0}",
     "expect[0]: `after`, `settle_s` do not apply to `pose` (it takes name, at_s, tolerance_m, tolerance_deg)"),
    ("{max_twist_error: 0.1, stop_tolerance_rad_s: 0.2}",
     "expect[0]: `stop_tolerance_rad_s` does not apply to `max_twist_error` (it takes name, at_s, phase, settle_s)"),
])
def test_a_field_the_expectation_kind_does_not_read_is_refused(tmp_path, capsys, expect, message):
    text = f"name: x\nphases:\n  - {{name: a, for_s: 1.0}}\nexpect:\n  - {expect}\n"
    assert refused_by_run(tmp_path, capsys, text).startswith(f":5: {message}")


def test_each_expectation_kind_takes_its_own_fields():
    sc = Scenario.model_validate({"name": "x", "phases": [{"name": "a", "for_s": 1.0}],
                                  "events": [{"at_s": 0.5, "do": "estop"}],
                                  "expect": [{"name": "p", "at_s": 1.0, "pose": [0, 0, 0], "tolerance_m": 0.1,
                                              "tolerance_deg": 2},
                                             {"controller_state": "ACTIVE", "at_s": 0.4},
                                             {"wheels_stopped_within_ms": 300, "after": 0, "wheels": "all",
                                              "stop_tolerance_rad_s": 0.1},
                                             {"max_twist_error": 0.1, "phase": "a", "settle_s": 0.2},
                                             {"max_odometry_error_m": 0.05}]})
    assert [e.kind for e in sc.expect] == ["pose", "controller_state", "wheels_stopped_within_ms",
                                           "max_twist_error", "max_odometry_error_m"]
