"""The ODrive profile from the command line: `holocart dbc --profile odrive`, `holocart check` on an
ODrive robot (id map, bus load, what rate fits), and `--set drivers.protocol=odrive` on every
shipped robot (the demo passes, and its odometry is as good as the holocart profile's)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from holocart.bus import cansimple
from holocart.sim.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))
ODRIVE = ROOT / "configs" / "mecanum4_odrive.yaml"
#: robots one axis per node, which any drivers protocol can drive (a dual-axis CANopen robot such
#: as mecanum4_zlac cannot be an ODrive robot: its config error is tested below)
SINGLE_AXIS = [c for c in CONFIGS if "channel: 2" not in c.read_text()]


def test_dbc_profile_odrive_prints_odrives_table_at_a_node(capsys):
    assert main(["dbc", "--profile", "odrive", "--node", "3"]) == 0
    out = capsys.readouterr().out
    rows = [l for l in out.splitlines() if l.startswith("0x")]
    t = cansimple.templates("0.6")
    assert len(rows) == len(t) == 26
    assert out.splitlines()[0].startswith("odrive-cansimple-0.6.10.dbc: ODrive CAN Simple, firmware 0.6, node 3")
    for row, (name, c) in zip(rows, t.items()):
        assert row.split()[:2] == [f"0x{3 << 5 | c.frame_id:03X}", name]
    hb = next(r for r in rows if " Heartbeat " in r)
    assert "every 100 ms (drivers.odrive.heartbeat_ms)" in hb and "DLC 8" in hb
    assert "0=NONE" in out and "16777216=WATCHDOG_TIMER_EXPIRED" in out   # the value tables


def test_dbc_profile_odrive_0_5_and_bad_arguments(capsys):
    assert main(["dbc", "--profile", "odrive", "--firmware", "0.5", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    names = [m["name"] for m in data["messages"]]
    assert "Get_Motor_Error" in names and "Get_Version" not in names and "Estop" in names
    assert data["profile"] == "odrive"
    assert main(["dbc", "--profile", "odrive", "--node", "63"]) == 2
    assert capsys.readouterr().err.strip() == "holocart: dbc: --node 63: an ODrive node id is 0..62"


def test_check_prints_the_id_map_and_the_odrive_bus_load(capsys):
    assert main(["check", str(ODRIVE)]) == 0
    out = capsys.readouterr().out
    assert "bus budget at 500000 bit/s, setpoints Set_Input_Vel per axis:" in out
    row = next(l for l in out.splitlines() if l.startswith("Set_Input_Vel"))
    assert row.split()[:4] == ["Set_Input_Vel", "4", "200", "800"]
    assert "CAN ids (odrive drivers, host frames at base 0x4C0):" in out
    assert "  0x000..0x01F  drivers  ODrive node 0 (front_left)" in out
    assert "  0x7E0..0x7FF  reserved ODrive broadcast node 0x3F (address discovery)" in out
    assert "no id collisions" in out
    # what controller rate fits, here and at ODrive 0.5's default bitrate
    assert ("controller.loop_rate_hz up to 473 Hz keeps the worst case within 70 % at 500000 bit/s; at ODrive "
            "0.5's default 250000 bit/s, up to 149 Hz") in out


def test_check_says_what_controller_rate_fits_odrives_250_kbit_default(capsys):
    assert main(["check", str(ODRIVE), "--set", "bus.bitrate=250000", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    b = r["bus_budget"]
    assert b["worst_pct"] > 70.0
    # 4 axes: Set_Input_Vel at f, encoder 100 Hz, heartbeat 10 Hz, host frames; 135 bits worst case
    fixed = sum(x["frames_per_s"] * x["worst_bits"] for x in b["rows"] if x["name"] != "Set_Input_Vel")
    fit = int((0.70 * 250_000 - fixed) / (4 * 135))
    assert f"controller.loop_rate_hz <= {fit} Hz fits 70 %" in " ".join(r["warnings"])
    assert main(["check", str(ODRIVE), "--set", "bus.bitrate=250000", "--set", f"controller.loop_rate_hz={fit}",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["bus_budget"]["worst_pct"] <= 70.0
    # a rate that does not fit the bus at all is refused in one line, with the rate that would
    assert main(["check", str(ODRIVE), "--set", "bus.bitrate=250000", "--set", "controller.loop_rate_hz=1000"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "worst-case load" in err[0] and f"controller.loop_rate_hz <= {fit} Hz" in err[0]


def test_a_host_frame_inside_an_odrive_node_block_is_refused_with_where(capsys):
    assert main(["check", str(ODRIVE), "--set", "wheels.2.node_id=46"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("holocart: " + str(ODRIVE) + ": --set wheels.2.node_id=46: wheels[2].node_id: host frame "
                   "TwistCommand at 0x5C0 (bus.host_id_base 0x4C0, odrive's default) lies in ODrive node 46 "
                   "(rear_left) 0x5C0..0x5DF: move the host frames with bus.host_id_base or use another node id")
    assert main(["check", str(ODRIVE), "--set", "wheels.2.node_id=46", "--set", "bus.host_id_base=0x480"]) == 0


def _final_odometry_error(out: Path) -> float:
    rows = list(csv.DictReader((out / "telemetry.csv").open()))
    last = rows[-1]
    return math.hypot(float(last["odom_x"]) - float(last["true_x"]), float(last["odom_y"]) - float(last["true_y"]))


@pytest.mark.slow
@pytest.mark.parametrize("robot", [c for c in SINGLE_AXIS if c != ODRIVE], ids=lambda p: p.stem)   # (it is one)
def test_set_drivers_protocol_odrive_works_on_every_shipped_config(tmp_path, capsys, robot):
    assert main(["check", str(robot), "--set", "drivers.protocol=odrive"]) == 0
    assert "ODrive node" in capsys.readouterr().out
    out = tmp_path / "odrive"
    assert main(["run", str(robot), "--set", "drivers.protocol=odrive", "--out", str(out), "--no-plot",
                 "--seed", "0"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert all(c["passed"] for c in summary["expectations"]["checks"])


def test_a_dual_axis_robot_set_to_odrive_is_a_one_line_error(capsys):
    dual = [c for c in CONFIGS if c not in SINGLE_AXIS]
    assert dual
    for robot in dual:
        assert main(["check", str(robot), "--set", "drivers.protocol=odrive"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and robot.name in err[0] and "channel" in err[0], err


@pytest.mark.slow
def test_the_demos_odometry_on_odrive_is_as_good_as_on_the_holocart_profile(tmp_path):
    """At the end of the demo (at rest) each run's odometry against its own ground truth: the
    ODrive profile's (float32 turns every 10 ms) within 10 % of holocart's (24-bit counts every
    2 ms) plus the float32 bound (one float32 step of a wheel's final Pos_Estimate, in metres at
    the wheel). The two robots' poses themselves differ by their different stops (coast vs ramp)."""
    robot = ROOT / "configs" / "mecanum4.yaml"
    runs = {}
    for proto in ("holocart", "odrive"):
        out = tmp_path / proto
        assert main(["run", str(robot), "--set", f"drivers.protocol={proto}", "--out", str(out), "--no-plot",
                     "--seed", "0"]) == 0
        runs[proto] = _final_odometry_error(out)
    # the largest motor-turn count of the demo is well below 2^11 turns: one float32 step is < 2^-12
    bound = float(np.spacing(np.float32(2048.0))) / 19.0 * 2 * math.pi * 0.05
    assert runs["odrive"] <= 1.1 * runs["holocart"] + bound, runs
    assert runs["holocart"] < 0.001 and runs["odrive"] < 0.001


