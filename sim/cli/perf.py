"""holocart perf: measure this machine: lockstep speed, codec and plant cost, real-time loop timing.

- lockstep: the mecanum4 demo at 1 kHz with every frame through the bus, on the lockstep bus,
  beside the floor (sim.perf.floor: the same robot's work, frames and bus written as the plainest
  loop CPython allows), both warmed up first, in interleaved pairs (each pair in the other order
  than the one before), their ratio on wall time (median of the pairs) and
  on this thread's CPU time (best run against best run; the goal is judged on it: other work on a
  shared machine inflates it least);
  then on python-can's `virtual` bus;
- scaling: CPU µs per simulated ms of bench and floor for kiwi3 / mecanum4 / hex6 at 250 / 500 /
  1000 Hz (--scale-seconds);
- codec: our DBC-compiled encode+decode per frame against cantools';
- bus: send+recv per frame, lockstep vs virtual;
- plant: one 4-wheel plant step (median, p99);
- real time: the whole robot paced to the wall clock at 1 kHz for --rt-seconds, on the lockstep
  bus as `holocart run --realtime` runs it: missed deadlines,
  lateness p50/p99/p99.9 of the controller's loop, CPU share of the process; then the controller
  alone, as `holocart controller` runs it; then the machine's floor: the same clock and scheduler
  with an empty task (what cyclictest measures), so a figure can be read against what this
  machine allows at all. All three under the same host policy (firmware.realtime, the same
  options as the node commands): by default `run --realtime`'s, SCHED_FIFO 50 where granted on
  the last CPU with memory locked and the CPUs' idle latency held at 0, sleeping to 100 us before
  each deadline and spinning the rest (measured in the README against polling, the normal
  scheduler and the idle states as they are).
  A shared or virtual machine stalls in bursts, so the three run in --rt-rounds interleaved
  rounds; each figure is the median round, and every round's misses are listed.
Goals: lockstep within 1.3x of the floor (and >= 20x real time); real time <= 0.1 % missed
deadlines, p99 <= 50 us, <= 35 % of a core.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any

from holocart.firmware.config import load_robot
from holocart.firmware.errors import UsageError
from holocart.sim.cli import rt_args

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "mecanum4.yaml"


def add_arguments(p) -> None:
    p.add_argument("--config", default=str(CONFIG), help="robot config (default configs/mecanum4.yaml)")
    p.add_argument("--sim-seconds", type=float, default=5.0, help="simulated seconds per lockstep run")
    p.add_argument("--repeat", type=int, default=3, help="lockstep runs per bus (the median is reported)")
    p.add_argument("--rt-seconds", type=float, default=10.0, help="length of each real-time run (0 skips them)")
    p.add_argument("--rt-rounds", type=int, default=3, help="interleaved rounds of the real-time runs (median reported)")
    p.add_argument("--scale-seconds", type=float, default=1.0,
                   help="simulated seconds per cell of the scaling table (0 skips it)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    rt_args.add_arguments(p, priority_default=rt_args.ROBOT_PRIORITY, lock_default=True, stall_option=False,
                          spin_default_us=rt_args.ROBOT_SPIN_US, last_cpu_default=True,
                          cpu_latency_default_us=rt_args.ROBOT_CPU_LATENCY_US,
                          cpu_help=" (default: the last CPU this process may use)")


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


#: simulated seconds of the unmeasured runs of bench and floor before a measurement: the first
#: second or so of a process's first runs pays for first calls, cold caches and fresh memory (the
#: floor measured 83, 69, then 61 µs per simulated ms), which would make whichever runs first look
#: slow, and a single pair's ratio meaningless
WARMUP_S = 1.0


def _warm_up(cfg) -> None:
    from holocart.sim.bench.bench import Bench
    from holocart.sim.bench.scenario import demo
    from holocart.sim.perf.floor import run_floor

    run_floor(cfg, WARMUP_S)
    Bench(cfg, demo(), duration_s=WARMUP_S).run()


def lockstep(cfg, seconds: float, repeat: int) -> dict:
    """The bench's lockstep run beside the floor (sim.perf.floor: the same robot's work as one
    plain loop), after a warm-up of both, in interleaved pairs so both see the same machine (each
    pair in the other order than the one before); then the bench on python-can's `virtual` bus.
    The ratio floor / bench is the median of the pairs' ratios."""
    from holocart.sim.bench.bench import Bench
    from holocart.sim.bench.scenario import demo
    from holocart.sim.perf.floor import run_floor

    runs: dict[str, list[float]] = {"lockstep": [], "floor": [], "virtual": []}
    cpu: dict[str, list[float]] = {"lockstep": [], "floor": []}   # CPU µs of this thread per simulated ms
    frames: dict[str, int] = {}

    def floor() -> None:
        f = run_floor(cfg, seconds)
        cpu["floor"].append(f["cpu_s"] * 1e3 / seconds)
        runs["floor"].append(f["real_time_factor"])
        frames["floor"] = f["frames"]

    def bench() -> None:
        r = Bench(cfg, demo(), duration_s=seconds).run()
        cpu["lockstep"].append(r.cpu_s * 1e3 / seconds)
        runs["lockstep"].append(r.real_time_factor)
        frames["lockstep"] = len(r.wire)

    _warm_up(cfg)
    for i in range(repeat):
        for run in ((floor, bench) if i % 2 == 0 else (bench, floor)):
            run()
    for _ in range(repeat):
        r = Bench(cfg, demo(), duration_s=seconds, sim_interface="virtual").run()
        runs["virtual"].append(r.real_time_factor)
        frames["virtual"] = len(r.wire)
    out: dict[str, Any] = {k: {"real_time_factor": statistics.median(v), "runs": v, "frames": frames[k]}
                           for k, v in runs.items()}
    for k, v in cpu.items():   # the best run: other jobs only ever add to a run's time
        out[k]["cpu_us_per_ms"] = min(v)
        out[k]["cpu_runs"] = v
    pairs = [f / b for f, b in zip(runs["floor"], runs["lockstep"])]
    out["floor_ratio"] = statistics.median(pairs)
    out["floor_ratio_runs"] = pairs
    # the same ratio on CPU time, best run against best run: what other work on a shared machine
    # inflates least
    out["floor_ratio_cpu"] = min(cpu["lockstep"]) / min(cpu["floor"])
    out["ratio"] = out["lockstep"]["real_time_factor"] / out["virtual"]["real_time_factor"]
    return out


