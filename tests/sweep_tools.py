"""Helpers of the sweep tests: short specs and scenarios, and run functions that misbehave.

The run functions live in this importable module (not in a test file) so that every engine's
workers can import them by name: the pool's processes (forked from its fork server) and Dask's
spawned ones get the test process's sys.path. Their parameters travel with them
(functools.partial), not in the environment: a fork server keeps the environment it started with.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

from holocart.sim.sweep.worker import run_one

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"

#: 0.4 s of driving with random frame loss (the seed decides which frames are dropped)
SHORT_SCENARIO = """\
name: short
phases:
  - {name: forward, for_s: 0.2, twist: [0.3, 0.0, 0.0]}
  - {name: left, for_s: 0.2, twist: [0.0, 0.3, 0.0]}
events:
  - {at_s: 0.05, do: drop, ids: [0x010, 0x011], probability: 0.2, for_s: 0.3}
expect:
  - {name: tracks, max_twist_error: 0.25, settle_s: 0.1}
"""


def write_sweep(folder: Path, body: str, scenario: str = SHORT_SCENARIO, name: str = "spec.yaml") -> Path:
    """A spec file (and its scenario, short.yaml) in `folder`; `body` may say {configs}."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "short.yaml").write_text(scenario)
    p = folder / name
    p.write_text(body.format(configs=CONFIGS))
    return p


def kill_once(victim: str, mark: str, task: dict) -> dict:
    """Run the task, except that the worker process that gets run `victim` first kills itself
    with SIGKILL (once: the `mark` file says it happened). Use with functools.partial."""
    if task["run"] == victim:
        try:
            fd = os.open(mark, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            pass
        else:
            os.write(fd, str(os.getpid()).encode())
            os.close(fd)
            os.kill(os.getpid(), signal.SIGKILL)
    return run_one(task)


def counting(folder: str, task: dict) -> dict:
    """Run the task and leave a note in `folder` that it ran (<run>.<pid>)."""
    (Path(folder) / f"{task['run']}.{os.getpid()}").write_text("ran")
    return run_one(task)


def always_raises(task: dict) -> dict:
    raise RuntimeError(f"run function refuses {task['run']}")
