"""What a sweep keeps: each run's record (result.json), results.csv, and the sweep's summary.json.

A run's *figures* are its summary.json flattened into one level: the run's totals, every figure
of every phase (`phases.<phase>.<figure>`, vectors as `.vx`/`.vy`/`.wz`), and the worst of each
phase figure over the phases (`worst.<figure>`, comparable across scenarios). `TIMING_FIELDS` are
the summary.json fields that measure this machine's speed rather than the robot; everything else
of a lockstep run is the same on every machine and engine.
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path
from typing import Any, Iterable

#: summary.json fields (paths) that measure the host, not the run: wall time, the real-time
#: factor and the controller's measured execution time per tick. All else of a lockstep run is
#: deterministic (the same seed, config and scenario give the same summary on any engine).
TIMING_FIELDS: tuple[tuple[str, ...], ...] = (("wall_s",), ("real_time_factor",), ("loop", "exec_us_mean"),
                                              ("loop", "exec_us_max"))

#: run totals taken from summary.json
TOP_FIGURES = ("duration_s", "wall_s", "real_time_factor", "frames", "bus_load_mean", "bus_load_peak", "overruns",
               "rejected_frames", "final_state")
#: numeric per-phase figures (their worst over the phases is `worst.<name>`)
PHASE_FIGURES = ("twist_error", "twist_error_max", "pose_error_m", "odometry_error_m", "saturation_events")
PHASE_FIELDS = ("start_s", "end_s", "frame", *PHASE_FIGURES, "settled")
VECTOR_FIELDS = ("commanded", "achieved")
AXES3 = ("vx", "vy", "wz")
#: figures of the run itself, measured by the sweep: seconds inside the worker (config to
#: outputs) and the CPU seconds the worker process used for it
RUN_FIGURES = ("run_s", "cpu_s")

#: a record's status: pass / fail (an expectation failed) / error (the run could not be made:
#: it raised, or `holocart run` refused it) / lost (its worker died every time it was tried)
STATUSES = ("pass", "fail", "error", "lost")
#: statuses a --resume keeps; `lost` is the engine's failure, not the run's: tried again
COMPLETE = ("pass", "fail", "error")


def without_timing(summary: dict) -> dict:
    """A copy of a run's summary.json with the TIMING_FIELDS set to None (for comparisons)."""
    out = json.loads(json.dumps(summary))
    for path in TIMING_FIELDS:
        node = out
        for k in path[:-1]:
            node = node.get(k) if isinstance(node, dict) else None
        if isinstance(node, dict) and path[-1] in node:
            node[path[-1]] = None
    return out


def phase_keys(names: Iterable[str]) -> list[str]:
    """Unique column prefixes for a scenario's phases (a repeated name gets #2, #3, ...)."""
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(n if seen[n] == 1 else f"{n}#{seen[n]}")
    return out


def figure_names(phase_names: Iterable[str]) -> list[str]:
    """Every numeric figure a run of a scenario with these phases has (what --figure may name)."""
    names = [f for f in TOP_FIGURES if f != "final_state"] + list(RUN_FIGURES)
    names += [f"worst.{f}" for f in PHASE_FIGURES]
    for key in phase_keys(phase_names):
        names += [f"phases.{key}.{f}" for f in ("start_s", "end_s", *PHASE_FIGURES)]
        names += [f"phases.{key}.{v}.{a}" for v in VECTOR_FIELDS for a in AXES3]
    return names


def flatten(summary: dict) -> dict[str, Any]:
    """A run's summary.json as one level of named figures (see the module docstring)."""
    out: dict[str, Any] = {k: summary.get(k) for k in TOP_FIGURES}
    phases = summary.get("phases") or []
    for f in PHASE_FIGURES:
        vals = [p[f] for p in phases if isinstance(p.get(f), (int, float)) and math.isfinite(p[f])]
        out[f"worst.{f}"] = max(vals) if vals else None
    for key, p in zip(phase_keys(p.get("phase", "?") for p in phases), phases):
        for f in PHASE_FIELDS:
            out[f"phases.{key}.{f}"] = p.get(f)
        for v in VECTOR_FIELDS:
            for a, x in zip(AXES3, p.get(v) or ()):
                out[f"phases.{key}.{v}.{a}"] = x
    return out


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON so that a reader (or a --resume after a crash) sees the old file or the new one."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=float) + "\n")
    os.replace(tmp, path)


def read_record(path: Path, run_id: str) -> dict | None:
    """The complete record in `path` (result.json) for `run_id`, or None (missing, torn, another
    run's, or a run whose worker was lost: those are run again)."""
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("run") != run_id or rec.get("status") not in COMPLETE:
        return None
    return rec


# --- results.csv -----------------------------------------------------------------------------------

#: the first columns of results.csv, then one per axis, then the figures
LEAD_COLUMNS = ("run", "status", "passed", "reason", "robot", "scenario", "seed")


def csv_columns(axes: list[str], records: list[dict]) -> list[str]:
    """Columns of results.csv: the run, its parameters, pass/fail and reason, then every figure
    (totals and worst first, then the phases in the order the runs met them)."""
    cols = list(LEAD_COLUMNS) + list(axes)
    fixed = [f for f in TOP_FIGURES] + list(RUN_FIGURES) + [f"worst.{f}" for f in PHASE_FIGURES]
    cols += fixed
    seen = set(cols)
    for rec in records:
        for k in rec.get("figures") or {}:
            if k not in seen:
                seen.add(k)
                cols.append(k)
    cols += ["robot_file", "scenario_file", "set", "dir"]
    return cols


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else str(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return str(v)


def csv_row(rec: dict, axes: list[str]) -> dict[str, str]:
    figs = dict(rec.get("figures") or {})
    for f in RUN_FIGURES:
        figs[f] = rec.get(f)
    row = {"run": rec["run"], "status": rec["status"], "passed": rec["status"] == "pass",
           "reason": rec.get("reason", ""), "robot": rec.get("robot"), "scenario": rec.get("scenario"),
           "seed": rec.get("seed"), "robot_file": rec.get("robot_file"), "scenario_file": rec.get("scenario_file"),
           "set": " ".join(rec.get("set") or ()), "dir": rec.get("dir")}
    params = rec.get("params") or {}
    row.update({a: params.get(a) for a in axes})
    row.update(figs)
    return {k: _cell(v) for k, v in row.items()}


def write_csv(path: Path, axes: list[str], records: list[dict]) -> None:
    """results.csv: one row per recorded run, in the plan's order."""
    cols = csv_columns(axes, records)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore", restval="")
        w.writeheader()
        for rec in records:
            w.writerow(csv_row(rec, axes))
    os.replace(tmp, path)


def figure_of(rec: dict, name: str) -> float | None:
    """The numeric figure `name` of a record (None if the run has none, e.g. it erred)."""
    v = rec.get(name) if name in RUN_FIGURES else (rec.get("figures") or {}).get(name)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)
