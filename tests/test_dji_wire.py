"""The DJI C620 / C610 wire: golden frames from the published layout (DJI's C620 / C610 user guides;
the decoding formulas of rm-controls/rm_control's can_bus.cpp, restated here, not copied), in both
directions, through holocart's codecs compiled from bus/dji/*.dbc and through cantools reading the
same DBCs; the config's DJI block and its refusals.

Layout restated: 0x200 = currents of ESC ids 1-4, 0x1FF = ids 5-8, each a big-endian int16 in
bytes 2k..2k+1; C620 ±16384 = ±20 A, C610 ±10000 = ±10 A. Feedback 0x200 + id: bytes 0-1 rotor
angle 0..8191 (one rotor turn), 2-3 rotor rpm (int16), 4-5 torque current (the command's
scale), 6 temperature °C, all big-endian. rm_control: angle × 2π/8192, rpm × 2π/60, current ×
20/16384 (C620).
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import cantools
import pytest

from holocart.bus import djiesc
from holocart.firmware.config import load_robot
from holocart.firmware.errors import ConfigError, ProtocolError
from holocart.sim.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "mecanum4_dji.yaml"


def rm_control_feedback(data: bytes, amps_per_lsb: float) -> tuple[float, float, float, int]:
    """rm_control's decoding of a feedback frame, restated: (rotor rad, rotor rad/s, A, °C)."""
    angle, rpm, cur, temp = struct.unpack(">HhhB", data[:7])
    return angle * 2 * math.pi / 8192, rpm * 2 * math.pi / 60, cur * amps_per_lsb, temp


# --- command frames ------------------------------------------------------------------------------

@pytest.mark.parametrize("esc_id, frame_id", [(1, 0x200), (4, 0x200), (5, 0x1FF), (8, 0x1FF)])
def test_each_esc_id_has_its_command_frame_and_byte_pair(esc_id, frame_id):
    c = djiesc.command_codec("c620", esc_id)
    assert c.frame_id == frame_id and c.length == 8
    vals = [0.0] * 4
    vals[djiesc.command_slot("c620", esc_id)] = 20.0
    data = c.encode_seq(vals)
    k = (esc_id - 1) % 4
    assert data == bytes(2 * k) + b"\x40\x00" + bytes(6 - 2 * k)   # 16384, big-endian, at bytes 2k..2k+1


def test_c620_command_golden_frame_both_directions():
    c = djiesc.command_codec("c620", 1)
    currents = [20.0, -20.0, 1.0, -0.5]
    data = c.encode_seq(currents)
    # 1 A = 819.2 LSB -> 819; -0.5 A = -409.6 -> -410
    assert data == struct.pack(">hhhh", 16384, -16384, 819, -410)
    assert data.hex() == "4000c0000333fe66"
    back = c.decode_seq(data)
    assert back == pytest.approx((20.0, -20.0, 819 * 20 / 16384, -410 * 20 / 16384), abs=1e-12)


def test_c610_command_golden_frame_both_directions():
    c = djiesc.command_codec("c610", 6)
    assert c.frame_id == 0x1FF
    data = c.encode_seq([0.0, 10.0, -10.0, 2.5])        # ESC ids 5, 6, 7, 8
    assert data == struct.pack(">hhhh", 0, 10000, -10000, 2500)
    assert c.decode_seq(bytes.fromhex("0000d8f000010000")) == pytest.approx((0.0, -10.0, 0.001, 0.0))


def test_a_current_beyond_the_esc_range_saturates_and_is_flagged():
    c = djiesc.command_codec("c620", 1)
    data, saturated = c.encode_seq_checked([25.0, -99.0, 0.0, 0.0])
    assert saturated and data[:4] == struct.pack(">hh", 16384, -16384)
    data, saturated = djiesc.command_codec("c610", 1).encode_seq_checked([10.5, 0.0, 0.0, 0.0])
    assert saturated and data[:2] == struct.pack(">h", 10000)
    assert not c.encode_seq_checked([20.0, -20.0, 0.0, 0.0])[1]


# --- feedback frames -----------------------------------------------------------------------------

def test_feedback_golden_frame_decodes_as_rm_control_decodes_it():
    c = djiesc.feedback_codec("c620", 3)
    assert c.frame_id == 0x203 and c.length == 8
    data = bytes.fromhex("1fff fc18 e000 2400".replace(" ", ""))   # 8191, -1000 rpm, -8192, 36 °C
    angle, rpm, amps, temp = c.decode_seq(data)
    assert (angle, rpm, temp) == (8191, -1000, 36)
    assert amps == pytest.approx(-10.0)
    rad, rad_s, a, t = rm_control_feedback(data, 20 / 16384)
    assert rad == pytest.approx(angle * 2 * math.pi / 8192) and rad_s == pytest.approx(-1000 * 2 * math.pi / 60)
    assert a == pytest.approx(amps) and t == temp


def test_feedback_encodes_to_the_published_bytes_negative_rpm_included():
    c = djiesc.feedback_codec("c620", 1)
    data = c.encode_seq([4096, -9254, 5.0, 41])
    assert data == struct.pack(">HhhBx", 4096, -9254, 4096, 41)
    assert c.decode_seq(data) == pytest.approx((4096, -9254, 5.0, 41))


def test_the_13_bit_angle_wraps_on_encode_and_ignores_the_top_bits_on_decode():
    c = djiesc.feedback_codec("c620", 1)
    for angle, raw in ((8191, 8191), (8192, 0), (8193, 1), (3 * 8192 + 5, 5), (-1, 8191)):
        data, saturated = c.encode_seq_checked([angle, 0, 0.0, 25])
        assert struct.unpack(">H", data[:2])[0] == raw and not saturated
    assert c.decode_seq(b"\xff\xff" + bytes(6))[0] == 8191      # 13 bits: the top three are not the angle


