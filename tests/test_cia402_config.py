"""drivers.protocol cia402 in a robot file and in `holocart check`: node ids 1..127 and channels,
the EDS, the id collisions with CANopen's services, and the bus budget per SYNC period."""

from __future__ import annotations

import pytest

from holocart.bus.budget import static_budget
from holocart.bus.idmap import id_map
from holocart.firmware.config import load_robot
from holocart.firmware.errors import ConfigError
from holocart.sim.cli.main import main

CFG = "configs/mecanum4_cia402.yaml"
DUAL = "configs/mecanum4_zlac.yaml"


@pytest.mark.parametrize("override,where,reason", [
    ("wheels.0.node_id=0", "wheels[0].node_id", "node id 0 is not a CANopen node id (1..127)"),
    ("wheels.0.node_id=128", "wheels[0].node_id", "must be <= 127"),
    ("wheels.1.channel=2", "wheels[1].channel", "the drives have 1 channel(s) per node"),
    ("wheels.1.node_id=127", "wheels[1].node_id", "node id 127 is the master's"),
    ("drivers.cia402.eds=nowhere/drive.eds", "drivers.cia402.eds", "no such EDS file: nowhere/drive.eds"),
    ("drivers.cia402.eds=configs/eds", "drivers.cia402.eds", "configs/eds is a directory, not an EDS file"),
    ("drivers.cia402.mode=profile_position", "drivers.cia402.mode", "must be one of"),
    ("drivers.cia402.heartbeat_consumer_ms=50", "drivers.cia402.heartbeat_consumer_ms",
     "must be longer than master_heartbeat_ms 100"),
    ("bus.host_id_base=0x100", "bus.host_id_base", "has the id of CANopen TIME 0x100"),
    ("wheels.3.node_id=124", "wheels[3].node_id", "has the id of CANopen RPDO2 of node 124"),
])
def test_a_bad_cia402_setting_is_one_line_naming_the_field(override, where, reason):
    with pytest.raises(ConfigError) as e:
        load_robot(CFG, [override])
    text = str(e.value)
    assert "\n" not in text and f": {where}: " in text and reason in text, text


def test_channels_belong_to_cia402_and_a_node_channel_pair_is_used_once():
    with pytest.raises(ConfigError, match=r"wheels\[1\]\.channel: channel 2: only CANopen"):
        load_robot("configs/mecanum4.yaml", ["wheels.1.channel=2"])
    with pytest.raises(ConfigError, match=r"wheels\[1\]\.node_id: duplicate CAN node id 1 \(also wheels\[0\]\)"):
        load_robot(DUAL, ["wheels.1.channel=1"])


def test_the_shipped_robots_load_with_canopens_ids_claimed_and_no_collision():
    for path, nodes in ((CFG, [1, 2, 3, 4]), (DUAL, [1, 2])):
        cfg = load_robot(path)
        m = id_map(cfg)
        assert m.collisions == () and m.host_base == 0x07C
        spans = {(c.lo, c.what.split(" (")[0]) for c in m.claims}
        for n in nodes:
            assert (0x080 + n, f"CANopen EMCY of node {n}") in spans
            assert (0x700 + n, f"CANopen heartbeat of node {n}") in spans
        assert (0x000, "CANopen NMT") in spans and (0x080, "CANopen SYNC") in spans


def test_the_budget_counts_sync_pdos_and_heartbeats_and_says_what_sync_period_fits():
    b = static_budget(load_robot(CFG))
    rows = {r.name: r for r in b.rows}
    assert rows["SYNC"].rate_hz == 100 and rows["SYNC"].dlc == 0
    assert rows["RPDO1"].dlc == 6 and len(rows["RPDO1"].messages) == 4
    assert rows["TPDO1"].dlc == 7 and rows["TPDO2"].dlc == 6
    assert "WheelSetpoints" not in rows and "DriverFeedback" not in rows      # holocart's frames are not sent
    assert any("shortest SYNC period at 100 %" in n for n in b.notes)
    # four drives with three PDOs each at a 1 kHz SYNC do not fit 1 Mbit/s: refused, with the fix
    with pytest.raises(ConfigError, match="worst-case load .* > 100 %.*lengthen drivers.cia402.sync_period_ms"):
        load_robot(CFG, ["drivers.cia402.sync_period_ms=1"])
    # a 2 ms period fits (under the 70 % design limit it warns): what the notes promise
    fit = [n for n in b.notes if "at 100 %" in n][0]
    shortest_ms = float(fit.split(": ")[1].split(" ms")[0])
    assert 1.0 < shortest_ms < 2.0
    load_robot(CFG, [f"drivers.cia402.sync_period_ms={shortest_ms * 1.05:.3f}"])
    # the dual-axis robot needs half the nodes: fewer frames per period
    d = static_budget(load_robot(DUAL))
    assert d.frames_per_s < b.frames_per_s


