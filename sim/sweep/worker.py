"""The run function of a sweep, the same on every engine: one `holocart run` in a worker process.

`run_one(task)` calls the CLI's own `holocart run` (`holocart.sim.cli.main.main`) with the run's
overrides, in lockstep, its output captured, into the run's directory, and returns the run's
record: parameters, pass / fail / error and why, every figure of its summary.json. It never
raises: a run that fails or raises is a record with its reason. Workers on other hosts get the
robot and scenario files' text with the task, and use their own copy only if its contents are
the same.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import shlex
import socket
import threading
import time
import traceback
from pathlib import Path

#: one run at a time per process: `holocart run` prints to sys.stdout, which a run captures
#: (a Dask worker with several threads would otherwise mix their outputs; the GIL keeps a
#: process to one CPU anyway)
_RUN_LOCK = threading.Lock()
_LOGGING_READY = False


class _CurrentStderr(logging.Handler):
    """Log records of a run go to whatever sys.stderr is while it runs (its captured output)."""

    def emit(self, record: logging.LogRecord) -> None:
        import sys

        try:
            sys.stderr.write(self.format(record) + "\n")
        except Exception:  # pragma: no cover - never let logging break a run
            pass


def _setup_logging() -> None:
    global _LOGGING_READY
    if _LOGGING_READY:
        return
    root = logging.getLogger()
    if not root.handlers:   # else `holocart run`'s basicConfig would bind to the first run's buffer
        h = _CurrentStderr()
        h.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        root.addHandler(h)
        root.setLevel(logging.WARNING)
    _LOGGING_READY = True


def _input_path(path: str, sha: str, text: str, out: Path, name: str) -> str:
    """The file to run: `path` if it holds exactly what the sweep read, else a copy in the run dir."""
    try:
        if hashlib.sha256(Path(path).read_bytes()).hexdigest() == sha:
            return path
    except OSError:
        pass
    copy = out / name
    copy.write_text(text)
    return str(copy)


def _failed_checks(summary: dict) -> str:
    checks = (summary.get("expectations") or {}).get("checks") or []
    bad = [f"{c.get('name')}: {c.get('detail')}" for c in checks if c.get("judged", True) and not c.get("passed")]
    return "; ".join(bad) if bad else "no expectation could be judged"


def _last_line(text: str) -> str:
    lines = [l.strip() for l in text.strip().splitlines() if l.strip()]
    return lines[-1] if lines else ""


def run_one(task: dict) -> dict:
    """Run one task (see `engine.task_for`) and return its record; never raises."""
    from holocart.sim.sweep.plan import holocart_version

    with _RUN_LOCK:
        _setup_logging()
        t_wall, t0, c0 = time.time(), time.monotonic(), time.process_time()
        rec = {k: task[k] for k in ("run", "robot", "robot_file", "scenario", "scenario_file", "seed", "params",
                                    "set", "dir")}
        rec.update(worker=f"{socket.gethostname()}:{os.getpid()}", started=t_wall, mono_start=t0,
                   holocart=holocart_version(), exit_code=None, figures={}, reason="")
        out = Path(task["dir"])
        try:
            if rec["holocart"] != task["holocart"]:
                raise RuntimeError(f"this worker runs holocart {rec['holocart']}, the sweep {task['holocart']}: "
                                   "install the same version on every worker")
            out.mkdir(parents=True, exist_ok=True)
            for stale in ("summary.json", "error.txt"):
                (out / stale).unlink(missing_ok=True)
            robot = _input_path(task["robot_path"], task["robot_sha256"], task["robot_text"], out, "robot.yaml")
            argv = ["run", robot, "--out", str(out), "--seed", str(task["seed"])]
            if task["scenario_path"] is not None:
                argv += ["--scenario", _input_path(task["scenario_path"], task["scenario_sha256"],
                                                   task["scenario_text"], out, "scenario.yaml")]
            for s in task["set"]:
                argv += ["--set", s]
            if task["duration_s"] is not None:
                argv += ["--duration", repr(task["duration_s"])]
            if not task.get("report"):
                argv.append("--no-plot")
            code, text = _call_run(argv)
            (out / "output.txt").write_text(text)
            rec["exit_code"] = code
            summary = None
            if code in (0, 1) and (out / "summary.json").exists():
                summary = json.loads((out / "summary.json").read_text())
            if summary is None:
                rec["status"] = "error"
                rec["reason"] = _last_line(text) or f"holocart run exited {code} without a summary"
            else:
                from holocart.sim.sweep.results import flatten

                rec["figures"] = flatten(summary)
                rec["status"] = "pass" if summary["expectations"]["passed"] and code == 0 else "fail"
                rec["reason"] = "" if rec["status"] == "pass" else _failed_checks(summary)
        except Exception as exc:   # anything a run raises is its result, never the sweep's end
            rec["status"] = "error"
            rec["reason"] = f"{type(exc).__name__}: {str(exc).strip().splitlines()[0] if str(exc).strip() else ''}"
            with contextlib.suppress(OSError):
                out.mkdir(parents=True, exist_ok=True)
                (out / "error.txt").write_text(traceback.format_exc())
        rec["mono_end"] = time.monotonic()
        rec["run_s"] = rec["mono_end"] - t0
        rec["cpu_s"] = time.process_time() - c0   # < run_s: the run waited for a CPU (a busy host)
        return rec


def _call_run(argv: list[str]) -> tuple[int, str]:
    """`holocart run ARGV` through the CLI's own entry point; (exit code, what it printed)."""
    from holocart.sim.cli.main import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        try:
            code = main(argv)
        except SystemExit as exc:   # argparse refuses an argument: exit 2 and its one line
            code = exc.code if isinstance(exc.code, int) else 2
    return int(code), buf.getvalue()


def command(task: dict) -> str:
    """The `holocart run` command line that makes this run alone (as the user reads it)."""
    argv = ["holocart", "run", task["robot_file"]]
    if task["scenario_path"] is not None:
        argv += ["--scenario", task["scenario_file"]]
    for s in task["set"]:
        argv += ["--set", s]
    argv += ["--seed", str(task["seed"])]
    if task["duration_s"] is not None:
        argv += ["--duration", repr(task["duration_s"])]
    return shlex.join(argv)
