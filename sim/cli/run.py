"""holocart run CONFIG: the whole robot (controller, drivers, plant) on one bus, running a scenario.

Lockstep by default (simulated clock, lockstep bus, deterministic, faster than real time);
--realtime paces the same run to the wall clock: on the lockstep bus (its wire model on the wall
clock) unless --bus names another, under the robot's host policy (rt_args: SCHED_FIFO 50 where
granted, the last CPU, memory locked, a 100 us spin).
Without --scenario it runs the built-in demo. Writes the bus log (candump format; .asc/.blf/.trc/
.csv by --log-name extension), telemetry.csv, summary.json and report.png into --out (default
runs/<timestamp>/); every output is checked before the run starts. The bus log carries the
bus's channel name and absolute times: the run's t = 0 is --log-epoch (lockstep default
2000-01-01T00:00:00Z, so equal seeds give equal logs; real time: the wall clock).
Exit 0 when every expectation passes, 1 when one fails, 2 on a bad file or argument.
"""

from __future__ import annotations

import copy
import csv
import datetime as _dt
import json
import os
import sys
import time
from pathlib import Path

import can
import numpy as np

from holocart.bus.lockstep import message
from holocart.firmware.config import load_robot
from holocart.firmware.errors import UsageError
from holocart.firmware.runtime.clock import DEFAULT_SPIN_S, RealClock
from holocart.sim.bench import metrics
from holocart.sim.bench.progress import RunProgress
from holocart.sim.bench.scenario import demo, load_scenario, resolved_roles
from holocart.sim.cli import rt_args


def add_arguments(p) -> None:
    p.add_argument("config", help="robot YAML file, e.g. configs/mecanum4.yaml")
    p.add_argument("--scenario", help="scenario YAML (default: the built-in demo)")
    p.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                   help="override a config field, e.g. --set controller.loop_rate_hz=500 (repeatable)")
    p.add_argument("--realtime", action="store_true", help="pace to the wall clock on a real-time bus")
    p.add_argument("--bus", help="with --realtime: the bus (default: the lockstep bus on the wall clock), e.g. "
                                 "socketcan:vcan0 or virtual:demo (a lockstep run always uses its own simulated bus)")
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: the scenario's length)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random choice (faults, noise)")
    p.add_argument("--out", help="output folder (default runs/<timestamp>/)")
    p.add_argument("--log-name", default="bus.log",
                   help="bus log file name inside --out: " + ", ".join(LOG_FORMATS) + " (default bus.log)")
    p.add_argument("--log-epoch", metavar="TIME",
                   help="absolute time of the run's t = 0 in the bus log: Unix seconds, ISO 8601 "
                        "(2024-05-01T12:00:00Z) or 'now' (default: 2000-01-01T00:00:00Z in lockstep, "
                        "the wall clock in real time)")
    p.add_argument("--no-plot", action="store_true", help="skip report.png")
    p.add_argument("--telemetry-hz", type=float, metavar="HZ",
                   help="sample the telemetry at HZ, the controller's rate divided by a whole number "
                        "(default: every controller tick); the bus log does not change")
    rt_args.add_arguments(p, priority_default=rt_args.ROBOT_PRIORITY, lock_default=True,
                          spin_default_us=rt_args.ROBOT_SPIN_US, last_cpu_default=True,
                          cpu_latency_default_us=rt_args.ROBOT_CPU_LATENCY_US,
                          cpu_help=" (default with --realtime: the last CPU this process may use)")


#: bus log formats (python-can's writers) by --log-name extension
LOG_FORMATS = {".log": "candump -L", ".asc": "Vector ASC", ".blf": "Vector BLF", ".trc": "PEAK TRC",
               ".csv": "python-can CSV"}
