"""holocart sweep SPEC: many lockstep runs of `holocart run` over robots, scenarios, seeds and axes.

SPEC (YAML) names the robot configs, the scenarios (or demo) and the axes: any --set path with a
list of values, a range {from, to, steps} or a random distribution; crossed as a grid, or sampled
(samples: N); plus seeds. Every run is validated before the first starts. Each run writes its
usual folder under DIR/runs/<id>/ (id: a hash of the config and scenario contents, overrides,
seed and holocart version), so --resume skips what is done and a changed parameter never reuses
a stale result. Engines: local[:N] (a process pool, default one worker per core), dask-local:N
(a Dask LocalCluster on 127.0.0.1), dask://HOST:PORT (a running Dask scheduler).
Writes DIR/results.csv (one row per run), DIR/summary.json and DIR/sweep.png.
Exit 0 when every run passed, 1 when one failed or could not run, 2 on a bad spec or argument,
130 when interrupted (what was recorded stays; --resume runs the rest).
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

from holocart.firmware.config import ConfigError


def add_arguments(p) -> None:
    p.add_argument("spec", help="sweep YAML file, e.g. configs/sweeps/pi_friction.yaml")
    p.add_argument("--engine", default="local",
                   help="local[:N] (default: one worker per core), dask-local:N, or dask://HOST:PORT")
    p.add_argument("--out", help="output folder (default sweeps/<spec name>/)")
    p.add_argument("--resume", action="store_true", help="keep the runs already complete in --out, run the others")
    p.add_argument("--dry-run", action="store_true", help="print how many runs and their parameters, run nothing")
    p.add_argument("--limit", type=int, metavar="N", help="only the first N runs (a quick look at a big spec)")
    p.add_argument("--figure", help="the figure sweep.png shows over each axis (default: the spec's figure, "
                                    "else worst.twist_error), any numeric column of results.csv")
    p.add_argument("--no-plot", action="store_true", help="skip sweep.png")
    p.add_argument("--run-reports", action="store_true", help="also draw each run's report.png (slow)")


def _cell(v) -> str:
    from holocart.sim.sweep.plan import yaml_text

    return yaml_text(v)


def dry_run(plan, runs) -> None:
    spec = plan.spec
    robots = len({r.robot.path for r in plan.runs})
    scen = len({(r.scenario.path if r.scenario else "demo") for r in plan.runs})
    seeds = spec.seed_count
    points = spec.samples if spec.samples is not None else len(plan.runs) // max(1, robots * scen * seeds)
    shape = (f"{robots} robot{'s' * (robots != 1)} x {scen} scenario{'s' * (scen != 1)} x "
             f"{'%d samples' % spec.samples if spec.samples is not None else '%d point%s' % (points, 's' * (points != 1))} x "
             f"{seeds} seed{'s' * (seeds != 1)}")
    extra = f", {plan.merged} duplicate points merged" if plan.merged else ""
    shown = f" (the first {len(runs)} by --limit)" if len(runs) < len(plan.runs) else ""
    print(f"holocart sweep: {plan.name}: {len(plan.runs)} runs ({shape}{extra}){shown}")
    cols = ["run", "robot", "scenario", "seed", *plan.axes]
    rows = [[r.id, r.robot_name, r.scenario_name, str(r.seed), *(_cell(r.params[a]) for a in plan.axes)]
            for r in runs]
    width = [max(len(c), *(len(row[i]) for row in rows)) if rows else len(c) for i, c in enumerate(cols)]
    print("  ".join(c.ljust(w) for c, w in zip(cols, width)).rstrip())
    for row in rows:
        print("  ".join(c.ljust(w) for c, w in zip(row, width)).rstrip())


def _fmt(x, unit: str = "", digits: int = 3) -> str:
    return "—" if x is None else f"{x:.{digits}g}{unit}"


def _pct(share: float | None) -> str:
    """A share (1.0: all of it) as a whole percentage, "99 %" (not %g's "1e+02 %")."""
    return "—" if share is None else f"{100 * share:.0f} %"


def run(args) -> int:
    from holocart.sim.cli.run import prepare_out
    from holocart.sim.sweep.engine import parse_engine
    from holocart.sim.sweep.plan import build_plan, shown_path
    from holocart.sim.sweep.runner import PLOT, RESULTS, SUMMARY, run_sweep

    if args.limit is not None and args.limit < 1:
        raise ConfigError(f"--limit: must be >= 1, got {args.limit}")
    plan = build_plan(args.spec, args.figure)        # every run validated: exit 2 before any run
    runs = plan.runs[:args.limit] if args.limit else plan.runs
    if args.dry_run:
        dry_run(plan, runs)
        return 0
    engine = parse_engine(args.engine)               # a bad engine, or Dask missing: exit 2 too
    out = Path(args.out) if args.out else Path("sweeps") / plan.name
    prepare_out(out, (RESULTS, SUMMARY, PLOT))
    for w in plan.warnings:
        print(f"holocart sweep: warning: {w}", file=sys.stderr, flush=True)
    print(f"holocart sweep: {plan.name}, {len(runs)} runs"
          + (f" (of {len(plan.runs)})" if len(runs) < len(plan.runs) else "")
          + f" on {engine.name} -> {shown_path(out)}/", flush=True)
    s, records = run_sweep(plan, engine, out, resume=args.resume, limit=args.limit, report=args.run_reports,
                  plot=not args.no_plot, progress_stream=sys.stderr)
    t = s["timing"]
    resumed = f", {s['resumed']} kept from before (--resume)" if s["resumed"] else ""
    print(f"{s['recorded']} of {s['runs']} runs recorded{resumed}: {s['passed']} passed, {s['failed']} failed, "
          f"{s['errors']} errors" + (f", {s['lost']} lost" if s["lost"] else ""))
    if s["ran"]:
        print(f"ran {s['ran']} in {t['elapsed_s']:.1f} s on {s['engine']} ({s['workers']} worker{'s' * (s['workers'] != 1)}): "
              f"{_fmt(t['throughput_runs_per_s'], ' runs/s')}, {_fmt(t['run_s_mean'], ' s')} per run "
              f"({_pct(t['cpu_share'])} of it on a CPU), "
              f"engine overhead {_fmt(t['overhead_per_run_ms'], ' ms')} per run, start-up "
              f"{t['engine_start_s']:.2f} s" + (f", {t['worker_losses']} workers lost"
                                                 if t["worker_losses"] else ""))
    failed = [r for r in records if r["status"] != "pass"][:5]
    for r in failed:
        print(f"  [{r['status'].upper()}] {r['run']} {r['robot']} {r['scenario']} seed {r['seed']}"
              + "".join(f" {k}={_cell(v)}" for k, v in (r.get("params") or {}).items())
              + f": {r.get('reason', '')}")
    if s["interrupted"]:
        print(f"holocart sweep: interrupted: {s['recorded']} of {s['runs']} runs recorded in {shown_path(out)}/; "
              f"`holocart sweep {shlex.quote(args.spec)} --out {shlex.quote(str(out))} --resume` runs the other "
              f"{s['runs'] - s['recorded']}", file=sys.stderr)
        return 130
    print(f"wrote {shown_path(out)}/: {RESULTS}, {SUMMARY}" + (f", {PLOT}" if s["files"]["plot"] else "")
          + f", {len(runs)} run folders in runs/")
    return 0 if s["passed"] == s["runs"] else 1
