"""The floor of `holocart perf` does the bench's work: the same frames, the same physics.

Only logic is checked here (frame counts id for id, the plant's end pose); the speed of either
is measured by `holocart perf`, never asserted.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from holocart.firmware.config import load_robot
from holocart.sim.bench.bench import Bench
from holocart.sim.bench.scenario import demo
from holocart.sim.perf.floor import run_floor

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


@pytest.mark.parametrize("robot, seconds", [("mecanum4", 2.5), ("kiwi3", 1.2)])
def test_the_floor_sends_the_benchs_frames_and_drives_the_same_plant(robot, seconds):
    cfg = load_robot(CONFIGS / f"{robot}.yaml")
    floor = run_floor(cfg, seconds)
    bench = Bench(cfg, demo(), duration_s=seconds)
    r = bench.run()
    per_id: dict[int, int] = {}
    for m in r.frames:
        per_id[m.arbitration_id] = per_id.get(m.arbitration_id, 0) + 1
    assert floor["frames"] == len(r.frames) > 1000 * seconds
    assert floor["per_id"] == per_id             # id for id: setpoints, feedback, heartbeats, ...
    assert floor["sim_s"] == pytest.approx(seconds)
    # the same physics step for step: the robot drove (the demo's first phase), to the same place
    pos = bench.plant.body.position
    x, y, heading = floor["pose"]
    assert abs(pos.x - cfg.plant.initial_pose[0]) + abs(pos.y - cfg.plant.initial_pose[1]) > 0.05
    assert (x, y, heading) == pytest.approx((pos.x, pos.y, bench.plant.body.angle), abs=1e-9)


def test_the_floor_refuses_rates_that_do_not_share_its_grid():
    cfg = load_robot(CONFIGS / "mecanum4.yaml", ["drivers.loop_rate_hz=300"])
    with pytest.raises(ValueError, match="divide"):
        run_floor(cfg, 0.1)
