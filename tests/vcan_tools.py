"""Helpers shared by the SocketCAN tests: finding can-utils, the `holocart` command, starting
candump and `holocart drivers` on a channel, reading `candump -L` lines, ending what still runs."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: a `candump -L` line: "(1700000000.123456) vcan0 123#DEADBEEF" (groups: ts, chan, id, data)
CANDUMP_LINE = re.compile(r"^\((?P<ts>\d+\.\d+)\)\s+(?P<chan>\S+)\s+(?P<id>[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})"
                          r"#(?P<data>[0-9A-Fa-f]*)\s*$")
#: the same, remote frames included ("123#R", "123#R8")
CANDUMP_LINE_RTR = re.compile(r"^\((?P<ts>\d+\.\d+)\)\s+\S+\s+(?P<id>[0-9A-Fa-f]{3})#(?P<data>R\d?|[0-9A-Fa-f]*)\s*$")


def read_candump(path: Path) -> list[tuple[float, int, bytes | None]]:
    """(kernel timestamp, id, data or None for a remote frame) of every frame of a `candump -L`
    capture; a line that is not a frame fails the test."""
    out = []
    for line in path.read_text(errors="replace").splitlines():
        m = CANDUMP_LINE_RTR.match(line)
        assert m is not None or not line.strip(), f"unparsed candump line {line!r}"
        if m is not None:
            d = m["data"]
            out.append((float(m["ts"]), int(m["id"], 16), None if d.startswith("R") else bytes.fromhex(d)))
    return out


def kill_all(procs: dict[str, subprocess.Popen]) -> None:
    """Whatever of a test's processes still runs (after a failed assertion): killed and reaped."""
    for p in procs.values():
        if p.poll() is None:
            p.kill()
            p.wait()


def can_utils(tool: str) -> str:
    """Path of a can-utils program; skip without it, or fail where vcan is required (CI)."""
    path = shutil.which(tool)
    if path is None:
        msg = f"{tool} not found (apt-get install can-utils)"
        if os.environ.get("HOLOCART_REQUIRE_VCAN", "") == "1":
            pytest.fail(msg, pytrace=False)
        pytest.skip(msg)
    return path


def holocart_cmd() -> list[str]:
    """The `holocart` console script next to this interpreter (or on PATH), else `python -m` its module."""
    here = Path(sys.executable).with_name("holocart")
    if here.exists():
        return [str(here)]
    found = shutil.which("holocart")
    return [found] if found else [sys.executable, "-m", "holocart.sim.cli.main"]


def spawn(procs: dict[str, subprocess.Popen], logs: dict[str, Path], name: str, argv: Sequence[str],
          tmp: Path, stdout: Path | None = None) -> subprocess.Popen:
    """Start `argv` (from the checkout) as `name`, its output (or stderr, with stdout to a file) in
    tmp/NAME.log; the process goes into `procs`, its log into `logs`."""
    logs[name] = tmp / f"{name}.log"
    with open(logs[name], "wb") as log:
        if stdout is None:
            p = subprocess.Popen(list(argv), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
        else:
            with open(stdout, "wb") as out:
                p = subprocess.Popen(list(argv), stdin=subprocess.DEVNULL, stdout=out, stderr=log, cwd=ROOT)
    procs[name] = p
    return p


def start_capture_and_drivers(channel: str, tmp: Path, config: Path, node_args: Sequence[str],
                              procs: dict[str, subprocess.Popen]) -> tuple[Path, dict[str, Path]]:
    """`candump -L CHANNEL` into tmp/capture.log, then `holocart drivers CONFIG --bus
    socketcan:CHANNEL NODE_ARGS` (the emulated drivers and the plant), each with its log in tmp;
    both go into `procs` (`kill_all(procs)` ends them). Returns the capture's path and the logs."""
    capture = tmp / "capture.log"
    logs: dict[str, Path] = {}
    spawn(procs, logs, "candump", [can_utils("candump"), "-L", channel], tmp, stdout=capture)
    spawn(procs, logs, "drivers", holocart_cmd() + ["drivers", str(config), "--bus", f"socketcan:{channel}",
                                                    *node_args], tmp)
    return capture, logs


def stop_nodes(procs: dict[str, subprocess.Popen], logs: dict[str, Path],
               names: Sequence[str] = ("controller", "drivers")) -> None:
    """The end of a good run: each node stopped by SIGTERM and exiting 0 (else its log's tail is
    the failure), then candump by SIGINT (it flushes its capture on it)."""
    import signal

    for name in names:
        procs[name].send_signal(signal.SIGTERM)
        assert procs[name].wait(timeout=30) == 0, logs[name].read_text()[-3000:]
    procs["candump"].send_signal(signal.SIGINT)
    procs["candump"].wait(timeout=10)


def stop_all(procs: dict[str, subprocess.Popen], timeout: float = 10.0) -> None:
    """End a test's processes in order: SIGINT to candump (it flushes its output on it), SIGTERM to
    the others, each waited for; whatever still runs after `timeout` is killed."""
    import signal

    for name, p in procs.items():
        if p.poll() is None:
            p.send_signal(signal.SIGINT if name == "candump" else signal.SIGTERM)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                pass
    kill_all(procs)
