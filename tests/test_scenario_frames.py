"""Scenarios that name frames by what they carry (`frames:`, `wheels:`, `setpoint_rad_s:`), so one
file runs on every drivers protocol: which ids a name stands for on holocart's wire and on ODrive's,
the frames a rogue setpoint becomes, and one-line errors for what does not make sense."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from holocart.bus.codec import protocol
from holocart.firmware.config import load_robot
from holocart.firmware.errors import ConfigError
from holocart.firmware.profiles import driver_client
from holocart.sim.bench.scenario import event_slots, load_scenario

ROOT = Path(__file__).resolve().parents[1]
MECANUM = ROOT / "configs" / "mecanum4.yaml"
ODRIVE = ROOT / "configs" / "mecanum4_odrive.yaml"

HEAD = "name: t\nphases:\n  - {name: p, for_s: 1.0, twist: [0.1, 0, 0]}\nevents:\n"


def _scenario(tmp_path, event: str, robot):
    p = tmp_path / "s.yaml"
    p.write_text(HEAD + f"  - {event}\n")
    return load_scenario(p, robot)


def test_frame_kinds_are_the_robots_ids_on_each_protocol():
    h, o = load_robot(MECANUM), load_robot(ODRIVE)
    p = protocol()
    hc, oc = driver_client(h), driver_client(o)
    # holocart: wheel slot 1 (node 2) rides in WheelSetpoints_0; its own feedback and heartbeat
    assert hc.frame_ids(h, "setpoint", 1) == (p["WheelSetpoints_0"].frame_id,)
    assert hc.frame_ids(h, "feedback", 1) == (p["DriverFeedback_2"].frame_id,)
    assert hc.frame_ids(h, "heartbeat", 3) == (p["DriverHeartbeat_4"].frame_id,)
    # ODrive: node 1's Set_Input_Vel, Get_Encoder_Estimates, Heartbeat (node_id << 5 | cmd)
    assert oc.frame_ids(o, "setpoint", 1) == (1 << 5 | 0x0D,)
    assert oc.frame_ids(o, "feedback", 1) == (1 << 5 | 0x09,)
    assert oc.frame_ids(o, "heartbeat", 3) == (3 << 5 | 0x01,)


def test_a_rogue_setpoint_is_the_protocols_setpoint_frames():
    h, o = load_robot(MECANUM), load_robot(ODRIVE)
    # holocart: wheels 0..2 are in both packed frames; every speed slot at 40 rad/s, torques 0
    msgs = driver_client(h).setpoint_messages(h, [0, 1, 2], 40.0)
    assert [(m.arbitration_id, bytes(m.data).hex()) for m in msgs] == [(0x010, "204e0000204e0000"),
                                                                        (0x011, "204e0000204e0000")]
    # ODrive: one Set_Input_Vel per axis in its own turns/s and direction (front_right is inverted)
    msgs = driver_client(o).setpoint_messages(o, [1, 0], 10.0)
    turns = 10.0 * 19.0 / (2 * 3.141592653589793)
    assert [m.arbitration_id for m in msgs] == [0x00D, 0x02D]
    assert struct.unpack("<ff", bytes(msgs[0].data)) == pytest.approx((turns, 0.0), rel=1e-6)
    assert struct.unpack("<ff", bytes(msgs[1].data)) == pytest.approx((-turns, 0.0), rel=1e-6)


def test_wheels_name_slots_by_name_role_or_index(tmp_path):
    o = load_robot(ODRIVE)
    sc = _scenario(tmp_path, "{at_s: 0.1, do: drop, frames: [feedback], wheels: [rear_left, 0, front_right, 0]}", o)
    assert event_slots(sc.events[0], o) == [2, 0, 1]
    sc = _scenario(tmp_path, "{at_s: 0.1, do: drop, frames: [feedback, heartbeat]}", o)
    assert event_slots(sc.events[0], o) == [0, 1, 2, 3]


@pytest.mark.parametrize("event, message", [
    ("{at_s: 0.1, do: drop, frames: [feedback], wheels: [nosuch]}", "events[0].wheels[0]: no wheel 'nosuch'"),
    ("{at_s: 0.1, do: drop, wheels: [0]}", "`wheels:` says whose `frames:` are meant"),
    ("{at_s: 0.1, do: estop, frames: [feedback]}", "`frames:` and `wheels:` name frames for the bus faults"),
    ("{at_s: 0.1, do: inject}", "'inject' needs `frame_id:` and `data:` (hex), or `setpoint_rad_s:`"),
    ("{at_s: 0.1, do: inject, setpoint_rad_s: 1.0, frame_id: 0x10, data: '00'}", "'inject' needs"),
    ("{at_s: 0.1, do: inject, setpoint_rad_s: 1.0, frames: [feedback]}", "'inject' sends setpoint frames only"),
    ("{at_s: 0.1, do: drop, setpoint_rad_s: 1.0}", "`setpoint_rad_s:` is for 'inject' only"),
    ("{at_s: 0.1, do: drop, frames: [odometry]}", "events[0].frames[0]"),
])
def test_bad_frame_references_are_one_line_errors(tmp_path, event, message):
    with pytest.raises(ConfigError) as e:
        _scenario(tmp_path, event, load_robot(ODRIVE))
    text = str(e.value)
    assert message in text and "\n" not in text and text.startswith(str(tmp_path / "s.yaml") + ":")
