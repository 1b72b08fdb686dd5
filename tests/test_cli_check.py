"""`holocart check` as a user runs it: the installed console script, whole output, exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))
KIWI = (ROOT / "configs" / "kiwi3.yaml").read_text()


def holocart(*args: str) -> subprocess.CompletedProcess:
    # the console script of the Python running the tests, not another holocart on PATH
    exe = Path(sys.executable).with_name("holocart")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "holocart.sim.cli.main"]
    return subprocess.run(cmd + list(args), capture_output=True, text=True, cwd=ROOT, timeout=120)


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_check_accepts_every_shipped_config(path):
    r = holocart("check", str(path))
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "rank 3, condition number" in out
    assert "top speeds at" in out and "worst direction" in out
    assert "bus budget at" in out
    from holocart.firmware.config import load_robot

    for w in load_robot(path).wheels:
        assert w.name in out


def test_check_json_reports_the_same_numbers_as_the_model():
    r = holocart("check", "configs/mecanum4.yaml", "--json")
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    assert data["rank"] == 3
    # X-Mecanum, r = 0.05, a + b = 0.37: front-left row is [1, -1, -(a+b)] / r
    assert data["jacobian"][0] == pytest.approx([20.0, -20.0, -7.4])
    assert data["top_speed"]["vx_m_s"] == pytest.approx(25.0 * 0.05)
    assert data["top_speed"]["wz_rad_s"] == pytest.approx(25.0 * 0.05 / 0.37)
    # worst translation is along a diagonal, where two terms add on each wheel
    assert abs(data["worst_direction"]["angle_deg"]) == pytest.approx(45.0, abs=0.1)
    assert data["bus_budget"]["worst_pct"] <= 70.0


@pytest.mark.parametrize("edit, expected", [
    (lambda t: t.replace("mass_kg: 6.0", "mass_kgs: 6.0"), "unknown key 'mass_kgs' (did you mean 'mass_kg'?)"),
    (lambda t: t.replace("mass_kg: 6.0", "mass_kg: [6]"), "chassis.mass_kg: must be a number"),
    (lambda t: t.replace("radius_m: 0.03, node_id: 2", "radius_m: -0.03, node_id: 2"),
     "wheels[1].radius_m: must be >= 0.005, got -0.03"),
    (lambda t: t.replace("[0.075, 0.129904]", "[0.3, 0.0]").replace("[0.075, -0.129904]", "[0.0, 0.0]"),
     "wheels: contact points are collinear"),
    (lambda t: t.replace("rolling_direction_deg: 150", "rolling_direction_deg: 30")
              .replace("rolling_direction_deg: 270", "rolling_direction_deg: 210"),
     "wheels: all roller axes are parallel"),
])
def test_check_rejects_broken_configs_with_one_line_and_exit_2(tmp_path, edit, expected):
    p = tmp_path / "broken.yaml"
    p.write_text(edit(KIWI))
    r = holocart("check", str(p))
    assert r.returncode == 2
    assert r.stdout == ""
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"holocart: {p}:")
    assert expected in lines[0]


def test_check_of_a_missing_file_exits_2_without_traceback():
    r = holocart("check", "configs/does-not-exist.yaml")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "configs/does-not-exist.yaml: cannot read" in r.stderr


def test_unknown_subcommand_is_a_usage_error():
    r = holocart("fly", "configs/mecanum4.yaml")
    assert r.returncode == 2 and "invalid choice" in r.stderr