def test_holocart_check_prints_the_canopen_id_map_and_the_sync_budget(capsys):
    assert main(["check", DUAL]) == 0
    out = capsys.readouterr().out
    assert "per SYNC period (10 ms)" in out and "0x77F         drivers  CANopen heartbeat of the master" in out
    assert "no id collisions" in out
    assert "   1 front_right   1.2 " in out          # the wheel table names node and channel


def test_an_unreadable_eds_is_one_line_and_exit_2_from_check(tmp_path, capsys):
    bad = tmp_path / "drive.eds"
    bad.write_text("[1000]\nObjectType=banana\n")
    assert main(["check", CFG, "--set", f"drivers.cia402.eds={bad}"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"holocart: {bad}: not a readable EDS") and "\n" not in err


# --- an EDS that is not holocart's: tests/data/eds/vendor_style_402.eds ----------------------------
#: a drive vendor's kind of EDS (its header says how it differs from configs/eds/holocart402.eds):
#: modes 1 and 3 only, mapping records of 2 entries, no RPDO event timer, heartbeat off by default
VENDOR = "tests/data/eds/vendor_style_402.eds"
VENDOR_SETS = ["--set", f"drivers.cia402.eds={VENDOR}", "--set", "drivers.cia402.mode=profile_velocity",
               "--set", "drivers.cia402.velocity_units_per_rad_s=1814.3663"]     # 0.1 rpm of the motor


def without(text: str, *sections: str) -> str:
    """The EDS text without these objects (each `[XXXX]` section and its `[XXXXsubN]` ones)."""
    keep = []
    drop = False
    for line in text.splitlines(keepends=True):
        if line.startswith("["):
            name = line.strip()[1:-1].upper()
            drop = any(name == s or name.startswith(f"{s}SUB") for s in sections)
        if not drop:
            keep.append(line)
    return "".join(keep)


def test_holocart_check_takes_a_vendor_style_eds_and_packs_the_pdos_into_its_mapping_records(capsys):
    from holocart.firmware.profiles.cia402.client import pdo_layout

    assert main(["check", CFG, *VENDOR_SETS]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line.split() for line in out.splitlines() if line.startswith(("TPDO", "RPDO"))}
    # TPDO1's record has 2 entries: statusword + mode display; velocity and position in TPDO2, torque in TPDO3
    assert {k: v[4] for k, v in rows.items()} == {"RPDO1": "6", "TPDO1": "3", "TPDO2": "8", "TPDO3": "2"}
    cfg = load_robot(CFG, VENDOR_SETS[1::2])
    plan = pdo_layout(cfg)[0]
    assert [(cob, [e[0] for e in ents]) for cob, ents in plan.tpdos] == [
        (0x181, [0x6041, 0x6061]), (0x281, [0x606C, 0x6064]), (0x381, [0x6077])]
    assert [(cob, [e[0] for e in ents]) for cob, ents in plan.rpdos] == [(0x201, [0x6040, 0x60FF])]


@pytest.mark.parametrize("change,sets,reason", [
    (None, ["drivers.cia402.mode=cyclic_sync_velocity"],
     "0x6502 supported drive modes 0x00000005 lacks mode 9 (cyclic synchronous velocity), which "
     "drivers.cia402.mode asks for; the drive has 1 profile position, 3 profile velocity"),
    (("60FF",), [], "the EDS lacks 0x60FF target velocity (a CiA 402 velocity drive needs them)"),
    (("1801", "1802", "1803", "1A01", "1A02", "1A03"), [],
     "node 1 needs 1 RPDOs and 3 TPDOs (mapping records of [2, 2, 2, 2] and [2] entries), the EDS has 4 and 1"),
])
def test_check_names_what_a_vendor_style_eds_lacks_in_one_line(tmp_path, capsys, change, sets, reason):
    eds = VENDOR
    if change is not None:
        eds = tmp_path / "drive.eds"
        eds.write_text(without(open(VENDOR).read(), *change))
    args = ["--set", f"drivers.cia402.eds={eds}", "--set", "drivers.cia402.mode=profile_velocity"]
    assert main(["check", CFG, *args, *[a for s in sets for a in ("--set", s)]]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith(f"holocart: {eds}: ") and reason in err, err
