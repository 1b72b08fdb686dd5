"""The DJI profile against the holocart profile on the same chassis: the velocity loop moved from
the drivers into the controller (the same estimator and PI, the same gains), with a current loop
of 1 ms in between, so tracking, odometry and the path the robot drives must agree closely."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from holocart.sim.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "mecanum4_dji.yaml"
SCENARIO = ROOT / "configs" / "scenarios" / "square.yaml"
#: the same PI in the holocart drivers as in the DJI controller
HOLOCART = ["--set", "drivers.protocol=holocart", "--set", "drivers.velocity_kp_nm_s_per_rad=1.5",
            "--set", "drivers.velocity_ki_nm_per_rad=15"]


def _run(tmp: Path, name: str, extra: list[str]) -> tuple[dict, list[dict]]:
    out = tmp / name
    assert main(["run", str(CONFIG), "--scenario", str(SCENARIO), "--out", str(out), "--no-plot", "--seed", "0",
                 *extra]) == 0
    summary = json.loads((out / "summary.json").read_text())
    with open(out / "telemetry.csv") as f:
        rows = list(csv.DictReader(f))
    return summary, rows


@pytest.mark.slow
def test_tracking_odometry_and_path_agree_with_the_holocart_profile(tmp_path, capsys):
    dji, dji_rows = _run(tmp_path, "dji", [])
    ref, ref_rows = _run(tmp_path, "holocart", HOLOCART)
    capsys.readouterr()
    assert dji["nodes"]["controller"]["rx"] > ref["nodes"]["controller"]["rx"]   # (1 kHz feedback vs 500 Hz)
    for a, b in zip(dji["phases"], ref["phases"]):
        assert a["phase"] == b["phase"]
        assert a["twist_error"] < 0.005 and b["twist_error"] < 0.005
        assert a["achieved"] == pytest.approx(b["achieved"], abs=0.002), a["phase"]
        assert a["odometry_error_m"] < 0.005
    # the path: the truth poses at every telemetry sample within 5 mm of each other
    assert len(dji_rows) == len(ref_rows)
    worst = max(((float(a["true_x"]) - float(b["true_x"])) ** 2 + (float(a["true_y"]) - float(b["true_y"])) ** 2) ** 0.5
                for a, b in zip(dji_rows, ref_rows))
    assert worst < 0.005


@pytest.mark.slow
def test_a_full_current_spoofer_is_detected_and_fought_but_moves_the_wheels_between_frames(tmp_path, capsys):
    """The DJI bus's known limit: every ESC obeys every 0x200, so another node's 20 A frames drive
    the wheels until the controller's next frame. The controller latches FAULT at the first one,
    brakes and holds the wheels at zero; the robot jitters but does not run away, and rests once
    the spoofer stops."""
    scenario = tmp_path / "spoof20a.yaml"
    scenario.write_text(
        "name: spoof20a\n"
        "description: 20 A for ESCs 1 and 2 in 0x200 from another node at 100 Hz for 1.5 s from 2 s\n"
        "phases:\n  - {name: drive, for_s: 4.5, twist: [0.4, 0.0, 0.0]}\n"
        "events:\n  - {at_s: 2.0, do: inject, frame_id: 0x200, data: '4000400000000000', period_s: 0.01, for_s: 1.5}\n"
        "expect:\n  - {name: latched at once, at_s: 2.01, controller_state: FAULT}\n"
        "  - {name: at rest once the spoofer stops, wheels_stopped_within_ms: 1800, after: 0}\n")
    out = tmp_path / "run"
    code = main(["run", str(CONFIG), "--scenario", str(scenario), "--out", str(out), "--no-plot", "--seed", "0"])
    capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())
    assert code == 0, summary["expectations"]
    with open(out / "telemetry.csv") as f:
        rows = [r for r in csv.DictReader(f) if 2.6 <= float(r["t"]) <= 3.5]
    speeds = [abs(float(r[k])) for r in rows for k in r if k.startswith("true_wheel_speeds")]
    assert max(speeds) > 0.05          # the spoofed frames do move the wheels (the limit) ...
    assert max(speeds) < 1.0           # ... but the loops hold them near zero (0.42 rad/s at worst)
    x = [float(r["true_x"]) for r in rows]
    assert max(x) - min(x) < 0.005     # the robot does not run away
