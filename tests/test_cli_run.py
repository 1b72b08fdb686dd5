"""`holocart run` end to end: the demo, every shipped scenario, outputs, exit codes, determinism."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cantools
import can
import pytest

from holocart.sim.cli.main import main

ROOT = Path(__file__).resolve().parent.parent
MECANUM = str(ROOT / "configs" / "mecanum4.yaml")

SHORT = """\
name: short
phases:
  - {name: forward, for_s: 0.6, twist: [0.4, 0.0, 0.0]}
  - {name: strafe, for_s: 0.6, twist: [0.0, 0.4, 0.0]}
events:
  - {at_s: 0.3, do: drop, ids: [0x010], probability: 0.3, for_s: 0.2}
expect:
  - {name: moved forward then left, pose: [0.25, 0.18, 0], tolerance_m: 0.03}
"""


def write(tmp_path: Path, text: str, name: str = "s.yaml") -> str:
    p = tmp_path / name
    p.write_text(text)
    return str(p)


@pytest.mark.slow
def test_the_demo_writes_log_telemetry_summary_and_report(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", MECANUM, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for phase in ("forward", "strafe_left", "diagonal", "spin", "arc", "square_east", "stop"):
        assert phase in text
    assert "bus load mean" in text and "real-time factor" in text and "all passed" in text
    summary = json.loads((out / "summary.json").read_text())
    for key in ("real_time_factor", "bus_load_mean", "bus_load_peak", "overruns", "phases", "expectations"):
        assert key in summary
    assert summary["expectations"]["passed"] is True
    assert 20.0 < summary["bus_load_mean"] <= summary["bus_load_peak"] < 70.0
    forward = next(p for p in summary["phases"] if p["phase"] == "forward")
    assert forward["achieved"][0] == pytest.approx(0.5, abs=0.01)
    assert {"twist_error", "pose_error_m", "odometry_error_m"} <= set(forward)
    assert (out / "report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    header = (out / "telemetry.csv").read_text().splitlines()[0].split(",")
    assert "true_x" in header and "odom_x" in header and "setpoints.front_left" in header


def test_the_bus_log_is_candump_format_and_decodes_with_cantools(tmp_path):
    out = tmp_path / "run"
    assert main(["run", MECANUM, "--scenario", write(tmp_path, SHORT), "--out", str(out), "--no-plot"]) == 0
    db = cantools.database.load_file(str(ROOT / "bus" / "holocart.dbc"))
    twists = []
    with can.LogReader(str(out / "bus.log")) as reader:
        for msg in reader:
            if msg.arbitration_id == db.get_message_by_name("TwistCommand").frame_id:
                twists.append(db.decode_message(msg.arbitration_id, msg.data))
    assert twists and twists[0]["vx"] == pytest.approx(0.4) and twists[-1]["vy"] == pytest.approx(0.4)
    # and the command-line decoder of cantools reads it too
    r = subprocess.run([sys.executable, "-m", "cantools", "decode", str(ROOT / "bus" / "holocart.dbc")],
                       stdin=open(out / "bus.log"), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "TwistCommand(" in r.stdout and "DriverFeedback_1(" in r.stdout


def test_same_seed_gives_a_byte_identical_bus_log(tmp_path):
    s = write(tmp_path, SHORT)
    for d in ("a", "b"):
        assert main(["run", MECANUM, "--scenario", s, "--seed", "7", "--out", str(tmp_path / d), "--no-plot"]) == 0
    a, b = (tmp_path / "a" / "bus.log").read_bytes(), (tmp_path / "b" / "bus.log").read_bytes()
    assert len(a) > 10_000 and a == b
    main(["run", MECANUM, "--scenario", s, "--seed", "8", "--out", str(tmp_path / "c"), "--no-plot"])
    assert (tmp_path / "c" / "bus.log").read_bytes() != a  # the drops are seeded


# every shipped scenario on every shipped robot: tests/test_scenario_matrix.py


def test_a_scenario_whose_expectation_fails_exits_1(tmp_path, capsys):
    wrong = SHORT.replace("pose: [0.25, 0.18, 0]", "pose: [1.0, 0.0, 0]")
    assert main(["run", MECANUM, "--scenario", write(tmp_path, wrong), "--out", str(tmp_path / "o"),
                 "--no-plot"]) == 1
    out = capsys.readouterr().out
    assert "[FAIL] moved forward then left" in out and "expectations: FAILED" in out
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["expectations"]["passed"] is False


def test_the_estop_scenario_catches_drivers_that_only_cut_torque(tmp_path, capsys):
    # With stop_mode.estop coast the wheels free-wheel after the e-stop: the robot rolls on.
    estop = str(ROOT / "configs" / "scenarios" / "estop.yaml")
    assert main(["run", MECANUM, "--scenario", estop, "--set", "drivers.stop_mode.estop=coast",
                 "--out", str(tmp_path), "--no-plot"]) == 1
    assert "[FAIL] every wheel stops" in capsys.readouterr().out


@pytest.mark.parametrize("text, message", [
    ("name: x\nphases: []\n", "phases: needs at least 1 items"),
    ("name: x\nphases:\n  - {name: a, for_s: 1, twist: [1, 2]}\n", "phases[0].twist[2]: too few items"),
    ("name: x\nphases:\n  - {name: a, for_s: 1}\nevents:\n  - {at_s: 1, do: explode}\n", "events[0].do: must be one of"),
    ("name: x\nphases:\n  - {name: a, for_s: 1}\nevents:\n  - {at_s: 1, do: driver_silent}\n",
     "events[0]: 'driver_silent' needs `wheel:`"),
    ("name: x\nphases:\n  - {name: a, fors: 1}\n", "unknown key 'fors' (did you mean 'for_s'?)"),
    ("name: x\nphases:\n  - {name: a, for_s: 1}\nexpect:\n  - {max_twist_error: 0.1, phase: b}\n",
     "expect[0].phase: no phase named 'b'"),
])
def test_a_bad_scenario_file_exits_2_with_one_line(tmp_path, capsys, text, message):
    path = write(tmp_path, text)
    assert main(["run", MECANUM, "--scenario", path, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"holocart: {path}:") and message in err
    assert not (tmp_path / "o").exists()


def test_an_unknown_wheel_in_a_scenario_is_a_file_error(tmp_path, capsys):
    text = "name: x\nphases:\n  - {name: a, for_s: 1}\nevents:\n  - {at_s: 0.5, do: encoder_dead, wheel: middle}\n"
    path = write(tmp_path, text)
    assert main(["run", MECANUM, "--scenario", path, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "events[0].wheel: no wheel 'middle'" in err and "front_left" in err


@pytest.mark.parametrize("bus", [[], ["--bus", "lockstep:rt"]], ids=["virtual", "lockstep"])
def test_a_realtime_run_paces_to_the_wall_clock(tmp_path, bus):
    text = "name: rt\nphases:\n  - {name: forward, for_s: 0.5, twist: [0.3, 0.0, 0.0]}\n"
    assert main(["run", MECANUM, "--realtime", *bus, "--scenario", write(tmp_path, text),
                 "--out", str(tmp_path / "o"), "--no-plot"]) == 0
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["mode"] == "real time"
    assert 0 < s["real_time_factor"] <= 1.0 + 1e-6   # paced: never faster than the wall clock
    loop = s["loop"]                                  # every 1 ms slot from t = 0 run or skipped
    assert loop["task"] == "controller" and loop["ticks"] > 0 and loop["ticks"] + loop["skipped"] >= 501
    assert s["frames"] > 0


def test_a_lockstep_run_reports_the_robots_slot_as_its_loop(tmp_path, capsys):
    # lockstep runs the whole robot as one cyclic task: its 1 ms slot is the loop reported
    text = "name: ls\nphases:\n  - {name: forward, for_s: 0.5, twist: [0.3, 0.0, 0.0]}\n"
    assert main(["run", MECANUM, "--scenario", write(tmp_path, text), "--out", str(tmp_path / "o"), "--no-plot"]) == 0
    loop = json.loads((tmp_path / "o" / "summary.json").read_text())["loop"]
    assert loop["task"] == "lockstep" and loop["period_s"] == pytest.approx(1e-3)
    assert loop["ticks"] == 501 and loop["skipped"] == 0 and loop["exec_us_mean"] > 0.0
    assert loop["late_us_p99"] == 0.0                 # simulated time: never late
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("loop:"))
    assert f"the robot's 1 ms slot (every node and the plant) {loop['exec_us_mean']:.1f} µs mean" in line


@pytest.mark.slow
def test_perf_measures_and_reports_every_figure_as_json(capsys):
    assert main(["perf", "--sim-seconds", "0.2", "--repeat", "1", "--rt-seconds", "0", "--scale-seconds", "0.05",
                 "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    cells = {(row["robot"], row["wheels"], row["rate_hz"]) for row in r["scaling"]}
    assert cells == {(robot, n, hz) for robot, n in (("kiwi3", 3), ("mecanum4", 4), ("hex6", 6))
                     for hz in (250, 500, 1000)}
    assert all(row["bench_us_per_ms"] > 0 and row["floor_us_per_ms"] > 0 for row in r["scaling"])
    assert r["lockstep"]["lockstep"]["real_time_factor"] > 0 and r["lockstep"]["virtual"]["real_time_factor"] > 0
    assert r["lockstep"]["lockstep"]["frames"] > 500
    assert r["codec"]["ours_us_mean"] > 0 and r["codec"]["cantools_us_mean"] > 0
    assert len(r["codec"]["per_message"]) >= 8          # one row per message kind of the DBC
    assert r["plant"]["median_us"] > 0 and r["bus"]["lockstep_new_payload_us"] > 0
    assert set(r["goals"]) == {"lockstep_floor_1.3", "lockstep_20x", "codec_2us", "lockstep_bus_5us", "plant_30us"}
    ls = r["lockstep"]                               # the bench and the floor, side by side
    assert ls["floor"]["frames"] == ls["lockstep"]["frames"] and ls["floor"]["real_time_factor"] > 0
    assert ls["floor_ratio"] == pytest.approx(ls["floor"]["runs"][0] / ls["lockstep"]["runs"][0])
    assert ls["floor_ratio_cpu"] == pytest.approx(ls["lockstep"]["cpu_runs"][0] / ls["floor"]["cpu_runs"][0])
    assert r["goals"]["lockstep_floor_1.3"] == (ls["floor_ratio_cpu"] <= 1.3)


@pytest.mark.slow
def test_perf_real_time_runs_robot_controller_and_floor_in_rounds(capsys):
    assert main(["perf", "--sim-seconds", "0.1", "--repeat", "1", "--rt-seconds", "0.3", "--rt-rounds", "2",
                 "--rt-priority", "0", "--scale-seconds", "0", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert len(r["realtime_rounds"]) == 2
    for key in ("realtime", "realtime_controller_alone", "realtime_machine_floor"):
        f = r[key]
        assert f["ticks"] > 0 and f["ticks"] + f["missed_deadlines"] >= 250   # the 1 ms slots of 0.3 s
        assert 0 <= f["late_us_p50"] <= f["late_us_p99"] <= f["late_us_p999"]
        assert f["missed_pct"] in {x[key] for x in r["realtime_rounds"]}       # one of the rounds: the median
        assert f["policy"]["priority"] == 0 and f["policy"]["gc_frozen"]
    assert {"realtime_missed_0.1pct", "realtime_p99_50us"} <= set(r["goals"])
    assert main(["perf", "--sim-seconds", "0.1", "--repeat", "1", "--rt-seconds", "0.2", "--rt-rounds", "1",
                 "--rt-priority", "0", "--scale-seconds", "0"]) == 0
    table = capsys.readouterr().out
    assert "machine floor (empty task, same clock)" in table and "missed % per round" in table
    assert "host policy: normal scheduler" in table


def test_a_phase_cut_short_by_duration_is_not_judged_for_tracking(tmp_path, capsys):
    # the demo's strafe starts at 2.0 s: a 2.05 s run sees its first 50 ms, before it can settle
    assert main(["run", MECANUM, "--duration", "2.05", "--out", str(tmp_path / "a"), "--no-plot"]) == 0
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    rows = {r["phase"]: r for r in s["phases"]}
    assert rows["forward"]["settled"] and not rows["strafe_left"]["settled"]
    check = next(c for c in s["expectations"]["checks"] if c["kind"] == "max_twist_error")
    assert check["passed"] and "cut short by the end of the run: strafe_left" in check["detail"]
    # the table says so too, instead of the twist the phase had not reached yet
    strafe = next(l for l in capsys.readouterr().out.splitlines() if l.startswith("strafe_left"))
    assert "not settled" in strafe and "0.7071" not in strafe
    # nothing settled at all: the tracking expectation is not judged (it neither passes by
    # checking nothing nor fails for what the end of the run did); the odometry one still judges
    assert main(["run", MECANUM, "--duration", "0.1", "--out", str(tmp_path / "b"), "--no-plot"]) == 0
    out = capsys.readouterr().out
    assert "[NOT JUDGED] tracks every phase: no phase ran long enough to settle before the end of the run " \
           "(cut short: forward)" in out and "[PASS] odometry stays close to truth" in out
    s = json.loads((tmp_path / "b" / "summary.json").read_text())
    check = next(c for c in s["expectations"]["checks"] if c["kind"] == "max_twist_error")
    assert check["judged"] is False and check["passed"] is None
    assert s["expectations"]["passed"] is True and s["expectations"]["not_judged"] == 2


def test_tracking_a_phase_that_begins_after_the_run_is_not_judged_but_bad_tracking_fails(tmp_path, capsys):
    text = SHORT.split("events:")[0] + "expect:\n  - {name: strafes, max_twist_error: 0.05, phase: strafe}\n"
    assert main(["run", MECANUM, "--scenario", write(tmp_path, text), "--duration", "0.5",
                 "--out", str(tmp_path / "a"), "--no-plot"]) == 1   # nothing judged: cannot pass
    assert "[NOT JUDGED] strafes: no phase ran long enough to settle before the end of the run " \
           "(begins after it: strafe)" in capsys.readouterr().out
    # a phase that ran and settled, tracked worse than asked: a failure
    tight = text.replace("max_twist_error: 0.05", "max_twist_error: 0.00001")
    assert main(["run", MECANUM, "--scenario", write(tmp_path, tight), "--out", str(tmp_path / "b"), "--no-plot"]) == 1
    assert "[FAIL] strafes: worst phase strafe: twist error" in capsys.readouterr().out


def test_a_failed_run_piped_into_a_reader_that_leaves_still_writes_and_exits_1(tmp_path):
    # `holocart run ... | head -1`: the reader closes the pipe after the first line; the run
    # still writes its outputs and returns its own exit code (not 0 for a failure)
    wrong = SHORT.replace("pose: [0.25, 0.18, 0]", "pose: [1.0, 0.0, 0]")
    for name, scenario, code in (("fails", wrong, 1), ("passes", SHORT, 0)):
        out = tmp_path / name
        proc = subprocess.Popen([sys.executable, "-m", "holocart.sim.cli.main", "run", MECANUM, "--scenario",
                                 write(tmp_path, scenario, f"{name}.yaml"), "--out", str(out), "--no-plot"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
        assert proc.stdout is not None and proc.stdout.readline().startswith(b"holocart run: mecanum4")
        proc.stdout.close()
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == code and err == b"", err
        assert json.loads((out / "summary.json").read_text())["expectations"]["passed"] is (code == 0)
