"""Print the CAN frame table straight from bus/holocart.dbc (the `holocart dbc` subcommand), or with
`--profile odrive` the ODrive CAN Simple table from ODrive's DBC (bus/odrive/) at one node id.

Every frame with its id, name, sender, period (nominal, and the config field that sets it),
DLC, worst-case length, and its signals: bit layout (DBC start|length@order, plus the bits it
covers), type, scale and offset, range, unit and value table. --json prints the same as JSON;
--layout adds a byte-by-byte bit map; --message filters (shell-style patterns).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import sys
from pathlib import Path
from typing import Any

from holocart.bus.bits import stuffed_bounds
from holocart.firmware.errors import UsageError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dbc", metavar="PATH", help="DBC file to read (default: the shipped bus/holocart.dbc)")
    parser.add_argument("--profile", choices=("holocart", "odrive"), default="holocart",
                        help="the drivers protocol whose frames to print: holocart (bus/holocart.dbc) or odrive "
                             "(ODrive CAN Simple, from ODrive's DBC; ids at --node)")
    parser.add_argument("--firmware", choices=("0.5", "0.6"),
                        help="with --profile odrive: the ODrive firmware line (default 0.6)")
    parser.add_argument("--node", type=int, metavar="ID",
                        help="with --profile odrive: the node id the ids are shown for (0..62, default 0)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a text table")
    parser.add_argument("--message", "-m", metavar="PATTERN", action="append",
                        help="only messages whose name matches (e.g. 'DriverFeedback_*'); repeatable")
    parser.add_argument("--layout", action="store_true", help="also draw each frame's bit map")
    parser.add_argument("--comments", action="store_true", help="also print the DBC comments")


def _bits_covered(sp) -> list[int]:
    """Message bit numbers (byte * 8 + bit, bit 0 = LSB) a signal occupies, LSB first."""
    if sp.byte_order == "little_endian":
        return list(range(sp.start, sp.start + sp.length))
    out = []
    pos = sp.start  # MSB, sawtooth numbering: walk down within a byte, then to the next byte's bit 7
    for _ in range(sp.length):
        out.append(pos)
        pos = pos - 1 if pos % 8 else pos + 15
    return out[::-1]


def _num(x: float | None) -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and x.is_integer() and abs(x) < 1e15:
        return str(int(x))
    return f"{x:.12g}" if isinstance(x, float) else str(x)


def describe(proto) -> list[dict[str, Any]]:
    """The frame table as plain data (what --json prints)."""
    out = []
    for c in sorted(proto, key=lambda c: c.frame_id):
        a = c.attributes
        sigs = []
        for sp in c.signals:
            bits = _bits_covered(sp)
            sigs.append({
                "name": sp.name,
                "start": sp.start, "length": sp.length,
                "byte_order": sp.byte_order, "signed": sp.is_signed, "float": sp.is_float,
                "dbc_layout": f"{sp.start}|{sp.length}@{1 if sp.byte_order == 'little_endian' else 0}"
                              f"{'-' if sp.is_signed else '+'}",
                "bits": [min(bits), max(bits)],
                "scale": sp.scale, "offset": sp.offset,
                "minimum": sp.dbc_minimum, "maximum": sp.dbc_maximum,
                "unit": sp.unit, "wrap": sp.wrap, "integer": sp.is_int,
                "resolution": abs(sp.scale),
                "choices": {str(k): v for k, v in (sp.choices or {}).items()},
                "comment": sp.comment,
            })
        best, worst = stuffed_bounds(c.length, c.is_extended_id)
        out.append({
            "id": c.frame_id, "id_hex": f"0x{c.frame_id:03X}", "name": c.name, "kind": c.kind,
            "senders": list(c.senders), "receivers": list(c.receivers), "dlc": c.length,
            "extended": c.is_extended_id,
            "cycle_time_ms": c.cycle_time_ms, "rate_source": a.get("HcRate") or None,
            "index": a.get("HcIndex", "none"), "protocol": a.get("HcProtocol", "any"),
            "bits_best": best, "bits_worst": worst,
            "signals": sigs, "comment": c.comment,
        })
    return out


def _layout(msg: dict) -> list[str]:
    owner: dict[int, str] = {}
    letters = {}
    for i, s in enumerate(msg["signals"]):
        letter = chr(ord("a") + i) if i < 26 else "*"
        letters[s["name"]] = letter
        sp = type("S", (), {"byte_order": s["byte_order"], "start": s["start"], "length": s["length"]})
        for b in _bits_covered(sp):
            owner[b] = letter
    lines = ["        byte  bit 7 .. 0"]
    for byte in range(msg["dlc"]):
        cells = "".join(owner.get(byte * 8 + bit, ".") for bit in range(7, -1, -1))
        lines.append(f"        {byte:>4}  {cells}")
    lines.append("        " + "  ".join(f"{v}={k}" for k, v in letters.items()))
    return lines


def format_table(msgs: list[dict], layout: bool = False, comments: bool = False, header: str = "") -> str:
    lines = [header] if header else []
    for m in msgs:
        if m["cycle_time_ms"]:
            period = f"every {m['cycle_time_ms']} ms"
        else:
            period = "on event"
        if m["rate_source"]:
            period += f" ({m['rate_source']})"
        extra = []
        if m["protocol"] != "any":
            extra.append(f"setpoints: {m['protocol']}")
        lines.append(f"{m['id_hex']}  {m['name']:<20} DLC {m['dlc']}  {m['bits_best']}..{m['bits_worst']} bits  "
                     f"from {','.join(m['senders']) or '-'}  {period}" + (f"  [{'; '.join(extra)}]" if extra else ""))
        if comments and m["comment"]:
            lines.append(f"        {m['comment']}")
        rows = [("signal", "layout", "bits", "type", "scale", "offset", "range", "unit", "notes")]
        for s in m["signals"]:
            typ = ("f" if s.get("float") else "s" if s["signed"] else "u") + str(s["length"])
            rng = f"[{_num(s['minimum'])} .. {_num(s['maximum'])}]"
            notes = []
            if s["choices"]:
                notes.append(", ".join(f"{k}={v}" for k, v in s["choices"].items()))
            if s["wrap"]:
                notes.append(f"wraps modulo 2^{s['length']}")
            if comments and s["comment"]:
                notes.append(s["comment"])
            bits = f"{s['bits'][0]}..{s['bits'][1]}"
            rows.append((s["name"], s["dbc_layout"], bits, typ, _num(s["scale"]), _num(s["offset"]),
                         rng, s["unit"] or "-", "; ".join(notes)))
        widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
        for r in rows:
            lines.append("        " + "  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())
        if layout:
            lines += _layout(m)
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def load_error(path: str, exc: Exception) -> str:
    """One line saying why `path` is not a DBC holocart can read: where (file:line:column when the
    parser says) and what, without cantools' traceback or the other formats it tried."""
    if isinstance(exc, OSError):
        return f"{path}: cannot read: {exc.strerror or exc}"
    try:
        if not Path(path).read_bytes().strip():
            return f"{path}: empty file, not a DBC"
    except OSError:
        pass
    cause = getattr(exc, "e_dbc", None) or exc   # cantools: the DBC parser's own error
    line, column = getattr(cause, "line", None), getattr(cause, "column", None)
    if isinstance(line, int) and isinstance(column, int):
        return f"{path}:{line}:{column}: not a DBC: invalid syntax"
    text = str(cause).strip().splitlines()[0] if str(cause).strip() else type(cause).__name__
    text = "".join(c if c.isprintable() else "?" for c in text.strip('"'))
    return f"{path}: not a valid DBC: {text}"