OUTPUTS = ("telemetry.csv", "summary.json", "report.png")
#: t = 0 of a lockstep run in its bus log: a fixed, plausible date (candump's tools treat 0 s as
#: "no time yet": log2asc repeated its header for every frame of 1970's first second)
DEFAULT_LOG_EPOCH = 946_684_800.0   # 2000-01-01T00:00:00Z
_LATEST_EPOCH = 4_102_444_800.0      # 2100-01-01T00:00:00Z


def check_log_name(name: str) -> str:
    """A plain file name with a known extension, written inside --out (never a path)."""
    bad = ("" if name and name == os.path.basename(name) and "/" not in name and "\\" not in name
           and not name.startswith(".") and name.isprintable() else "a plain file name (no folder)")
    if not bad and Path(name).suffix.lower() not in LOG_FORMATS:
        bad = f"a file name ending in {', '.join(LOG_FORMATS)}"
    if not bad and name in OUTPUTS:
        bad = f"a name other than the run's {', '.join(OUTPUTS)}"
    if bad:
        raise UsageError(f"--log-name: must be {bad}, got {name!r}")
    return name


def parse_log_epoch(text: str | None, realtime: bool) -> float | None:
    """--log-epoch in Unix seconds; None: the default of the mode (real time: the wall clock)."""
    if text is None:
        return None if realtime else DEFAULT_LOG_EPOCH
    t = text.strip()
    if t.lower() == "now":
        return time.time()
    try:
        value = float(t)
    except ValueError:
        try:
            d = _dt.datetime.fromisoformat(t)
        except ValueError:
            raise UsageError(f"--log-epoch: expected Unix seconds, an ISO 8601 time such as "
                              f"2024-05-01T12:00:00Z, or 'now', got {text!r}") from None
        if d.tzinfo is None:
            d = d.replace(tzinfo=_dt.timezone.utc)
        value = d.timestamp()
    if not (1.0 <= value < _LATEST_EPOCH):
        raise UsageError(f"--log-epoch: must be after 1970-01-01T00:00:01Z and before 2100, got {text!r}")
    return value


