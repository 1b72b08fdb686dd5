"""`holocart dbc` on bad input: a DBC that is not one, a pattern that names nothing, options of
another profile; each one line on stderr and exit 2. And the ODrive table says whose frames it shows."""

from __future__ import annotations

import json

import pytest

from holocart.sim.cli.main import main

SIGNAL_TOO_LONG = 'VERSION ""\n\nBU_: X\n\nBO_ 1 A: 8 X\n SG_ s : 0|70@1+ (1,0) [0|0] "" X\n'


def refused(capsys, *argv) -> str:
    """Run `holocart dbc ARGV`: exit 2, nothing on stdout, one line on stderr (returned)."""
    assert main(["dbc", *argv]) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) == 1, err
    return err.strip()


@pytest.mark.parametrize("text, says", [
    ("", "{path}: empty file, not a DBC"),
    ("   \n\n", "{path}: empty file, not a DBC"),
    ('VERSION ""\nthis is not\x01 a DBC\n', "{path}:2:12: not a DBC: invalid syntax"),
    (SIGNAL_TOO_LONG, "{path}: not a valid DBC: The signal s does not fit in message A."),
])
def test_a_file_that_is_not_a_dbc_is_one_line_naming_it(tmp_path, capsys, text, says):
    path = tmp_path / "x.dbc"
    path.write_text(text)
    assert refused(capsys, "--dbc", str(path)) == "holocart: " + says.format(path=path)


def test_a_dbc_that_cannot_be_read_is_one_line(tmp_path, capsys):
    assert refused(capsys, "--dbc", str(tmp_path / "none.dbc")) == \
        f"holocart: {tmp_path / 'none.dbc'}: cannot read: No such file or directory"


@pytest.mark.parametrize("profile", [[], ["--profile", "odrive"]])
def test_a_message_pattern_that_matches_nothing_is_bad_input(capsys, profile):
    err = refused(capsys, *profile, "-m", "Nope*", "-m", "Nor*")
    assert err.startswith("holocart: dbc: --message Nope*, Nor*: no message of ") and err.endswith(" matches")


@pytest.mark.parametrize("argv, says", [
    (["--node", "3"], "--node 3"),
    (["--firmware", "0.5"], "--firmware 0.5"),
    (["--node", "0", "--firmware", "0.6", "--json"], "--node 0 and --firmware 0.6"),
    (["--profile", "holocart", "--node", "1"], "--node 1"),
])
def test_odrive_options_without_the_odrive_profile_are_refused(capsys, argv, says):
    assert refused(capsys, *argv) == f"holocart: dbc: {says}: only with --profile odrive"


def test_the_odrive_table_names_the_node_it_shows_as_sender(capsys):
    assert main(["dbc", "--profile", "odrive", "--node", "3"]) == 0
    out = capsys.readouterr().out
    assert "ODrive_Axis0" not in out
    hb = next(l for l in out.splitlines() if " Heartbeat " in l)
    assert hb.startswith("0x061 ") and "from ODrive_Axis3 " in hb
    assert main(["dbc", "--profile", "odrive", "--node", "3", "--json", "-m", "Set_Input_Vel", "-m", "Address"]) == 0
    msgs = {m["name"]: m for m in json.loads(capsys.readouterr().out)["messages"]}
    assert msgs["Set_Input_Vel"]["senders"] == ["Master"] and msgs["Set_Input_Vel"]["receivers"] == ["ODrive_Axis3"]
    assert msgs["Address"]["senders"] == ["Master", "ODrive_Axis3"]
    # node 0 reads as ODrive's own DBC
    assert main(["dbc", "--profile", "odrive", "-m", "Heartbeat"]) == 0
    assert "from ODrive_Axis0 " in capsys.readouterr().out
