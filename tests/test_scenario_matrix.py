"""Every shipped scenario on every shipped robot, in lockstep: wheel roles resolve, and it passes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sim.cli import main

ROOT = Path(__file__).resolve().parent.parent
ROBOTS = sorted((ROOT / "configs").glob("*.yaml"))
SCENARIOS = sorted((ROOT / "configs" / "scenarios").glob("*.yaml"))

def test_the_matrix_covers_every_robot_and_scenario():
    assert len(ROBOTS) >= 5 and len(SCENARIOS) >= 9


@pytest.mark.slow
@pytest.mark.parametrize("scenario", SCENARIOS, ids=lambda p: p.stem)
@pytest.mark.parametrize("robot", ROBOTS, ids=lambda p: p.stem)
def test_every_shipped_scenario_passes_on_every_shipped_robot(tmp_path, capsys, robot, scenario):
    code = main(["run", str(robot), "--scenario", str(scenario), "--out", str(tmp_path), "--no-plot"])
    out = capsys.readouterr()
    assert code != 2, out.err                 # the file is valid on this robot: every wheel resolves
    summary = json.loads((tmp_path / "summary.json").read_text())
    checks = summary["expectations"]["checks"]
    assert checks and all(c["judged"] for c in checks)
    failed = [f"{c['name']}: {c['detail']}" for c in checks if not c["passed"]]
    assert code == 0 and not failed, failed
