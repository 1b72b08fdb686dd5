"""Spoofing and flooding from a third process on a real SocketCAN bus (vcan0, inside User-Mode Linux).

The controller and the drivers run as `holocart controller` / `holocart drivers` processes; a third
python-can process sends (1) in-range setpoints with the controller's own id while the robot
drives, then (2) a short flood of garbage. Verdicts come from the `candump -L` capture (see
tests/rigs.py's VcanRig for the rig and the UML timing notes).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from rigs import FAULT_BIT, FB_STATE, FEEDBACK, PROTO, ST, ST_STATE, UML_CFG, UML_REPORT_TICKS, VcanRig, first_state, holocart_cmd

pytestmark = pytest.mark.vcan

P = PROTO
CFG = UML_CFG                 # the robot the node processes run (the UML overrides of tests/rigs.py)
REPORT_TICKS = UML_REPORT_TICKS

#: a third node: send `frame` (hex) with `id` every `period` s for `for_s` s, or garbage as fast
#: as the interface takes it (ids that are not holocart's and holocart ids with wrong lengths)
THIRD = textwrap.dedent("""
    import random, sys, time
    import can
    chan, mode, for_s = sys.argv[1], sys.argv[2], float(sys.argv[3])
    bus = can.Bus(interface="socketcan", channel=chan)
    rng = random.Random(7)
    end = time.monotonic() + for_s
    n = 0
    if mode == "spoof":
        fid, data, period = int(sys.argv[4], 16), bytes.fromhex(sys.argv[5]), float(sys.argv[6])
        nxt = time.monotonic()
        while time.monotonic() < end:
            bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
            n += 1
            nxt += period
            time.sleep(max(0.0, nxt - time.monotonic()))
    else:
        ids = [int(x, 16) for x in sys.argv[4].split(",")]
        while time.monotonic() < end:
            if rng.random() < 0.5:
                msg = can.Message(arbitration_id=rng.choice(ids), data=rng.randbytes(rng.choice([0, 3, 7])),
                                  is_extended_id=False)
            else:
                msg = can.Message(arbitration_id=rng.randrange(0x400, 0x700), data=rng.randbytes(8),
                                  is_extended_id=False)
            try:
                bus.send(msg)
                n += 1
            except can.CanError:
                time.sleep(0.0005)       # the interface queue is full: that is a flood
    print(n)
    bus.shutdown()
""")


def decoded(cap, name: str, after: float = -1.0, before: float = float("inf")) -> list[tuple[float, dict]]:
    """Like Capture.decoded, but skipping the flood's malformed frames that carry the same id."""
    c = P[name]
    ts, data = cap.by_id.get(c.frame_id, ((), ()))
    return [(t, c.decode(d)) for t, d in zip(ts, data) if after < t < before and len(d) == c.length]


def third_node(rig: VcanRig, *args: str, timeout: float = 120.0) -> int:
    r = subprocess.run([sys.executable, "-c", THIRD, rig.channel, *args], capture_output=True, text=True,
                       timeout=timeout)
    assert r.returncode == 0, r.stderr
    return int(r.stdout.strip())