def test_cantools_reading_the_same_dbc_agrees_with_holocarts_codecs():
    for esc in djiesc.ESC_TYPES:
        db = cantools.database.load_file(str(djiesc.dbc_path(esc)), strict=True)
        for esc_id in djiesc.ESC_IDS:
            c = djiesc.command_codec(esc, esc_id)
            vals = [0.25 * (i + 1) * (-1) ** i for i in range(4)]
            ref = db.get_message_by_frame_id(c.frame_id)
            assert c.encode_seq(vals) == ref.encode(dict(zip(c.signal_names, vals)))
            f = djiesc.feedback_codec(esc, esc_id)
            data = bytes.fromhex("0a0bff38fc000000")
            dec = db.get_message_by_frame_id(f.frame_id).decode(data, decode_choices=False)
            assert f.decode_seq(data) == pytest.approx(tuple(dec[n] for n in f.signal_names))


def test_an_unknown_esc_type_or_id_is_refused():
    with pytest.raises(ProtocolError, match="c630"):
        djiesc.esc_protocol("c630")
    with pytest.raises(ProtocolError, match="1..8"):
        djiesc.command_codec("c620", 9)


# --- config --------------------------------------------------------------------------------------

def test_the_shipped_robot_is_an_m3508_chassis_on_c620s():
    cfg = load_robot(CONFIG)
    d = cfg.drivers.dji
    assert cfg.drivers.protocol == "dji" and d.esc == "c620" and d.feedback_hz == 1000
    assert d.gear_ratio == pytest.approx(3591 / 187)
    assert cfg.motor.gear_ratio == pytest.approx(3591 / 187)
    assert [w.node_id for w in cfg.wheels] == [1, 2, 3, 4]
    assert {w.radius_m for w in cfg.wheels} == {0.07625}          # 152.5 mm Mecanum wheels
    # 482 rpm at the output without load (DJI's figure for the M3508 P19)
    assert cfg.motor.free_speed_rad_s * 60 / (2 * math.pi) == pytest.approx(482, rel=0.01)
    assert cfg.host_id_base == 0


@pytest.mark.parametrize("override, field, reason", [
    ("wheels.0.node_id=9", "wheels[0].node_id", "not a DJI ESC id"),
    ("wheels.0.node_id=0", "wheels[0].node_id", "not a DJI ESC id"),
    ("motor.encoder_cpr=4096", "motor", "8192"),
    ("drivers.dji.esc=c630", "drivers.dji.esc", ""),
    ("drivers.dji.gear_ratio=3591/0", "drivers.dji.gear_ratio", "ratio"),
    ("drivers.dji.on_silence=brake", "drivers.dji.on_silence", ""),
    ("drivers.dji.feedback_hz=2000", "drivers.dji.feedback_hz", "loop_rate_hz"),
])
def test_bad_dji_settings_are_one_line_errors(override, field, reason):
    with pytest.raises(ConfigError) as e:
        load_robot(CONFIG, [override])
    msg = str(e.value)
    assert "\n" not in msg and field in msg and reason in msg


def test_check_refuses_a_feedback_rate_that_cannot_unwrap_the_rotor_at_top_speed(capsys):
    assert main(["check", str(CONFIG), "--set", "drivers.dji.feedback_hz=100"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "drivers.dji.feedback_hz" in err and "cannot unwrap" in err
    assert "1.54 turns between frames" in err and "needs > 308 Hz" in err
    assert main(["check", str(CONFIG), "--set", "drivers.dji.feedback_hz=320"]) == 0
    out = capsys.readouterr().out
    assert "DJI rotor angle: 0.482 rotor turns between feedback frames" in out and "above 308 Hz" in out
    assert main(["check", str(CONFIG)]) == 0
    assert "0.154 rotor turns between feedback frames" in capsys.readouterr().out


def test_check_reports_four_feedback_and_one_command_frame_per_ms(capsys):
    assert main(["check", str(CONFIG), "--json"]) == 0
    import json

    r = json.loads(capsys.readouterr().out)
    rows = {row["name"]: row for row in r["bus_budget"]["rows"]}
    assert rows["Feedback"]["frames_per_s"] == 4000 and rows["Feedback"]["ids"] == [0x201, 0x202, 0x203, 0x204]
    assert rows["Command"]["frames_per_s"] == 1000 and rows["Command"]["ids"] == [0x200]
    assert 50.0 < r["bus_budget"]["worst_pct"] < 70.0
    assert not r["id_map"]["collisions"]
    # ESC ids 5-8: their currents go in 0x1FF
    cfg = load_robot(CONFIG, [f"wheels.{i}.node_id={i + 5}" for i in range(4)])
    from holocart.bus.budget import static_budget

    assert static_budget(cfg).row("Command").ids == (0x1FF,)
    # the same load on a 500 kbit/s bus does not fit: refused
    with pytest.raises(ConfigError, match="worst-case load"):
        load_robot(CONFIG, ["bus.bitrate=500000"])


def test_the_readmes_dji_frame_table_is_what_holocart_dbc_prints(capsys):
    import re

    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("### DJI RoboMaster C620 / C610"):]
    block = re.findall(r"```text\n(.*?)```", section, flags=re.S)[0]
    assert main(["dbc", "--dbc", str(djiesc.dbc_path("c620"))]) == 0
    printed = {line.rstrip() for line in capsys.readouterr().out.splitlines()}
    lines = [line.rstrip() for line in block.splitlines() if line.strip()]
    assert len(lines) >= 8
    assert [line for line in lines if line not in printed] == []
