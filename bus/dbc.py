"""The DBC file, loaded once: the single definition of every frame on the wire."""

from __future__ import annotations

import functools
import re
from pathlib import Path

import cantools

DBC_PATH = Path(__file__).with_name("holocart.dbc")

_NODE_SUFFIX = re.compile(r"^(?P<kind>[A-Za-z]+)_(?P<n>\d+)$")


@functools.lru_cache(maxsize=None)
def database(path: str | None = None) -> cantools.database.can.Database:
    """The cantools database of `path` (default: the shipped holocart.dbc), strictly checked."""
    db = cantools.database.load_file(str(path or DBC_PATH), strict=True)
    if not isinstance(db, cantools.database.can.Database):
        raise ValueError(f"{path or DBC_PATH}: not a CAN database")
    return db


def node_ids(kind: str = "DriverFeedback", path: str | None = None) -> tuple[int, ...]:
    """Node ids the DBC defines a per-node message `<kind>_<n>` for (e.g. the driver node ids)."""
    out = []
    for msg in database(path).messages:
        m = _NODE_SUFFIX.match(msg.name)
        if m and m["kind"] == kind:
            out.append(int(m["n"]))
    return tuple(sorted(out))
