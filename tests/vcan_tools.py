"""Helpers shared by the SocketCAN tests: finding can-utils and reading `candump -L` lines."""

from __future__ import annotations

import os
import re
import shutil

import pytest

#: a `candump -L` line: "(1700000000.123456) vcan0 123#DEADBEEF" (groups: ts, chan, id, data)
CANDUMP_LINE = re.compile(r"^\((?P<ts>\d+\.\d+)\)\s+(?P<chan>\S+)\s+(?P<id>[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})"
                          r"#(?P<data>[0-9A-Fa-f]*)\s*$")


def can_utils(tool: str) -> str:
    """Path of a can-utils program; skip without it, or fail where vcan is required (CI)."""
    path = shutil.which(tool)
    if path is None:
        msg = f"{tool} not found (apt-get install can-utils)"
        if os.environ.get("HOLOCART_REQUIRE_VCAN", "") == "1":
            pytest.fail(msg, pytrace=False)
        pytest.skip(msg)
    return path