SCALE_ROBOTS = ("kiwi3", "mecanum4", "hex6")
SCALE_RATES_HZ = (250, 500, 1000)


def scaling(seconds: float) -> list[dict]:
    """Cost per simulated ms of the lockstep demo, bench and floor, by wheel count (kiwi3,
    mecanum4, hex6) and loop rate (controller and drivers both at 250, 500, 1000 Hz): the CPU
    time of this thread over each loop, which other load on the machine inflates less than wall
    time."""
    from holocart.sim.bench.bench import Bench
    from holocart.sim.bench.scenario import demo
    from holocart.sim.perf.floor import run_floor

    rows = []
    _warm_up(load_robot(CONFIG))
    for robot in SCALE_ROBOTS:
        for hz in SCALE_RATES_HZ:
            cfg = load_robot(CONFIG.with_name(f"{robot}.yaml"),
                             [f"controller.loop_rate_hz={hz}", f"drivers.loop_rate_hz={hz}"])
            f = run_floor(cfg, seconds)
            r = Bench(cfg, demo(), duration_s=seconds).run()
            ms = seconds * 1e3
            rows.append({"robot": robot, "wheels": len(cfg.wheels), "rate_hz": hz,
                         "bench_us_per_ms": r.cpu_s * 1e6 / ms, "floor_us_per_ms": f["cpu_s"] * 1e6 / ms})
    return rows


def _loop_figures(stats: dict, seconds: float, wall: float, cpu: float) -> dict:
    ticks = stats["ticks"] + stats["skipped"]
    missed = stats["overruns"] + stats["skipped"]
    return {"seconds": seconds, "ticks": stats["ticks"], "missed_deadlines": missed,
            "missed_pct": 100.0 * missed / ticks if ticks else 0.0,
            "late_us_p50": stats["late_us_p50"], "late_us_p99": stats["late_us_p99"],
            "late_us_p999": stats["late_us_p999"], "late_us_max": stats["late_us_max"],
            "cpu_share_pct": 100.0 * cpu / wall if wall > 0 else 0.0}


def realtime(cfg, seconds: float, rt, spin_s) -> dict:
    """The whole robot on the wall clock (the bench applies the host policy `rt` itself)."""
    from holocart.sim.bench.bench import Bench
    from holocart.sim.bench.scenario import demo

    t0, c0 = time.perf_counter(), time.process_time()
    r = Bench(cfg, demo(), duration_s=seconds, realtime=True, rt=rt, spin_s=spin_s).run()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    out = _loop_figures(r.scheduler_stats["tasks"]["controller"], seconds, wall, cpu)
    out.update(controller_rate_hz=cfg.controller.loop_rate_hz, all_tasks_overruns=r.overruns,
               policy=r.realtime_policy)
    return out