def run(args: argparse.Namespace) -> int:
    import cantools

    from holocart.bus.codec import protocol
    from holocart.bus.dbc import DBC_PATH

    path = getattr(args, "dbc", None)
    profile = getattr(args, "profile", "holocart")
    source = str(path or DBC_PATH)
    what = ""
    node, fw = getattr(args, "node", None), getattr(args, "firmware", None)
    if profile != "odrive":   # ODrive's table is per node and firmware line; holocart.dbc's is not
        given = [f"{o} {v}" for o, v in (("--node", node), ("--firmware", fw)) if v is not None]
        if given:
            raise UsageError(f"dbc: {' and '.join(given)}: only with --profile odrive")
    if profile == "odrive":
        from holocart.bus import cansimple
        from holocart.bus.codec import Protocol

        node = 0 if node is None else node
        fw = fw or "0.6"
        if path:
            raise UsageError("dbc: --dbc and --profile odrive exclude each other")
        if not 0 <= node <= cansimple.MAX_NODE_ID:
            raise UsageError(f"dbc: --node {node}: an ODrive node id is 0..{cansimple.MAX_NODE_ID}")
        from holocart.firmware.config import OdriveConfig

        defaults = OdriveConfig.model_validate({"firmware": fw})
        codecs = []
        axis = f"ODrive_Axis{node}"   # the DBC's name of node 0 (ODrive_Axis0), as the node shown
        for name, t in cansimple.templates(fw).items():
            c = t.moved(cansimple.frame_id(node, t.frame_id),
                        senders=tuple(axis if n == "ODrive_Axis0" else n for n in t.senders),
                        receivers=tuple(axis if n == "ODrive_Axis0" else n for n in t.receivers))
            # the period holocart's emulated axis uses (the config's default), not the DBC's
            field = cansimple.CYCLIC[fw].get(name)
            c.cycle_time_ms = (getattr(defaults, field) or None) if field else None
            if field:
                c.attributes["HcRate"] = f"drivers.odrive.{field}"
            codecs.append(c)
        proto = Protocol.from_codecs(codecs)
        source = ", ".join(p.name for p in cansimple.dbc_paths(fw))
        what = (f"ODrive CAN Simple, firmware {fw}, node {node} (id = node_id << 5 | cmd_id; "
                "every value little-endian, floats IEEE float32); ")
    else:
        try:
            proto = protocol(str(path) if path else None)
        except (OSError, ValueError, NotImplementedError, cantools.database.Error) as exc:
            raise UsageError(load_error(str(path or DBC_PATH), exc)) from None
    msgs = describe(proto)
    patterns = getattr(args, "message", None)
    if patterns:
        msgs = [m for m in msgs if any(fnmatch.fnmatchcase(m["name"], p) for p in patterns)]
        if not msgs:   # a pattern that names nothing is a mistake in the command, not a finding
            raise UsageError(f"dbc: --message {', '.join(patterns)}: no message of {source} matches")
    if getattr(args, "json", False):
        json.dump({"dbc": source, "profile": profile, "messages": msgs}, sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    header = (f"{source}: {what}{len(msgs)} frames, classic CAN, "
              f"{'11/29' if any(m['extended'] for m in msgs) else '11'}-bit ids (lower id wins arbitration); "
              f"bits = frame length unstuffed..worst-case stuffed\n")
    sys.stdout.write(format_table(msgs, layout=getattr(args, "layout", False),
                                  comments=getattr(args, "comments", False), header=header))
    return 0
