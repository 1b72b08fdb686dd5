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


def test_perf_warms_bench_and_floor_up_and_alternates_who_goes_first(monkeypatch):
    """The first run of a process is slow (first calls, cold caches): perf runs both once, short,
    before it measures, and alternates their order, so no verdict rests on a cold run."""
    from types import SimpleNamespace

    import holocart.sim.bench.bench as bench_module
    import holocart.sim.perf.floor as floor_module
    from holocart.sim.cli import perf

    calls: list[tuple[str, float]] = []

    def cost(kind: str) -> float:   # CPU seconds per simulated second: the first call is cold
        return 1.0 if [k for k, _ in calls].count(kind) == 1 else {"floor": 0.05, "bench": 0.08}[kind]

    def fake_floor(cfg, seconds):
        calls.append(("floor", seconds))
        c = cost("floor") * seconds
        return {"cpu_s": c, "real_time_factor": seconds / c, "frames": 7}

    class FakeBench:
        def __init__(self, cfg, scenario, duration_s, **kw):
            self.kind = "virtual" if kw.get("sim_interface") == "virtual" else "bench"
            self.seconds = duration_s

        def run(self):
            calls.append((self.kind, self.seconds))
            c = cost(self.kind) * self.seconds if self.kind == "bench" else self.seconds
            return SimpleNamespace(cpu_s=c, real_time_factor=self.seconds / c, wire=[0] * 7)

    monkeypatch.setattr(floor_module, "run_floor", fake_floor)
    monkeypatch.setattr(bench_module, "Bench", FakeBench)
    out = perf.lockstep(None, 1.0, 2)
    assert calls[:2] == [("floor", perf.WARMUP_S), ("bench", perf.WARMUP_S)]
    assert [k for k, _ in calls[2:]] == ["floor", "bench", "bench", "floor", "virtual", "virtual"]
    assert out["floor"]["cpu_us_per_ms"] == pytest.approx(50.0)
    assert out["lockstep"]["cpu_us_per_ms"] == pytest.approx(80.0)
    assert out["floor_ratio_cpu"] == pytest.approx(1.6) and out["floor_ratio"] == pytest.approx(1.6)
