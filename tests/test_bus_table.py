"""`holocart dbc` (bus/table.py): the frame table straight from the DBC."""

from __future__ import annotations

import json
import subprocess
import sys

import argparse

from holocart.sim.cli import dbc as table
from holocart.bus.codec import protocol
from holocart.bus.dbc import database
from holocart.sim.cli.dbc import describe


def main(argv: list[str]) -> int:
    """`holocart dbc ARGS` through bus.table alone (the CLI's own wiring is tested below)."""
    assert argv[0] == "dbc"
    parser = argparse.ArgumentParser(prog="holocart dbc")
    table.add_arguments(parser)
    return table.run(parser.parse_args(argv[1:]))


def test_text_table_lists_every_frame(capsys):
    assert main(["dbc"]) == 0
    out = capsys.readouterr().out
    db = database()
    for m in db.messages:
        assert f"0x{m.frame_id:03X}  {m.name}" in out
        for s in m.signals:
            assert s.name in out
    assert "0|24@1+" in out and "wraps modulo 2^24" in out  # DriverFeedback position
    assert "[-65.536 .. 65.534]" in out and "rad/s" in out and "0.002" in out
    assert "every 2 ms (drivers.feedback_rate_hz)" in out and "on event" in out
    assert "0=DISABLED, 1=ENABLED, 2=FAULT" in out


def test_json_matches_the_dbc(capsys):
    assert main(["dbc", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    db = database()
    assert len(data["messages"]) == len(db.messages)
    by_name = {m["name"]: m for m in data["messages"]}
    for m in db.messages:
        row = by_name[m.name]
        assert row["id"] == m.frame_id and row["dlc"] == m.length and row["senders"] == list(m.senders)
        for s, js in zip(m.signals, row["signals"]):
            assert (js["name"], js["start"], js["length"], js["scale"], js["offset"]) == \
                (s.name, s.start, s.length, s.scale, s.offset)
            assert (js["minimum"], js["maximum"], js["unit"]) == (s.minimum, s.maximum, s.unit or "")
    assert by_name["TwistCommand"]["bits_worst"] == 135


def test_filter_layout_and_missing_dbc(capsys, tmp_path):
    assert main(["dbc", "-m", "DriverFeedback_3", "--layout"]) == 0
    out = capsys.readouterr().out
    assert "DriverFeedback_3" in out and "DriverFeedback_2" not in out
    assert "ddddcccc" in out  # byte 6: state (bits 52..55) above current's top bits
    from holocart.sim.cli.main import main as cli     # bad input: one line, exit 2

    assert cli(["dbc", "-m", "Nope*"]) == 2            # (a pattern matching nothing)
    assert cli(["dbc", "--dbc", str(tmp_path / "missing.dbc")]) == 2
    err = capsys.readouterr().err
    assert "Nope*" in err and "missing.dbc" in err and err.count("\n") == 2  # one line each


def test_layout_bits_cover_signals_exactly():
    for m in describe(protocol()):
        for s in m["signals"]:
            assert s["bits"][1] - s["bits"][0] + 1 == s["length"]


def test_holocart_dbc_through_the_cli():
    proc = subprocess.run([sys.executable, "-m", "holocart.sim.cli.main", "dbc", "-m", "EStop"], capture_output=True,
                          text=True)
    assert proc.returncode == 0, proc.stderr
    assert "0x000  EStop" in proc.stdout