def _alone(seconds: float, rt, spin_s, add_task) -> dict:
    """One task on a real-time scheduler under the host policy: its loop figures."""
    from holocart.firmware.runtime.clock import RealClock
    from holocart.firmware.runtime.realtime import policy
    from holocart.firmware.runtime.scheduler import Scheduler

    with policy(rt) as granted:
        sched = Scheduler(RealClock() if spin_s is None else RealClock(spin_s=spin_s))
        name = add_task(sched)
        t0, c0 = time.perf_counter(), time.process_time()
        sched.run_for(seconds)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    out = _loop_figures(sched.stats()["tasks"][name], seconds, wall, cpu)
    out["policy"] = granted.as_dict()
    return out


def controller_alone(cfg, seconds: float, rt, spin_s) -> dict:
    """The motion controller by itself in real time, as `holocart controller` runs it (virtual bus,
    no drivers: it stays INACTIVE and still runs its whole tick, sending zero setpoints)."""
    import can

    from holocart.firmware.controller.node import MotionController

    bus = can.Bus(interface="virtual", channel="holocart-perf-controller")
    try:
        def add(sched):
            sched.add_node(MotionController(cfg, bus), 1.0 / cfg.controller.loop_rate_hz)
            return "controller"
        return _alone(seconds, rt, spin_s, add)
    finally:
        bus.shutdown()


def machine_floor(cfg, seconds: float, rt, spin_s) -> dict:
    """An empty task at the controller's rate: the lateness and misses of the clock alone."""
    def add(sched):
        sched.add("empty", 1.0 / cfg.controller.loop_rate_hz, lambda now: None)
        return "empty"
    return _alone(seconds, rt, spin_s, add)