def prepare_out(out: Path, names) -> None:
    """Create --out and check that every output can be written there, before any work."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise UsageError(f"--out {out}: exists and is not a folder") from None
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot create: {exc.strerror or exc}") from None
    if not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    if not os.access(out, os.W_OK | os.X_OK):
        raise UsageError(f"--out {out}: not writable")
    for name in names:
        f = out / name
        if f.is_symlink():
            raise UsageError(f"--out: {f} is a symbolic link: holocart writes plain files inside --out only")
        if f.exists() and not f.is_file():
            raise UsageError(f"--out: {f} exists and is not a file")
        if f.exists() and not os.access(f, os.W_OK):
            raise UsageError(f"--out: {f} is not writable")


def log_messages(frames, channel: str, epoch: float | None, wall_start: float | None):
    """The frames as they go into the bus log: on `channel`, at epoch + the run time.

    Lockstep frames carry simulated time from 0; in real time an interface stamps frames with
    the wall clock (virtual, socketcan) or with the run time (lockstep on the wall clock):
    `wall_start` (the wall clock at t = 0) tells which is which. `frames` are the run's wire
    (`RunResult.wire`: lockstep frame tuples, each made into a new Message here, or received
    Messages, copied: they are shared and read-only).
    """
    for f in frames:
        out = message(f, channel) if isinstance(f, tuple) else copy.copy(f)
        t = out.timestamp
        if wall_start is not None:
            if t > 1e8:        # stamped by the interface with the wall clock
                t -= wall_start
            base = wall_start if epoch is None else epoch
        else:
            base = 0.0 if epoch is None else epoch
        out.timestamp = base + t
        out.channel = channel
        yield out


def _fmt3(v) -> str:
    return "(" + ", ".join(f"{x:+.2f}" for x in v) + ")"


def summary_table(summary: dict) -> str:
    rows = [f"{'phase':<14} {'frame':<5} {'commanded':>22} {'achieved':>22} {'twist err':>9} "
            f"{'pose err m':>10} {'odom err m':>10} {'sat':>4}"]
    for r in summary["phases"]:
        # a phase the end of the run cut short before it settled: its tracking is not judged
        tracked = (f"{_fmt3(r['achieved']):>22} {r['twist_error']:>9.4f}" if r.get("settled", True)
                   else f"{'not settled':>22} {'-':>9}")
        rows.append(f"{r['phase']:<14} {r['frame']:<5} {_fmt3(r['commanded']):>22} {tracked} "
                    f"{r['pose_error_m']:>10.3f} {r['odometry_error_m']:>10.3f} {r['saturation_events']:>4}")
    s = summary
    lat = s.get("loop", {})
    rows.append("")
    rows.append(f"bus load mean {s['bus_load_mean']:.1f} %, peak {s['bus_load_peak']:.1f} % "
                f"({s['frames']} frames at {s['bitrate']} bit/s)")
    if lat.get("task") == "lockstep":   # the whole robot's slot, in simulated time
        what = f"the robot's {1e3 * (lat.get('period_s') or 0):g} ms slot (every node and the plant)"
    else:
        what = "controller tick"
    rows.append(f"loop: {s['overruns']} overruns; {what} {lat.get('exec_us_mean') or 0:.1f} µs mean, "
                f"lateness p50 {lat.get('late_us_p50') or 0:.1f} µs, p99 {lat.get('late_us_p99') or 0:.1f} µs "
                f"({'wall clock' if s['mode'] == 'real time' else 'simulated: always 0'}); "
                f"real-time factor {s['real_time_factor']:.1f}×")
    rows.append(f"final controller state {s['final_state']}; rejected frames {s['rejected_frames']}")
    for e in s["expectations"]["checks"]:
        mark = "NOT JUDGED" if not e.get("judged", True) else "PASS" if e["passed"] else "FAIL"
        rows.append(f"  [{mark}] {e['name']}: {e['detail']}")
    ex = s["expectations"]
    rows.append("expectations: " + ("all passed" if ex["passed"] else "FAILED")
                + (f" ({ex['not_judged']} not judged: beyond this run)" if ex.get("not_judged") else ""))
    return "\n".join(rows)


def build_summary(cfg, scenario, result, args_seed: int, mode: str) -> dict:
    from holocart.bus.codec import protocol

    tel = result.telemetry
    phases = metrics.phase_table(tel, scenario, result.start_pose)
    state_names = protocol().choices("ControllerState", "state")
    checks = []
    for i, e in enumerate(scenario.expect):
        why = scenario.not_judged(i, result.sim_s)
        if why is None:
            c = metrics.check(e, tel, scenario, result.event_times, result.start_pose, state_names, result.event_slots)
            c.setdefault("judged", True)   # (False: the run's end left it nothing to judge)
            checks.append(c)
        else:  # beyond a run cut short by --duration: said, not silently judged at the end
            checks.append({"name": e.name or e.kind, "kind": e.kind, "passed": None, "judged": False,
                           "detail": why})
    judged = [c for c in checks if c["judged"]]
    # every expectation beyond the run: nothing was checked, so the run cannot pass
    passed = all(c["passed"] for c in judged) and (bool(judged) or not checks)
    # the controller's own task in real time; in lockstep the robot is one cyclic task (bench
    # _schedule): its slot (plant, drivers, controller, host, telemetry) is what the host spends
    tasks = result.scheduler_stats.get("tasks", {})
    loop_task = "controller" if "controller" in tasks else "lockstep" if "lockstep" in tasks else None
    ctrl_stats = tasks.get(loop_task, {}) if loop_task else {}
    bits_mean = 100.0 * result.bus_bits / (cfg.bus.bitrate * result.sim_s) if result.sim_s > 0 else 0.0
    rejected = sum(sum(n["rejected"].values()) for n in result.nodes.values())
    return {
        "robot": cfg.name,
        "scenario": scenario.name,
        "mode": mode,
        "seed": args_seed,
        "duration_s": result.sim_s,
        "wall_s": result.wall_s,
        "real_time_factor": result.real_time_factor,
        "bitrate": cfg.bus.bitrate,
        "frames": len(result.wire),
        "bus_load_mean": bits_mean,
        "bus_load_peak": result.bus_load_peak_pct,
        "overruns": result.overruns,
        "realtime_policy": result.realtime_policy,
        "loop": {"task": loop_task,
                 **{k: ctrl_stats.get(k) for k in ("period_s", "ticks", "overruns", "skipped", "late_us_p50",
                                                   "late_us_p99", "late_us_p999", "late_us_max", "exec_us_mean",
                                                   "exec_us_max")}},
        "final_state": state_names.get(int(tel["state"][-1]), "?") if len(tel["t"]) else "?",
        "rejected_frames": rejected,
        "nodes": result.nodes,
        "phases": phases,
        "expectations": {"passed": passed, "checks": checks, "not_judged": len(checks) - len(judged)},
    }


def write_outputs(out: Path, cfg, scenario, result, summary: dict, log_name: str, plot: bool,
                  channel: str | None = None, epoch: float | None = DEFAULT_LOG_EPOCH,
                  wall_start: float | None = None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    channel = "".join(c if c.isprintable() and not c.isspace() else "_" for c in str(channel or cfg.bus.channel))
    with can.Logger(str(out / log_name)) as logger:
        for msg in log_messages(result.wire, channel, epoch, wall_start):
            logger.on_message_received(msg)
    tel = result.telemetry
    names = [w.name for w in cfg.wheels]
    write_telemetry_csv(out / "telemetry.csv", tel, names)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    if plot and len(tel["t"]):
        from holocart.sim.bench.report import draw

        draw(path=out / "report.png", **report_inputs(cfg, scenario, result, summary))


def write_telemetry_csv(path: Path, tel: dict, names: list[str]) -> None:
    """telemetry.csv: a header, then one row per sample, every value as %.9g; the columns as one
    table, written a row string at a time (not a value at a time)."""
    scalar = [k for k, v in tel.items() if v.ndim == 1]
    vector = [k for k, v in tel.items() if v.ndim == 2]
    header = scalar + [f"{k}.{n}" for k in vector for n in names]
    rows = len(tel["t"])
    table = np.empty((rows, len(header)))
    for j, k in enumerate(scalar):
        table[:, j] = tel[k]
    j = len(scalar)
    for k in vector:
        table[:, j:j + len(names)] = tel[k]
        j += len(names)
    line = ",".join(["%.9g"] * len(header)) + "\r\n"   # (the csv module's line ending)
    with open(path, "w", newline="") as f:
        csv.writer(f).writerow(header)
        f.writelines([line % tuple(r) for r in table.tolist()])


def report_inputs(cfg, scenario, result, summary: dict) -> dict:
    """What sim.report draws for this run (keyword arguments of `figure` / `draw`)."""
    from holocart.bus.codec import protocol
    from holocart.sim.bench.report import events_for_report

    tel = result.telemetry
    names = [w.name for w in cfg.wheels]
    tx, ty, _ = metrics.truth_in_odom_frame(tel, result.start_pose)
    events = [e for e in events_for_report(scenario, cfg, result.event_slots) if e["t"] <= result.sim_s]
    return {"tel": dict(tel, odometry_error_m=metrics.odometry_error(tel, result.start_pose)),
            "phases": summary["phases"], "wheel_names": names,
            "title": f"{cfg.name} — {scenario.name} ({summary['mode']})", "odom_truth": (tx, ty),
            "events": events, "state_names": protocol().choices("ControllerState", "state")}


def _warn(line: str) -> None:
    print(f"holocart run: warning: {line}", file=sys.stderr, flush=True)


def _beyond_duration(scenario, end_s: float) -> str | None:
    """One line naming what a shorter --duration leaves out, or None."""
    evs = scenario.events_after(end_s)
    exps = [i for i in range(len(scenario.expect)) if scenario.not_judged(i, end_s) is not None]
    if not evs and not exps:
        return None
    parts = []
    if evs:
        parts.append("never plays " + ", ".join(f"events[{i}] ({scenario.events[i].do} at "
                                                f"{scenario.events[i].at_s:g} s)" for i in evs))
    if exps:
        parts.append("does not judge " + ", ".join(f"expect[{i}] ({scenario.expect[i].name or scenario.expect[i].kind})"
                                                   for i in exps))
    return f"--duration {end_s:g} s ends before the scenario ({scenario.duration_s:g} s): " + "; ".join(parts)


def run(args) -> int:
    from holocart.bus.factory import resolve_bus
    from holocart.sim.bench.bench import Bench

    cfg = load_robot(args.config, args.set)
    warnings: list[str] = []
    scenario = load_scenario(args.scenario, cfg, warnings) if args.scenario else demo()
    # every argument is checked before anything is opened or run
    rt_args.check_seconds(args.duration, "--duration")
    if args.telemetry_hz is not None:
        from holocart.sim.bench.bench import telemetry_every
        try:
            telemetry_every(cfg.controller.loop_rate_hz, args.telemetry_hz)
        except ValueError as exc:
            raise UsageError(f"--telemetry-hz: {exc}") from None
    if args.bus is not None and not args.realtime:
        raise UsageError(f"--bus {args.bus}: only with --realtime (a lockstep run uses its own simulated bus)")
    channel = cfg.bus.channel
    if args.realtime and args.bus is not None:
        channel = resolve_bus(cfg.bus, args.bus).channel or channel
    log_name = check_log_name(args.log_name)
    epoch = parse_log_epoch(args.log_epoch, args.realtime)
    spin = rt_args.spin_s(args)
    rt = rt_args.options(args, collect=False)
    gap = rt_args.max_gap_s(args, None)
    clock = None
    if args.realtime and gap is not None:   # the whole robot pauses over host stalls
        clock = RealClock(DEFAULT_SPIN_S if spin is None else spin, max_gap_s=gap)
    out = Path(args.out) if args.out else Path("runs") / _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    prepare_out(out, (log_name, *OUTPUTS))
    bench = Bench(cfg, scenario, realtime=args.realtime, bus_spec=args.bus, seed=args.seed,
                  duration_s=args.duration, spin_s=spin, rt=rt, clock=clock, telemetry_hz=args.telemetry_hz)
    mode = "real time" if args.realtime else "lockstep"
    print(f"holocart run: {cfg.name}, scenario {scenario.name}, {bench.duration_s:g} s, {mode}"
          + (f" on {args.bus or 'lockstep'}" if args.realtime else ""), flush=True)
    wall_start = time.time() if args.realtime else None
    roles = resolved_roles(scenario, cfg)
    if roles:
        print(f"wheels by role on {cfg.name}: " + "; ".join(roles), flush=True)
    for w in warnings:
        _warn(w)
    cut = _beyond_duration(scenario, bench.duration_s)
    if cut:
        _warn(cut)
    progress = RunProgress.for_stream(sys.stderr, [(p.name, a, b) for p, a, b in scenario.phase_times()])
    try:
        result = bench.run(progress=progress)
    except BaseException:
        if progress is not None:
            progress.close()
        raise
    if progress is not None:
        progress.close(bench.duration_s, bench.duration_s)
    summary = build_summary(cfg, scenario, result, args.seed, mode)
    summary["bus_log"] = {"file": log_name, "channel": channel,
                          "epoch": epoch if epoch is not None else wall_start}
    write_outputs(out, cfg, scenario, result, summary, log_name, not args.no_plot, channel=channel,
                  epoch=epoch, wall_start=wall_start)
    print(summary_table(summary))
    print(f"wrote {out}/: {log_name}, telemetry.csv, summary.json" + ("" if args.no_plot else ", report.png"))
    return 0 if summary["expectations"]["passed"] else 1
