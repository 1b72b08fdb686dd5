"""A whole sweep: the plan's runs on an engine, each recorded once, then results.csv, summary.json
and sweep.png in the output folder.

Layout of DIR: `runs/<id>/` per run (its `holocart run` outputs, `output.txt`, and `result.json`,
the sweep's record of it, written by the sweep when the run's result arrives: a run is complete
when its result.json is), `results.csv`, `summary.json`, `sweep.png`. `--resume` keeps every run
whose result.json is complete and runs the others; a run that passed, failed or erred is complete,
one whose worker was lost is not.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from holocart.sim.sweep.engine import Engine
from holocart.sim.sweep.plan import Plan, Run
from holocart.sim.sweep.results import TIMING_FIELDS, read_record, write_csv, write_json_atomic
from holocart.sim.sweep.worker import command, run_one

log = logging.getLogger(__name__)

RESULTS, SUMMARY, PLOT, RUNS = "results.csv", "summary.json", "sweep.png", "runs"
RECORD = "result.json"


def task_for(run: Run, out: Path, report: bool, version: str) -> dict:
    """What a worker needs to make `run` (plain data: it travels to other hosts with Dask)."""
    sc = run.scenario
    return {"run": run.id, "robot": run.robot_name, "robot_file": run.robot.shown, "robot_path": run.robot.path,
            "robot_sha256": run.robot.sha256, "robot_text": run.robot.text,
            "scenario": run.scenario_name, "scenario_file": sc.shown if sc else "demo",
            "scenario_path": sc.path if sc else None, "scenario_sha256": sc.sha256 if sc else None,
            "scenario_text": sc.text if sc else None,
            "seed": run.seed, "params": dict(run.params), "set": list(run.overrides), "duration_s": run.duration_s,
            "dir": str((out / RUNS / run.id).resolve()), "report": report, "holocart": version}


def _timing(records: list[dict], workers: int, elapsed_s: float) -> dict:
    """Throughput and the engine's cost per run, from the runs made in this sweep.

    overhead per run: how long a worker waited between the end of one run and the start of its
    next (dispatch, transfer of the task and the result, the engine's bookkeeping), mean over
    every consecutive pair of runs on one worker; start-up and the idle tail are not in it.
    """
    ran = [r for r in records if isinstance(r.get("run_s"), (int, float))]
    by_worker: dict[str, list[dict]] = defaultdict(list)
    for r in ran:
        if r.get("worker") and isinstance(r.get("mono_start"), (int, float)):
            by_worker[r["worker"]].append(r)
    gaps = []
    for rs in by_worker.values():
        rs.sort(key=lambda r: r["mono_start"])
        gaps += [b["mono_start"] - a["mono_end"] for a, b in zip(rs, rs[1:])]
    run_total = sum(r["run_s"] for r in ran)
    cpu = [r["cpu_s"] for r in ran if isinstance(r.get("cpu_s"), (int, float))]
    sim_wall = [r["figures"].get("wall_s") for r in ran if isinstance((r.get("figures") or {}).get("wall_s"), float)]
    return {
        "elapsed_s": elapsed_s,
        "throughput_runs_per_s": len(ran) / elapsed_s if elapsed_s > 0 else None,
        "run_s_mean": run_total / len(ran) if ran else None,
        # the CPU a run got of its wall time: 1.0 on free cores, less when other work shares them
        "cpu_s_mean": sum(cpu) / len(cpu) if cpu else None,
        "cpu_share": sum(cpu) / run_total if cpu and run_total > 0 else None,
        "bench_wall_s_mean": sum(sim_wall) / len(sim_wall) if sim_wall else None,
        "overhead_per_run_ms": 1e3 * sum(gaps) / len(gaps) if gaps else None,
        "overhead_samples": len(gaps),
        "busy_fraction": run_total / (workers * elapsed_s) if workers and elapsed_s > 0 else None,
        "worker_processes": len(by_worker),
    }


def run_sweep(plan: Plan, engine: Engine, out: Path, *, resume: bool = False, limit: int | None = None,
              report: bool = False, plot: bool = True, run_fn: Callable[[dict], dict] | None = None,
              progress_stream=None, on_record: Callable[[dict], None] | None = None) -> tuple[dict, list[dict]]:
    """Run the sweep; returns its summary (also written to DIR/summary.json) and the records kept,
    in the plan's order (the rows of results.csv).

    `run_fn` is the run function every engine calls (default: `worker.run_one`); `on_record` is
    called with each record as it is kept. KeyboardInterrupt (Ctrl-C) stops the engine at once and
    writes what was recorded, with `interrupted: true` in the summary (`--resume` runs the rest).
    """
    from holocart.sim.sweep.progress import SweepProgress

    runs = plan.runs[:limit] if limit else list(plan.runs)
    (out / RUNS).mkdir(parents=True, exist_ok=True)
    tasks = [task_for(r, out, report, plan.version) for r in runs]
    by_id = {t["run"]: t for t in tasks}
    records: dict[str, dict] = {}
    if resume:
        for t in tasks:
            rec = read_record(Path(t["dir"]) / RECORD, t["run"])
            if rec is not None:
                records[t["run"]] = rec
    resumed = len(records)
    todo = [t for t in tasks if t["run"] not in records]
    for t in todo:   # a stale record never stands for a run about to be made again
        with contextlib.suppress(OSError):
            (Path(t["dir"]) / RECORD).unlink(missing_ok=True)
    progress = None
    ran: list[dict] = []
    interrupted = False
    elapsed = 0.0
    try:
        with engine if todo else contextlib.nullcontext():   # nothing to run: no pool, no cluster
            if progress_stream is not None:   # from here: the engine's start-up is not the runs' rate
                progress = SweepProgress.for_stream(progress_stream, len(tasks), resumed)
            t0 = time.monotonic()
            try:
                for rec in engine.map(run_fn or run_one, todo):
                    task = by_id[rec["run"]]
                    rec["command"] = command(task)
                    rec["dir"] = f"{RUNS}/{task['run']}"
                    try:
                        Path(task["dir"]).mkdir(parents=True, exist_ok=True)
                        write_json_atomic(Path(task["dir"]) / RECORD, rec)
                    except OSError as exc:   # kept in results.csv all the same; a --resume runs it again
                        log.warning("cannot write the record of run %s: %s", task["run"], exc.strerror or exc)
                    records[rec["run"]] = rec
                    ran.append(rec)
                    if progress is not None:
                        progress.update(rec)
                    if on_record is not None:
                        on_record(rec)
            finally:
                elapsed = time.monotonic() - t0
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if progress is not None:
            progress.close()
    ordered = [records[t["run"]] for t in tasks if t["run"] in records]
    write_csv(out / RESULTS, plan.axes, ordered)
    counts = {s: sum(1 for r in ordered if r["status"] == s) for s in ("pass", "fail", "error", "lost")}
    summary: dict[str, Any] = {
        "sweep": plan.name, "spec": plan.source, "holocart": plan.version,
        "engine": engine.name, "workers": engine.workers,
        "runs": len(tasks), "planned": len(plan.runs), "limit": limit, "merged_duplicates": plan.merged,
        "recorded": len(ordered), "passed": counts["pass"], "failed": counts["fail"], "errors": counts["error"],
        "lost": counts["lost"], "resumed": resumed, "ran": len(ran), "interrupted": interrupted,
        "axes": plan.axes, "figure": plan.figure,
        "timing": {**_timing(ran, engine.workers, elapsed), "engine_start_s": engine.start_s,
                   "worker_losses": engine.worker_losses, "resubmitted": engine.resubmitted},
        "timing_fields": [".".join(p) for p in TIMING_FIELDS],
        "files": {"results": RESULTS, "plot": None, "runs": f"{RUNS}/<run>/"},
    }
    if plot and ordered and not interrupted:
        from holocart.sim.sweep.plot import draw

        draw(out / PLOT, plan, ordered)
        summary["files"]["plot"] = PLOT
    write_json_atomic(out / SUMMARY, summary)
    return summary, ordered
