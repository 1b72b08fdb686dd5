"""The bus logs of every shipped scenario (and the demo) on every shipped robot, as SHA-256 hashes.

`tests/data/bus_log_sha256.json` records them; `tests/test_scenario_matrix.py` runs the matrix and
compares, so a change of what goes on the wire (ids, layouts, timing, order within a tick) is
caught. When a change is meant to alter the wire, re-record and say why in the commit:

    python tests/bus_logs.py          # rewrites tests/data/bus_log_sha256.json
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from contextlib import redirect_stderr, redirect_stdout
from io import StringIO
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ROBOTS = sorted((ROOT / "configs").glob("*.yaml"))
SCENARIOS = sorted((ROOT / "configs" / "scenarios").glob("*.yaml"))
RECORD = ROOT / "tests" / "data" / "bus_log_sha256.json"
DEMO = "demo"


def key(robot: Path, scenario: Path | None) -> str:
    return f"{robot.stem}/{scenario.stem if scenario else DEMO}"


def run_args(robot: Path, scenario: Path | None, out: Path) -> list[str]:
    args = ["run", str(robot), "--out", str(out), "--no-plot", "--seed", "0"]
    return args + (["--scenario", str(scenario)] if scenario else [])


def log_hash(out: Path) -> str:
    return hashlib.sha256((out / "bus.log").read_bytes()).hexdigest()


def recorded() -> dict[str, str]:
    return json.loads(RECORD.read_text()) if RECORD.exists() else {}


def main() -> int:
    from holocart.sim.cli.main import main as holocart

    hashes = {}
    for robot in ROBOTS:
        for scenario in [None, *SCENARIOS]:
            with tempfile.TemporaryDirectory() as tmp:
                out = Path(tmp) / "run"
                with redirect_stdout(StringIO()), redirect_stderr(StringIO()):
                    code = holocart(run_args(robot, scenario, out))
                hashes[key(robot, scenario)] = log_hash(out)
                print(f"{key(robot, scenario):36s} exit {code}  {hashes[key(robot, scenario)][:16]}")
    RECORD.write_text(json.dumps(hashes, indent=1, sort_keys=True) + "\n")
    print(f"wrote {RECORD.relative_to(ROOT)} ({len(hashes)} logs)")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