def measure(args) -> dict:
    from holocart.sim.perf.bus_bench import bus_bench, codec_bench
    from holocart.sim.perf.plant_bench import bench_plant_step

    cfg = load_robot(args.config)
    rt, spin = rt_args.options(args), rt_args.spin_s(args)  # bad options fail before measuring
    if args.rt_rounds < 1:
        raise UsageError(f"--rt-rounds: must be >= 1, got {args.rt_rounds}")
    if args.repeat < 1:
        raise UsageError(f"--repeat: must be >= 1, got {args.repeat}")
    rt_args.check_seconds(args.sim_seconds, "--sim-seconds", most=3600.0)
    rt_args.check_seconds(args.rt_seconds, "--rt-seconds", zero=True, most=3600.0)
    rt_args.check_seconds(args.scale_seconds, "--scale-seconds", zero=True, most=3600.0)
    res: dict[str, Any] = {"machine": machine(), "config": cfg.name}
    res["lockstep"] = lockstep(cfg, args.sim_seconds, max(1, args.repeat))
    rows = codec_bench()
    res["codec"] = {"per_message": rows,
                    "ours_us_mean": statistics.mean(r["ours_us"] for r in rows),
                    "cantools_us_mean": statistics.mean(r["cantools_us"] for r in rows)}
    res["bus"] = bus_bench()
    res["plant"] = bench_plant_step(args.config, 20000)
    if args.scale_seconds > 0:
        res["scaling"] = scaling(args.scale_seconds)
    if args.rt_seconds > 0:
        rounds = [{"realtime": realtime(cfg, args.rt_seconds, dataclasses.replace(rt, collect=False), spin),
                   "realtime_controller_alone": controller_alone(cfg, args.rt_seconds, rt, spin),
                   "realtime_machine_floor": machine_floor(cfg, args.rt_seconds, rt, spin)}
                  for _ in range(args.rt_rounds)]
        for key in rounds[0]:  # the median round of each kind, by missed deadlines
            runs = sorted((r[key] for r in rounds), key=lambda f: f["missed_pct"])
            res[key] = runs[(len(runs) - 1) // 2]
        res["realtime_rounds"] = [{k: r[k]["missed_pct"] for k in r} for r in rounds]
    g = res["goals"] = {"lockstep_floor_1.3": res["lockstep"]["floor_ratio_cpu"] <= 1.3,
                        "lockstep_20x": res["lockstep"]["lockstep"]["real_time_factor"] >= 20.0,
                        "codec_2us": res["codec"]["ours_us_mean"] <= 2.0,
                        "lockstep_bus_5us": res["bus"]["lockstep_new_payload_us"] <= 5.0,
                        "plant_30us": res["plant"]["median_us"] <= 30.0}
    if "realtime" in res:
        g["realtime_missed_0.1pct"] = res["realtime"]["missed_pct"] <= 0.1
        g["realtime_p99_50us"] = (res["realtime"]["late_us_p99"] or 0.0) <= 50.0
        g["realtime_cpu_35pct"] = res["realtime"]["cpu_share_pct"] <= 35.0
    return res


def format_results(r: dict) -> str:
    m = r["machine"]
    ok = lambda k: "yes" if r["goals"].get(k) else "NO"  # noqa: E731
    ls = r["lockstep"]
    lines = [f"machine: {m['processor']}, {m['cpus']} cpus, Python {m['python']}", "",
             f"{'measure':<46} {'value':>14}  {'goal':>10}  met",
             f"{'lockstep real-time factor (lockstep bus)':<46} {ls['lockstep']['real_time_factor']:>13.1f}x  "
             f"{'>= 20x':>10}  {ok('lockstep_20x')}",
             f"{'the floor (same work as one plain loop)':<46} {ls['floor']['real_time_factor']:>13.1f}x",
             f"{'ratio floor / lockstep, wall (median of pairs)':<46} {ls['floor_ratio']:>13.2f}x",
             f"{'  on CPU, best runs: ' + format(ls['lockstep']['cpu_us_per_ms'], '.0f') + ' / ' + format(ls['floor']['cpu_us_per_ms'], '.0f') + ' µs per sim. ms':<46} "
             f"{ls['floor_ratio_cpu']:>13.2f}x  {'<= 1.3x':>10}  {ok('lockstep_floor_1.3')}",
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
    if "scaling" in r:
        rates = sorted({row["rate_hz"] for row in r["scaling"]})
        lines += ["", "CPU µs per simulated ms, lockstep demo (floor in brackets), by loop rate:",
                  f"{'robot':<20}" + "".join(f"{format(hz, 'g') + ' Hz':>14}" for hz in rates)]
        for robot in dict.fromkeys(row["robot"] for row in r["scaling"]):
            cells = {row["rate_hz"]: row for row in r["scaling"] if row["robot"] == robot}
            wheels = next(iter(cells.values()))["wheels"]
            lines.append(f"{robot + ' (' + str(wheels) + ' wheels)':<20}" + "".join(
                f"{cells[hz]['bench_us_per_ms']:.0f} ({cells[hz]['floor_us_per_ms']:.0f})".rjust(14)
                for hz in rates))
        lines.append("")
    if "realtime" in r:
        rt = r["realtime"]
        lines += [f"{'real time ' + str(rt['seconds']) + ' s at ' + format(rt['controller_rate_hz'], 'g') + ' Hz: missed deadlines':<46} "
                  f"{rt['missed_deadlines']:>6} ({rt['missed_pct']:.3f} %)  {'<= 0.1 %':>10}  {ok('realtime_missed_0.1pct')}",
                  f"{'  controller lateness p50 / p99 / p99.9':<46} {rt['late_us_p50']:>5.1f} / {rt['late_us_p99']:.1f} / "
                  f"{rt['late_us_p999']:.1f} µs  {'p99 <= 50':>10}  {ok('realtime_p99_50us')}",
                  f"{'  CPU share of one core':<46} {rt['cpu_share_pct']:>12.1f} %  {'<= 35 %':>10}  "
                  f"{ok('realtime_cpu_35pct')}"]
        for key, title in (("realtime_controller_alone", "controller alone (as holocart controller)"),
                           ("realtime_machine_floor", "machine floor (empty task, same clock)")):
            a = r[key]
            lines += [f"{title + ': missed':<46} {a['missed_deadlines']:>6} ({a['missed_pct']:.3f} %)",
                      f"{'  lateness p50 / p99 / p99.9':<46} {a['late_us_p50']:>5.1f} / {a['late_us_p99']:.1f} / "
                      f"{a['late_us_p999']:.1f} µs",
                      f"{'  CPU share of one core':<46} {a['cpu_share_pct']:>12.1f} %"]
        per = r["realtime_rounds"]
        lines.append("missed % per round (robot / controller alone / floor): "
                     + "; ".join(f"{x['realtime']:.3f} / {x['realtime_controller_alone']:.3f} / "
                                 f"{x['realtime_machine_floor']:.3f}" for x in per))
        pol = rt.get("policy") or {}
        lines.append(f"host policy: {_describe(pol)}")
        lines += [f"  warning: {w}" for w in pol.get("warnings", [])]
    return "\n".join(lines)


def _describe(pol: dict) -> str:
    from holocart.firmware.runtime.realtime import Applied

    if not pol:
        return "?"
    return Applied(**{**pol, "cpus": tuple(pol["cpus"])}).describe()


def run(args) -> int:
    res = measure(args)
    print(json.dumps(res, indent=2, default=float) if args.json else format_results(res))
    return 0
