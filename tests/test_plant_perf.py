"""The plant's step benchmark (`holocart perf` reports it against the 30 us budget): what it
measures and reports. Whether this machine meets the budget is `holocart perf`'s verdict, not a
test's: the suite must pass on a machine busy with other work."""

from __future__ import annotations

from pathlib import Path

from holocart.sim.perf.plant_bench import bench_plant_step

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


def test_four_wheel_plant_step_benchmark_reports_its_percentiles():
    r = bench_plant_step(CONFIG_DIR / "mecanum4.yaml", 2000, warmup=200)
    assert r["wheels"] == 4 and r["substeps"] == 1 and r["n"] == 2000
    assert 0.0 < r["median_us"] <= r["p99_us"]
    assert r["realtime_factor"] == r["step_s"] / (r["median_us"] * 1e-6)


def test_bench_reports_the_slipping_path_too():
    r = bench_plant_step(CONFIG_DIR / "kiwi3.yaml", 1000, warmup=100, slipping=True)
    assert r["slipping"] and r["wheels"] == 3
    assert r["realtime_factor"] == r["step_s"] / (r["median_us"] * 1e-6)
