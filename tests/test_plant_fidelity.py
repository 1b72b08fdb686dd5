"""The shipped default rates are fine enough: over the whole demo the robot's true path at the
config's plant step and driver rate stays within 1 mm of a run at a fine 0.125 ms plant step.

Logic only (positions from two lockstep runs); the speed the coarser step buys is measured by
`holocart perf`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from holocart.firmware.config import load_robot
from holocart.sim.bench.bench import Bench
from holocart.sim.bench.scenario import demo
from holocart.sim.plant.plant import with_plant

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
REFERENCE_STEP_S = 0.000125
MAX_DRIFT_M = 0.001


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["mecanum4", "hex6"])
def test_the_default_plant_step_keeps_the_demo_within_1_mm_of_a_fine_step_reference(robot):
    cfg = load_robot(CONFIGS / f"{robot}.yaml")
    assert cfg.plant.step_s > 2 * REFERENCE_STEP_S           # (a real comparison, not the same run)
    runs = [Bench(c, demo()).run().telemetry for c in (cfg, with_plant(cfg, step_s=REFERENCE_STEP_S))]
    run, ref = runs
    assert np.array_equal(run["t"], ref["t"]) and run["t"][-1] == pytest.approx(demo().duration_s)
    drift = np.hypot(run["true_x"] - ref["true_x"], run["true_y"] - ref["true_y"])
    travelled = np.hypot(np.diff(ref["true_x"]), np.diff(ref["true_y"])).sum()
    assert travelled > 2.0                                    # the demo drives metres, not millimetres
    assert drift.max() < MAX_DRIFT_M, f"{drift.max() * 1e3:.3f} mm"
    heading = np.abs(np.angle(np.exp(1j * (run["true_heading"] - ref["true_heading"]))))
    assert heading.max() < np.radians(0.05)