def test_spoofed_setpoints_then_a_flood_leave_the_robot_at_rest_and_every_node_running(vcan_rig: VcanRig) -> None:
    vcan_rig.start(drivers=True)
    cap = vcan_rig.cap
    twist = vcan_rig.spawn("twist", [*holocart_cmd(), "twist", "0.3", "0", "0", "--for", "60", "--bus", vcan_rig.bus,
                                "--rate", "20"])
    assert twist.poll() is None
    t_active, _ = cap.wait_for("ControllerState ACTIVE", lambda: first_state(
        cap, -1.0, lambda v: v["state"] == ST_STATE["ACTIVE"]))
    cap.wait_for("the robot under way", lambda: any(v["x"] > 0.1 for _, v in cap.decoded("OdomPose")))

    # 1. in-range setpoints (10 rad/s on slots 0 and 1) with the controller's own id, 100 Hz, 1.5 s
    sp = P["WheelSetpoints_0"]
    data = sp.encode({"speed_0": 10.0, "speed_1": 10.0}).hex()
    sent = third_node(vcan_rig, "spoof", "1.5", f"{sp.frame_id:x}", data, "0.01")
    assert sent > 50
    t_spoof = cap.wait_for("a spoofed frame", lambda: next(
        (t for t, v in cap.decoded(sp.name) if abs(v["speed_0"] - 10.0) < 1e-9), None))
    t_fault, fault = cap.wait_for("ControllerState FAULT with the id clash bit", lambda: first_state(
        cap, t_spoof, lambda v: v["state"] == ST_STATE["FAULT"] and v["fault"] & FAULT_BIT["ID_CLASH"]))
    # reported within a state period of controller ticks (counted on the setpoint group the
    # spoofer does not use, so that a stalled machine sends fewer ticks instead of failing)
    ticks = len(cap.decoded("WheelSetpoints_1", t_spoof, t_fault))
    assert ticks <= REPORT_TICKS + 1, f"the clash was reported {ticks} controller ticks after it"
    assert fault["id_clashes"] > 0
    qs = P.value("DriverCommand", "command", "QUICK_STOP")
    assert any(v["command"] == qs for _, v in cap.decoded("DriverCommand", t_spoof))
    spoof_end = max(t for t, v in cap.decoded(sp.name) if abs(v["speed_0"] - 10.0) < 1e-9)
    # the drivers brake and then ignore every setpoint, the spoofer's included: at rest, disabled
    settle = 1.0
    for name in FEEDBACK:
        late = cap.decoded(name, t_fault + settle, spoof_end)
        assert late, f"no {name} frames while the spoofer was still sending"
        assert all(abs(v["speed"]) < 0.2 and v["state"] == FB_STATE["DISABLED"] for _, v in late), \
            f"{name}: {[v for _, v in late if abs(v['speed']) >= 0.2][:3]}"
    vcan_rig.stop("twist")

    # 2. a short flood of garbage: afterwards every node still runs and the robot is at rest
    ids = ",".join(f"{c.frame_id:x}" for c in P if c.length > 0)
    before = decoded(cap, ST.name)[-1]
    n = third_node(vcan_rig, "flood", "1.5", ids)
    assert n > 500
    t_flood_end = cap.wait_for("frames after the flood", lambda: decoded(cap, ST.name)[-1][0])
    cap.wait_for("two seconds of frames after the flood",
                 lambda: (decoded(cap, ST.name)[-1][0] or 0) > t_flood_end + 2.0)
    vcan_rig.check_alive()
    for name in FEEDBACK:   # never a made-up speed from an aliased encoder count
        frames = decoded(cap, name, t_fault + settle)
        assert frames and all(abs(v["speed"]) < 0.2 for _, v in frames), \
            f"{name}: {[v for _, v in frames if abs(v['speed']) >= 0.2][:3]}"
    # the controller counted what it refused, and is latched (FAULT since the clash, never cleared)
    states = decoded(cap, ST.name, before[0])
    assert any(v["rejected"] != before[1]["rejected"] for _, v in states)
    assert all(v["state"] == ST_STATE["FAULT"] for _, v in states)
    for name in ("controller", "drivers"):
        assert vcan_rig.stop(name) == 0, vcan_rig.output(name)
        assert "Traceback" not in vcan_rig.output(name), vcan_rig.output(name)
    vcan_rig.stop_capture()
    assert CFG.controller.loop_rate_hz == 100   # (the UML overrides of tests/rigs.py)


def test_reset_enable_after_an_estop_brings_the_robot_back(vcan_rig: VcanRig) -> None:
    """`holocart reset --enable` sends RESET and ENABLE back to back: the drivers' feedback sent
    before they saw CLEAR_ERRORS still says FAULT, and must not re-latch the controller."""
    vcan_rig.start(drivers=True)
    cap = vcan_rig.cap
    vcan_rig.cli("twist", "0.2", "0", "0", "--for", "0.5", "--bus", vcan_rig.bus, "--rate", "20")
    vcan_rig.cli("estop", "--bus", vcan_rig.bus)
    t_estop = cap.wait_for("the EStop frame", lambda: next((t for t, _ in cap.decoded("EStop")), None))
    cap.wait_for("every driver in FAULT", lambda: all(
        any(v["state"] == FB_STATE["FAULT"] for _, v in cap.decoded(n, t_estop)) for n in FEEDBACK))
    vcan_rig.cli("reset", "--enable", "--bus", vcan_rig.bus)
    cmds = cap.wait_for("RESET and ENABLE", lambda: (lambda c: c if len(c) >= 3 else None)(
        cap.decoded("ControllerCommand")))
    t_enable = cmds[-1][0]
    assert [v["command"] for _, v in cmds[-2:]] == [P.value("ControllerCommand", "command", n)
                                                     for n in ("RESET", "ENABLE")]
    t_active, _ = cap.wait_for("ControllerState ACTIVE after the recovery", lambda: first_state(
        cap, t_enable, lambda v: v["state"] == ST_STATE["ACTIVE"]))
    # and it stays there: a second of state frames without a fault
    cap.wait_for("a second of state frames", lambda: (cap.decoded(ST.name) or [(0, 0)])[-1][0] > t_active + 1.0)
    after = cap.decoded(ST.name, t_active)
    assert all(v["state"] == ST_STATE["ACTIVE"] and v["fault"] == 0 for _, v in after), after[:3]
    for name in FEEDBACK:
        assert cap.decoded(name, t_active + 0.5)[-1][1]["state"] == FB_STATE["ENABLED"]
    vcan_rig.stop_capture()
