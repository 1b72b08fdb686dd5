"""Every shipped scenario on every shipped robot, in lockstep: wheel roles resolve, and it passes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sim.cli import main

ROOT = Path(__file__).resolve().parent.parent
ROBOTS = sorted((ROOT / "configs").glob("*.yaml"))
SCENARIOS = sorted((ROOT / "configs" / "scenarios").glob("*.yaml"))

#: (robot, scenario) pairs that fail because of a firmware defect outside this test's reach,
#: with the reason. strict: the day the firmware is fixed the pair passes, XPASS fails the suite,
#: and the entry must go.
FIRMWARE_DEFECTS = {
    ("hex6", "estop"): "firmware/driver.py: after the e-stop ramp the velocity integrators hold "
                       "opposing torques (±0.3 A on hex6) and each driver cuts its torque on its own, "
                       "which kicks the robot into a 1 cm/s drift: at rest 672 ms after the e-stop (> 600)",
}


def test_the_matrix_covers_every_robot_and_scenario():
    assert len(ROBOTS) >= 5 and len(SCENARIOS) >= 9
    assert {r for r, _ in FIRMWARE_DEFECTS} <= {p.stem for p in ROBOTS}


@pytest.mark.slow
@pytest.mark.parametrize("scenario", SCENARIOS, ids=lambda p: p.stem)
@pytest.mark.parametrize("robot", ROBOTS, ids=lambda p: p.stem)
def test_every_shipped_scenario_passes_on_every_shipped_robot(tmp_path, capsys, request, robot, scenario):
    reason = FIRMWARE_DEFECTS.get((robot.stem, scenario.stem))
    if reason:
        request.applymarker(pytest.mark.xfail(reason=reason, strict=True))
    code = main(["run", str(robot), "--scenario", str(scenario), "--out", str(tmp_path), "--no-plot"])
    out = capsys.readouterr()
    assert code != 2, out.err                 # the file is valid on this robot: every wheel resolves
    summary = json.loads((tmp_path / "summary.json").read_text())
    checks = summary["expectations"]["checks"]
    assert checks and all(c["judged"] for c in checks)
    failed = [f"{c['name']}: {c['detail']}" for c in checks if not c["passed"]]
    assert code == 0 and not failed, failed
