"""Helpers shared by the SocketCAN tests: finding can-utils and reading `candump -L` lines."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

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