def test_the_odrive_table_in_the_readme_is_what_holocart_dbc_prints(capsys):
    import re

    readme = (ROOT / "README.md").read_text()
    block = next(b for b in re.findall(r"```text\n(.*?)```", readme, flags=re.S)
                 if "drivers.odrive.heartbeat_ms" in b)
    assert main(["dbc", "--profile", "odrive"]) == 0
    printed = {line.rstrip() for line in capsys.readouterr().out.splitlines()}
    lines = [line.rstrip() for line in block.splitlines() if line.strip()]
    assert len(lines) >= 15
    assert [line for line in lines if line not in printed] == []
    # and the section's numbers are the shipped robot's
    flat = " ".join(readme.split())
    assert "controller at 149 Hz at most" in flat and "(40.5 % worst case)" in flat
    assert main(["check", str(ODRIVE), "--set", "bus.bitrate=250000"]) == 0
    assert "controller.loop_rate_hz <= 149 Hz" in capsys.readouterr().out
    assert main(["check", str(ODRIVE)]) == 0
    assert "33.30..40.50" in capsys.readouterr().out


@pytest.mark.parametrize("sets, expected", [
    (["drivers.odrive.firmware=0.7"], "drivers.odrive.firmware: must be one of '0.5' or '0.6', got 0.7"),
    (["wheels.0.node_id=63"], "wheels[0].node_id: node id 63 is not an ODrive node id (0..62; 63 is the broadcast id)"),
    (["drivers.odrive.heartbeat_ms=0"], "drivers.odrive.heartbeat_ms: must be > 0: the controller supervises"),
    (["drivers.odrive.encoder_ms=60"], ":42: controller.feedback_timeout_s: must be longer than the axes' encoder "
                                       "period (drivers.odrive.encoder_ms 60), got 0.05"),
    (["drivers.odrive.firmware=0.5", "drivers.odrive.torques_ms=10"],
     "drivers.odrive.torques_ms: firmware 0.5 has no such message"),
])
def test_bad_odrive_settings_are_one_line_errors(capsys, sets, expected):
    for cmd in ("check", "run"):
        args = [cmd, str(ODRIVE)] + [a for s in sets for a in ("--set", s)]
        assert main(args + (["--no-plot", "--out", "/nonexistent/never-written"] if cmd == "run" else [])) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expected in err[0] and err[0].startswith(f"holocart: {ODRIVE}"), err
