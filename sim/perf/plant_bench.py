"""Cost of one plant step, for `holocart perf` and the plant's performance budget.

`bench_plant_step(cfg_path, n)` times `Plant.step()` (all wheels, the configured substeps) one
step at a time while the robot drives: the wheels get currents that accelerate it along a
curve and it stays in grip (the common case), or, with `slipping=True`, currents far above
what the floor can carry so the friction solver's saturated path is timed.
"""

from __future__ import annotations

import math
import statistics
import time
from pathlib import Path

__all__ = ["bench_plant_step"]


def bench_plant_step(cfg_path: str | Path, n: int = 20000, *, substeps: int = 1,
                     warmup: int = 500, slipping: bool = False, seed: int = 0) -> dict:
    """Time n plant steps; returns median / p99 / mean in microseconds and context."""
    from holocart.firmware.config import load_robot
    from holocart.sim.plant.plant import Plant

    cfg = load_robot(cfg_path)
    plant = Plant(cfg, seed=seed, substeps=substeps)
    if slipping:
        plant.set_friction_override(0.05)
    ports = plant.ports
    k = len(ports)
    amps = [(0.8 if slipping else 0.35) * cfg.wheel_motor(i).current_limit_a
            * (1.0 if i % 2 == 0 else 0.7) for i in range(k)]
    for p, a in zip(ports, amps):
        p.set_current(a)
    step = plant.step
    for _ in range(warmup):
        step()
    clock = time.perf_counter_ns
    samples = [0] * n
    for j in range(n):
        if j % 1000 == 0:  # vary the command a little, as a controller would
            f = 0.5 + 0.5 * math.sin(j * 1e-3)
            for p, a in zip(ports, amps):
                p.set_current(a * f)
        t0 = clock()
        step()
        samples[j] = clock() - t0
    samples.sort()
    med = statistics.median(samples) / 1000.0
    p99 = samples[min(n - 1, int(0.99 * n))] / 1000.0
    mean = sum(samples) / n / 1000.0
    return {
        "config": str(cfg_path),
        "wheels": k,
        "substeps": substeps,
        "step_s": plant.step_s,
        "n": n,
        "slipping": slipping,
        "median_us": med,
        "p99_us": p99,
        "mean_us": mean,
        "realtime_factor": plant.step_s / (med * 1e-6),
    }


if __name__ == "__main__":  # python3 -m sim.plant_bench [config]
    import sys

    path = sys.argv[1] if len(sys.argv) > 1 else "configs/mecanum4.yaml"
    for slip in (False, True):
        r = bench_plant_step(path, 20000, slipping=slip)
        print(f"{r['config']}: {r['wheels']} wheels, slipping={slip}: median {r['median_us']:.1f} us, "
              f"p99 {r['p99_us']:.1f} us, {r['realtime_factor']:.0f}x real time")
