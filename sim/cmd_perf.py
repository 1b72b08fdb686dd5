"""holocart perf: measure this machine: lockstep speed, codec and plant cost, real-time loop timing.

- lockstep: the mecanum4 demo at 1 kHz with every frame through the bus, on the lockstep bus
  and, in the same invocation, on python-can's `virtual` bus (ratio of the two);
- codec: our DBC-compiled encode+decode per frame against cantools';
- bus: send+recv per frame, lockstep vs virtual;
- plant: one 4-wheel plant step (median, p99);
- real time: the whole robot paced to the wall clock at 1 kHz for --rt-seconds: missed deadlines,
  lateness p50/p99/p99.9 of the controller's loop, CPU share of the process; then the controller
  alone, as `holocart controller` runs it.
Goals (issue 6): lockstep >= 50x real time; real time <= 0.1 % missed deadlines, p99 <= 50 us.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "mecanum4.yaml"


def add_arguments(p) -> None:
    p.add_argument("--config", default=str(CONFIG), help="robot config (default configs/mecanum4.yaml)")
    p.add_argument("--sim-seconds", type=float, default=5.0, help="simulated seconds per lockstep run")
    p.add_argument("--repeat", type=int, default=3, help="lockstep runs per bus (the median is reported)")
    p.add_argument("--rt-seconds", type=float, default=10.0, help="length of the real-time run (0 skips it)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")


def machine() -> dict:
    return {"python": platform.python_version(), "machine": platform.machine(),
            "cpus": os.cpu_count(), "processor": _cpu_name(), "platform": platform.platform()}


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def lockstep(cfg, seconds: float, repeat: int) -> dict:
    from sim.bench import Bench
    from sim.scenario import demo

    out = {}
    for iface in ("lockstep", "virtual"):
        rtf = []
        for _ in range(repeat):
            r = Bench(cfg, demo(), duration_s=seconds, sim_interface=iface).run()
            rtf.append(r.real_time_factor)
        out[iface] = {"real_time_factor": statistics.median(rtf), "runs": rtf, "frames": len(r.frames)}
    out["ratio"] = out["lockstep"]["real_time_factor"] / out["virtual"]["real_time_factor"]
    return out


def realtime(cfg, seconds: float) -> dict:
    from sim.bench import Bench
    from sim.scenario import demo

    t0, c0 = time.perf_counter(), time.process_time()
    r = Bench(cfg, demo(), duration_s=seconds, realtime=True).run()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    c = r.scheduler_stats["tasks"]["controller"]
    ticks = c["ticks"] + c["skipped"]
    return {"seconds": seconds, "controller_rate_hz": cfg.controller.loop_rate_hz,
            "ticks": c["ticks"], "missed_deadlines": c["overruns"] + c["skipped"],
            "missed_pct": 100.0 * (c["overruns"] + c["skipped"]) / ticks if ticks else 0.0,
            "late_us_p50": c["late_us_p50"], "late_us_p99": c["late_us_p99"],
            "late_us_p999": c["late_us_p999"], "late_us_max": c["late_us_max"],
            "cpu_share_pct": 100.0 * cpu / wall if wall > 0 else 0.0,
            "all_tasks_overruns": r.overruns}


def controller_alone(cfg, seconds: float) -> dict:
    """The motion controller by itself in real time, as `holocart controller` runs it (virtual bus,
    no drivers: it stays INACTIVE and still runs its whole tick, sending zero setpoints)."""
    import can

    from firmware.clock import RealClock
    from firmware.controller import MotionController
    from firmware.scheduler import Scheduler

    bus = can.Bus(interface="virtual", channel="holocart-perf-controller")
    try:
        sched = Scheduler(RealClock())
        node = MotionController(cfg, bus)
        sched.add_node(node, 1.0 / cfg.controller.loop_rate_hz)
        t0, c0 = time.perf_counter(), time.process_time()
        sched.run_until(seconds)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        bus.shutdown()
    c = sched.stats()["tasks"]["controller"]
    ticks = c["ticks"] + c["skipped"]
    return {"seconds": seconds, "missed_deadlines": c["overruns"] + c["skipped"],
            "missed_pct": 100.0 * (c["overruns"] + c["skipped"]) / ticks if ticks else 0.0,
            "late_us_p50": c["late_us_p50"], "late_us_p99": c["late_us_p99"],
            "late_us_p999": c["late_us_p999"], "cpu_share_pct": 100.0 * cpu / wall if wall > 0 else 0.0}


def measure(args) -> dict:
    from bus.bench import bus_bench, codec_bench
    from firmware.config import load_robot
    from sim.plant_bench import bench_plant_step

    cfg = load_robot(args.config)
    res = {"machine": machine(), "config": cfg.name}
    res["lockstep"] = lockstep(cfg, args.sim_seconds, max(1, args.repeat))
    rows = codec_bench()
    res["codec"] = {"per_message": rows,
                    "ours_us_mean": statistics.mean(r["ours_us"] for r in rows),
                    "cantools_us_mean": statistics.mean(r["cantools_us"] for r in rows)}
    res["bus"] = bus_bench()
    res["plant"] = bench_plant_step(args.config, 20000)
    if args.rt_seconds > 0:
        res["realtime"] = realtime(cfg, args.rt_seconds)
        res["realtime_controller_alone"] = controller_alone(cfg, args.rt_seconds)
    g = res["goals"] = {"lockstep_50x": res["lockstep"]["lockstep"]["real_time_factor"] >= 50.0,
                        "codec_2us": res["codec"]["ours_us_mean"] <= 2.0,
                        "lockstep_bus_5us": res["bus"]["lockstep_new_payload_us"] <= 5.0,
                        "plant_30us": res["plant"]["median_us"] <= 30.0}
    if "realtime" in res:
        g["realtime_missed_0.1pct"] = res["realtime"]["missed_pct"] <= 0.1
        g["realtime_p99_50us"] = (res["realtime"]["late_us_p99"] or 0.0) <= 50.0
    return res


def format_results(r: dict) -> str:
    m = r["machine"]
    ok = lambda k: "yes" if r["goals"].get(k) else "NO"  # noqa: E731
    ls = r["lockstep"]
    lines = [f"machine: {m['processor']}, {m['cpus']} cpus, Python {m['python']}", "",
             f"{'measure':<46} {'value':>14}  {'goal':>10}  met",
             f"{'lockstep real-time factor (lockstep bus)':<46} {ls['lockstep']['real_time_factor']:>13.1f}x  "
             f"{'>= 50x':>10}  {ok('lockstep_50x')}",
             f"{'same run on python-can virtual':<46} {ls['virtual']['real_time_factor']:>13.1f}x",
             f"{'ratio lockstep / virtual':<46} {ls['ratio']:>13.2f}x",
             f"{'codec encode+decode, ours (mean of kinds)':<46} {r['codec']['ours_us_mean']:>11.2f} µs  "
             f"{'<= 2 µs':>10}  {ok('codec_2us')}",
             f"{'codec encode+decode, cantools':<46} {r['codec']['cantools_us_mean']:>11.2f} µs",
             f"{'bus send+recv, lockstep':<46} {r['bus']['lockstep_new_payload_us']:>11.2f} µs  "
             f"{'<= 5 µs':>10}  {ok('lockstep_bus_5us')}",
             f"{'bus send+recv, virtual':<46} {r['bus']['virtual_us']:>11.2f} µs",
             f"{'plant step, 4 wheels, median / p99':<46} {r['plant']['median_us']:>6.1f} / {r['plant']['p99_us']:>4.1f} µs"
             f"  {'<= 30 µs':>10}  {ok('plant_30us')}"]
    if "realtime" in r:
        rt = r["realtime"]
        lines += [f"{'real time ' + str(rt['seconds']) + ' s at ' + format(rt['controller_rate_hz'], 'g') + ' Hz: missed deadlines':<46} "
                  f"{rt['missed_deadlines']:>6} ({rt['missed_pct']:.3f} %)  {'<= 0.1 %':>10}  {ok('realtime_missed_0.1pct')}",
                  f"{'  controller lateness p50 / p99 / p99.9':<46} {rt['late_us_p50']:>5.1f} / {rt['late_us_p99']:.1f} / "
                  f"{rt['late_us_p999']:.1f} µs  {'p99 <= 50':>10}  {ok('realtime_p99_50us')}",
                  f"{'  CPU share of one core':<46} {rt['cpu_share_pct']:>12.1f} %"]
        a = r["realtime_controller_alone"]
        lines += [f"{'controller alone (as holocart controller): missed':<46} {a['missed_deadlines']:>6} "
                  f"({a['missed_pct']:.3f} %)",
                  f"{'  lateness p50 / p99 / p99.9':<46} {a['late_us_p50']:>5.1f} / {a['late_us_p99']:.1f} / "
                  f"{a['late_us_p999']:.1f} µs",
                  f"{'  CPU share of one core':<46} {a['cpu_share_pct']:>12.1f} %"]
    return "\n".join(lines)


def run(args) -> int:
    res = measure(args)
    print(json.dumps(res, indent=2, default=float) if args.json else format_results(res))
    return 0
