"""Every shipped scenario (and the demo) on every shipped robot, in lockstep: wheel roles resolve,
it passes, and its bus log is byte for byte the recorded one (tests/bus_logs.py)."""

from __future__ import annotations

import json

import pytest

from bus_logs import DEMO, ROBOTS, SCENARIOS, key, log_hash, recorded, run_args
from holocart.sim.cli.main import main

RECORDED = recorded()


def test_the_matrix_covers_every_robot_and_scenario():
    assert len(ROBOTS) >= 5 and len(SCENARIOS) >= 9
    assert set(RECORDED) == {key(r, s) for r in ROBOTS for s in [None, *SCENARIOS]}, \
        "a robot or scenario was added or removed: re-record with `python tests/bus_logs.py`"


@pytest.mark.slow
@pytest.mark.parametrize("scenario", [None, *SCENARIOS], ids=lambda p: p.stem if p else DEMO)
@pytest.mark.parametrize("robot", ROBOTS, ids=lambda p: p.stem)
def test_every_shipped_scenario_passes_on_every_shipped_robot_with_the_recorded_bus_log(
        tmp_path, capsys, robot, scenario):
    out = tmp_path / "run"
    code = main(run_args(robot, scenario, out))
    err = capsys.readouterr().err
    assert code != 2, err                     # the file is valid on this robot: every wheel resolves
    summary = json.loads((out / "summary.json").read_text())
    checks = summary["expectations"]["checks"]
    assert checks and all(c["judged"] for c in checks)
    failed = [f"{c['name']}: {c['detail']}" for c in checks if not c["passed"]]
    assert code == 0 and not failed, failed
    assert log_hash(out) == RECORDED.get(key(robot, scenario)), \
        "the bus log changed: if the wire is meant to change, re-record with `python tests/bus_logs.py`"
