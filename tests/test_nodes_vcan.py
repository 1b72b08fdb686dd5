"""The controller and driver nodes as separate processes on a real SocketCAN bus (vcan0).

Issue 4: `holocart drivers` and `holocart controller`, unchanged, each in its own process, with
`candump -L` as a third, driven by `holocart twist`; issue 6: the same driven by raw `cansend`
frames only, then a driver process SIGKILLed (feedback-timeout FAULT within the configured
timeout); `holocart estop` / `holocart reset`; a bus that does not exist.

Run inside User-Mode Linux:
``HOLOCART_REQUIRE_VCAN=1 .ci/uml-vcan python3 -m pytest -m vcan tests/test_nodes_vcan.py -q``.

Every id, scale, enum value and fault bit comes from bus/holocart.dbc (``bus.codec.protocol()``)
and every rate and timeout from the robot config loaded with the same ``--set`` overrides the
nodes get (one cansend frame is also worked out by hand and checked against the codec). The
verdicts come from the candump capture and its kernel timestamps, never from the test's own
clock. No fixed sleeps: every wait polls the capture against a deadline (generous: everything is
slow inside UML); the only sleeps pace the cansend stream. Every process is started through the
``vcan_rig`` fixture (tests/rigs.py's VcanRig, with the UML timing notes), which kills
whatever is still running on teardown.
"""

from __future__ import annotations

import bisect
import math
import signal
import socket
import subprocess
import time

import pytest
from rigs import (BROADCAST, CONFIG, DRV_ERR, FAULT_BIT, FB_STATE, FEEDBACK, PROTO, ROOT, SETPOINT_FRAMES, ST, ST_STATE,
                  UML_CFG, UML_REPORT_TICKS, Capture, VcanRig, controller_ticks, first_state, holocart_cmd,
                  last_frame_time)
from vcan_tools import can_utils

pytestmark = pytest.mark.vcan

P = PROTO
#: the robot the node processes run: the reference robot with the UML overrides of tests/rigs.py
CFG = UML_CFG
LOOP_S = 1.0 / CFG.controller.loop_rate_hz
FB_TIMEOUT_S = CFG.controller.feedback_timeout_s
REPORT_TICKS = UML_REPORT_TICKS

#: odometry along the commanded direction: at least this share of speed x wall time (a sign check
#: with a margin: how much of the wall time the drivers' world ran is up to the host)
MIN_PROGRESS = 0.25
LATERAL_TOL_M = 0.03        # |cross-track| drift allowed (y when driving forward, x when sideways)
#: an OdomPose is matched against the encoder positions on the wire in this window before it
#: (the controller integrates the newest positions it has read; a stalled UML delays the reading)
ODOM_WINDOW_S = 0.5
#: drivers' measured speeds, averaged over the settled window, vs their setpoints
TRACK_REL_TOL, TRACK_ABS_TOL = 0.2, 0.2

KIN = CFG.kinematics()
#: the odometry's forward kinematics (rows vx, vy, wz), and the feedback position units
FK_ROWS = [[float(k) for k in row] for row in KIN.pinv]
RAD_PER_COUNT = [2.0 * math.pi / CFG.wheel_motor(i).counts_per_wheel_rev for i in range(len(CFG.wheels))]
POS_HALF = 1 << (P[FEEDBACK[0]].signal("position").length - 1)   # the 24-bit counter wraps


def cansend_arg(name: str, **values) -> str:
    """`cansend` frame text ("ID#DATA") of a DBC message, encoded by the codec."""
    c = P[name]
    return f"{c.frame_id:03X}#{c.encode(values).hex().upper()}"


# --- checks shared by the drives -----------------------------------------------------------------

def check_setpoints(cap: Capture, t0: float, t1: float, expected: list[float]) -> int:
    """Every setpoint frame in (t0, t1) carries `expected` (rad/s per slot) within one wire LSB.
    (How many there are depends on how fast this machine let the controller run: not judged.)"""
    n = 0
    for name, slots in SETPOINT_FRAMES.items():
        frames = cap.decoded(name, t0, t1)
        assert frames, f"no {name} frames in ({t0}, {t1})"
        for t, v in frames:
            for s in slots:
                if s < len(expected):
                    lsb = P[name].signal(f"speed_{s}").scale
                    assert abs(v[f"speed_{s}"] - expected[s]) <= lsb + 1e-9, \
                        f"{name}.speed_{s} = {v[f'speed_{s}']} at {t:.3f}, IK gives {expected[s]:.4f}"
        n += len(frames)
    return n


def check_feedback(cap: Capture, t0: float, t1: float, expected: list[float]) -> None:
    """Every driver reports ENABLED without errors in (t0, t1), tracking its setpoint."""
    for slot, name in enumerate(FEEDBACK):
        frames = cap.decoded(name, t0, t1)
        assert frames, f"no {name} frames in ({t0:.3f}, {t1:.3f})"
        assert all(v["state"] == FB_STATE["ENABLED"] and v["error"] == 0 for _, v in frames), \
            f"{name}: {[v for _, v in frames if v['state'] != FB_STATE['ENABLED'] or v['error']][:3]}"
        mean = sum(v["speed"] for _, v in frames) / len(frames)
        assert abs(mean - expected[slot]) <= TRACK_REL_TOL * abs(expected[slot]) + TRACK_ABS_TOL, \
            f"{name}: mean measured speed {mean:.3f} rad/s, setpoint {expected[slot]:.3f}"


def encoder_poses(cap: Capture) -> list[tuple[float, float, float, float]]:
    """(t, x, y, heading) after each DriverFeedback frame: J+ times every wheel's angle since its
    first frame, the body displacement the encoder positions on the wire imply. The heading is
    what the controller's odometry integrates, whatever the path (it is linear in the wheel
    angles); x and y are, to within the heading times the distance."""
    frames = sorted((t, slot, v["position"]) for slot, name in enumerate(FEEDBACK) for t, v in cap.decoded(name))
    last: list[int | None] = [None] * len(FEEDBACK)
    angle = [0.0] * len(FEEDBACK)
    out = []
    for t, slot, pos in frames:
        prev = last[slot]
        if prev is not None:
            angle[slot] += ((pos - prev + POS_HALF) % (2 * POS_HALF) - POS_HALF) * RAD_PER_COUNT[slot]
        last[slot] = pos
        out.append((t, *(sum(k * a for k, a in zip(row, angle)) for row in FK_ROWS)))
    return out


def check_odometry(cap: Capture, t0: float, t1: float, along: str, speed: float, across: str) -> None:
    """OdomPose in (t0, t1): `along` moves the commanded way (how far in wall-clock time is the
    host's doing: a stalled UML pauses the drivers' world, and the drivers' own speeds, in the
    plant's time, are judged by check_feedback). Every OdomPose of the capture is
    the pose the encoder positions on the wire just before it imply (the heading to the wire's
    resolution, x and y to within what the heading explains). How straight the robot drove in real
    time is up to the host (a stalled UML yaws a sideways Mecanum robot): lockstep tests judge the
    control, this test the controller's logic on a real bus."""
    poses = cap.decoded("OdomPose", t0, t1)
    assert len(poses) >= 2 and poses[-1][0] > poses[0][0], f"{len(poses)} OdomPose frames in ({t0:.3f}, {t1:.3f})"
    (ta, a), (tb, b) = poses[0], poses[-1]
    moved = (b[along] - a[along]) * (1.0 if speed > 0 else -1.0)
    assert moved >= MIN_PROGRESS * abs(speed) * (tb - ta), \
        f"odometry {along} moved {b[along] - a[along]:+.3f} m in {tb - ta:.2f} s, commanded {speed} m/s"
    enc = encoder_poses(cap)
    times = [e[0] for e in enc]
    lsb = {k: P["OdomPose"].signal(k).scale for k in ("x", "y", "heading")}
    worst = 0.0
    for t, v in cap.decoded("OdomPose"):
        worst = max(worst, abs(v["heading"]))
        # the wheel states of the window, and the one that held when it opened (rest before any frame)
        k0 = bisect.bisect_right(times, t - ODOM_WINDOW_S)
        near = ([enc[k0 - 1]] if k0 else [(0.0, 0.0, 0.0, 0.0)]) + enc[k0:bisect.bisect_right(times, t)]

        def miss(e: tuple[float, float, float, float]) -> tuple[float, float]:
            pose = dict(zip(("x", "y", "heading"), e[1:]))
            path = math.sin(worst) * (abs(v["x"]) + abs(v["y"]))   # world vs body frame displacement
            off = [abs(v[k] - pose[k]) - 1.5 * lsb[k] - (path if k != "heading" else 0.0)
                   for k in ("x", "y", "heading")]
            return max(off), off[2]

        best = min(near, key=miss)
        assert miss(best)[0] <= 0.0, (f"OdomPose {v} at {t:.3f}: the encoders on the wire imply at best "
                                      f"x={best[1]:.4f} y={best[2]:.4f} heading={best[3]:.4f}")
        assert abs(v[across]) <= LATERAL_TOL_M + math.sin(worst) * abs(v[along]), \
            f"odometry {across} = {v[across]} at {t:.3f} ({along} {v[along]}, heading up to {worst:.4f})"


def same_twist(v: dict, vx: float, vy: float, wz: float) -> bool:
    """A decoded TwistCommand carries this body twist (to half a wire LSB)."""
    c = P["TwistCommand"]
    return (v["frame"] == P.value(c.name, "frame", "BODY")
            and all(abs(v[k] - want) <= 0.5 * c.signal(k).scale
                    for k, want in (("vx", vx), ("vy", vy), ("wz", wz))))


def settle_time(vx: float, vy: float) -> float:
    """Time from the first twist until the acceleration limit has reached it, plus a few ticks."""
    return (vx * vx + vy * vy) ** 0.5 / CFG.controller.max_linear_accel_m_s2 + 5 * LOOP_S + 0.2


# --- issue 4: the nodes as separate processes, driven by `holocart twist` -----------------------------

def test_nodes_in_separate_processes_drive_a_twist(vcan_rig: VcanRig) -> None:
    vx, for_s, rate = 0.3, 2.0, 20.0
    vcan_rig.start(drivers=True)
    r = vcan_rig.cli("twist", f"{vx}", "0", "0", "--for", f"{for_s:g}", "--bus", vcan_rig.bus, "--rate", f"{rate:g}")
    assert "(0 failed)" in r.stderr, r.stderr
    cap = vcan_rig.cap
    tw_end = cap.wait_for("the last TwistCommand", lambda: last_frame_time(cap, "TwistCommand"))
    # the stream is over: wait until the controller reports the command timeout (the robot stops)
    cap.wait_for("ControllerState.cmd_timeout after the stream",
                 lambda: first_state(cap, tw_end, lambda v: v["cmd_timeout"] == 1))
    for name in ("controller", "drivers"):  # a clean exit on SIGTERM
        assert vcan_rig.stop(name) == 0, vcan_rig.output(name)
        assert "Traceback" not in vcan_rig.output(name), vcan_rig.output(name)
    vcan_rig.stop_capture()

    # the host's frames
    enables = cap.decoded("ControllerCommand")
    assert [v["command"] for _, v in enables] == [P.value("ControllerCommand", "command", "ENABLE")]
    t_enable = enables[0][0]
    twists = cap.decoded("TwistCommand")
    assert len(twists) == round(for_s * rate)
    assert all(same_twist(v, vx, 0.0, 0.0) for _, v in twists), twists[:3]
    t_first, t_last = twists[0][0], twists[-1][0]
    assert t_enable <= t_first

    # lifecycle: INACTIVE before the ENABLE, ACTIVE after it, never a fault
    states = cap.decoded(ST.name)
    assert all(v["fault"] == 0 and v["state"] != ST_STATE["FAULT"] for _, v in states), \
        [v for _, v in states if v["fault"]][:3]
    assert all(v["state"] == ST_STATE["INACTIVE"] for t, v in states if t < t_enable)
    assert first_state(cap, t_enable, lambda v: v["state"] == ST_STATE["ACTIVE"]) is not None
    assert all(v["state"] == ST_STATE["ACTIVE"] for t, v in states if t > t_first + 0.1)

    # before the ENABLE: zero setpoints, drivers DISABLED
    check_setpoints(cap, -1.0, t_enable, [0.0] * len(CFG.wheels))
    for name in FEEDBACK:
        assert all(v["state"] == FB_STATE["DISABLED"] for _, v in cap.decoded(name, before=t_enable))

    # settled: setpoints are the IK of the commanded twist, drivers follow, odometry integrates it
    expected = KIN.ik(vx, 0.0, 0.0)
    w0, w1 = t_first + settle_time(vx, 0.0), t_last
    assert w1 - w0 > 1.0
    check_setpoints(cap, w0, w1, expected)
    check_feedback(cap, w0, w1, expected)
    check_odometry(cap, w0, w1, "x", vx, "y")


# --- issue 6: raw cansend only; then the drivers die ---------------------------------------------------

def test_cansend_drive_sideways_then_driver_loss_faults(vcan_rig: VcanRig) -> None:
    cansend = can_utils("cansend")
    # 12.5 Hz: each cansend start costs ~16 ms of UML's single CPU, which the nodes need too. How
    # evenly this test's own process starts come is the machine's business, not the controller's:
    # its command timeout is raised far above any gap between them (a liveness bound), so the
    # stream keeps the robot driving whatever the pace, and the pace is not judged.
    vy, n, rate = 0.2, 25, 12.5
    cmd_timeout_s = 5.0
    # one frame worked out by hand from the DBC layout: vx = 0, vy = 200 * 0.001 = 0x00C8 (int16
    # little endian in bytes 2-3), wz = 0, frame bit 48 = 0 (BODY), seq = 1 in byte 7
    assert cansend_arg("TwistCommand", vx=0.0, vy=0.2, wz=0.0, frame="BODY", seq=1) == "100#0000C80000000001"
    enable = cansend_arg("ControllerCommand", command="ENABLE")

    vcan_rig.start(drivers=True, controller_sets=(f"controller.command_timeout_s={cmd_timeout_s}",))
    cap = vcan_rig.cap
    subprocess.run([cansend, vcan_rig.channel, enable], check=True, timeout=30)
    t_enable = cap.wait_for("the ENABLE frame", lambda: last_frame_time(cap, "ControllerCommand"))
    t_active, _ = cap.wait_for("ControllerState ACTIVE", lambda: first_state(
        cap, t_enable, lambda v: v["state"] == ST_STATE["ACTIVE"]))

    start = time.monotonic()
    for k in range(n):  # one cansend process per frame, paced at `rate`
        time.sleep(max(0.0, start + k / rate - time.monotonic()))
        frame = cansend_arg("TwistCommand", vx=0.0, vy=vy, wz=0.0, frame="BODY", seq=(k + 1) & 0xFF)
        subprocess.run([cansend, vcan_rig.channel, frame], check=True, timeout=30)
    cap.wait_for(f"{n} TwistCommand frames", lambda: len(cap.decoded("TwistCommand")) >= n)
    twists = cap.decoded("TwistCommand")
    t_first, t_last = twists[0][0], twists[-1][0]
    cap.wait_for("ControllerState echoing the last seq",
                 lambda: first_state(cap, t_last, lambda v: v["last_seq"] == n & 0xFF))
    vcan_rig.check_alive()

    vcan_rig.stop("drivers", signal.SIGKILL)
    t_fault, fault = cap.wait_for("ControllerState FAULT", lambda: first_state(
        cap, t_last, lambda v: v["state"] == ST_STATE["FAULT"]))
    # a few more state frames: the FAULT is latched and nothing else happens
    cap.wait_for("state frames after the FAULT", lambda: len(cap.decoded(ST.name, t_fault)) >= 5)
    assert vcan_rig.stop("controller") == 0, vcan_rig.output("controller")
    vcan_rig.stop_capture()

    # the stream: as sent, every frame in order; the controller never timed it out and stayed
    # ACTIVE without a fault until the kill
    assert all(same_twist(v, 0.0, vy, 0.0) for _, v in twists), twists[:3]
    assert [v["seq"] for _, v in twists] == [(k + 1) & 0xFF for k in range(n)]
    gap = max(b - a for (a, _), (b, _) in zip(twists, twists[1:]))
    assert gap < cmd_timeout_s, f"a {gap:.2f} s gap in this test's own cansend stream"
    assert all(v["cmd_timeout"] == 0 for _, v in cap.decoded(ST.name, t_first + LOOP_S, t_last))
    assert all(v["state"] == ST_STATE["INACTIVE"] and v["fault"] == 0
               for _, v in cap.decoded(ST.name, before=t_enable))
    active = cap.decoded(ST.name, t_active - 1e-6, t_fault)
    assert all(v["state"] == ST_STATE["ACTIVE"] and v["fault"] == 0 for _, v in active), active[:3]

    # sideways to the left (REP-103: +y), x and heading stay near 0
    expected = KIN.ik(0.0, vy, 0.0)
    w0, w1 = t_first + settle_time(0.0, vy), t_last
    check_setpoints(cap, w0, w1, expected)
    check_feedback(cap, w0, w1, expected)
    check_odometry(cap, w0, w1, "y", vy, "x")

    # driver loss: FAULT with exactly the feedback-timeout bit, within the configured timeout
    assert fault["fault"] == FAULT_BIT["FEEDBACK_TIMEOUT"], f"fault bits {fault['fault']:#x}"
    last = {name: cap.decoded(name)[-1][0] for name in FEEDBACK}
    t_last_fb = max(last.values())
    assert not any(cap.decoded(name, after=t_fault) for name in FEEDBACK), "feedback after the kill"
    # within the timeout of the controller's own clock: at most timeout / period ticks (+1 to see
    # the last frame, +1 to detect it is older, + the report) pass between the last feedback
    # frame and the FAULT report; a machine that runs the loop late skips slots and sends fewer
    ticks = controller_ticks(cap, t_last_fb, t_fault)
    limit = round(FB_TIMEOUT_S / LOOP_S) + 2 + REPORT_TICKS
    assert ticks <= limit, \
        f"FAULT reported {ticks} controller ticks after the last DriverFeedback frame; feedback_timeout_s " \
        f"= {FB_TIMEOUT_S * 1e3:g} ms is {round(FB_TIMEOUT_S / LOOP_S)} ticks at {1 / LOOP_S:g} Hz (+{2 + REPORT_TICKS})"
    assert t_fault - min(last.values()) >= FB_TIMEOUT_S - 1e-3, \
        f"FAULT only {(t_fault - min(last.values())) * 1e3:.1f} ms after a driver went silent " \
        f"(feedback_timeout_s = {FB_TIMEOUT_S * 1e3:g} ms)"
    assert all(v["state"] == ST_STATE["FAULT"] and v["fault"] == fault["fault"]
               for _, v in cap.decoded(ST.name, t_fault))
    # in FAULT every setpoint is exactly 0 (a tick after the one that faulted)
    for name, slots in SETPOINT_FRAMES.items():
        after = cap.decoded(name, t_fault)
        assert after and all(v[f"speed_{s}"] == 0.0 for _, v in after for s in slots), after[:3]


# --- holocart estop / reset ------------------------------------------------------------------------

def test_estop_and_reset_commands(vcan_rig: VcanRig) -> None:
    vcan_rig.start(drivers=True)
    cap = vcan_rig.cap
    estop_bit = FAULT_BIT["ESTOP"]

    vcan_rig.cli("estop", "--bus", vcan_rig.bus)
    t_estop = cap.wait_for("the EStop frame", lambda: last_frame_time(cap, "EStop"))
    t_fault, v = cap.wait_for("ControllerState FAULT with the e-stop bit", lambda: first_state(
        cap, t_estop, lambda v: v["state"] == ST_STATE["FAULT"] and v["fault"] & estop_bit))
    assert v["fault"] == estop_bit, f"fault bits {v['fault']:#x}"
    # the drivers got it too: FAULT with their e-stop error bit
    cap.wait_for("DriverFeedback FAULT with the e-stop error", lambda: all(
        any(v["state"] == FB_STATE["FAULT"] and v["error"] & DRV_ERR["ESTOP"]
            for _, v in cap.decoded(n, t_estop))
        for n in FEEDBACK))

    vcan_rig.cli("reset", "--bus", vcan_rig.bus)
    resets = cap.wait_for("the RESET frame", lambda: cap.decoded("ControllerCommand"))
    t_reset, cmd = resets[-1]
    assert cmd["command"] == P.value("ControllerCommand", "command", "RESET")
    t_back, _ = cap.wait_for("ControllerState INACTIVE after the reset", lambda: first_state(
        cap, t_reset, lambda v: v["state"] == ST_STATE["INACTIVE"] and v["fault"] == 0))
    # the controller cleared the drivers' errors: DISABLED, no error bits
    cap.wait_for("DriverFeedback DISABLED without errors", lambda: all(
        any(v["state"] == FB_STATE["DISABLED"] and v["error"] == 0 for _, v in cap.decoded(n, t_reset))
        for n in FEEDBACK))
    cap.wait_for("state frames after the reset", lambda: len(cap.decoded(ST.name, t_back)) >= 5)
    vcan_rig.stop_capture()

    states = cap.decoded(ST.name)
    assert all(v["state"] == ST_STATE["INACTIVE"] and v["fault"] == 0 for t, v in states if t < t_estop)
    assert all(v["state"] == ST_STATE["FAULT"] and v["fault"] == estop_bit
               for t, v in states if t_fault <= t < t_reset)
    assert all(v["state"] == ST_STATE["INACTIVE"] and v["fault"] == 0 for t, v in states if t >= t_back)
    # the reset's side effect on the bus, in the order of the controller's transition table:
    # DriverCommand(all, CLEAR_ERRORS), then (all, DISABLE), before the INACTIVE report
    dcmd = [(v["node"], v["command"]) for _, v in cap.decoded("DriverCommand", t_reset, t_back)]
    assert dcmd == [(BROADCAST, P.value("DriverCommand", "command", "CLEAR_ERRORS")),
                    (BROADCAST, P.value("DriverCommand", "command", "DISABLE"))], dcmd
    assert not cap.decoded("DriverCommand", before=t_reset)  # nothing else commanded the drivers
    # Reported promptly, counted in the controller's own ticks (the e-stop latches in the receive
    # handler, a command in the next tick; then the next ControllerState frame): a stall of the
    # machine (tearing down the holocart process that sent the frame can stall all of UML for
    # ~0.1 s) delays both the ticks and the report, and is not the controller's doing.
    for what, t0, t1 in (("e-stop", t_estop, t_fault), ("reset", t_reset, t_back)):
        ticks = controller_ticks(cap, t0, t1)
        assert ticks <= REPORT_TICKS + 1, f"{what} reported {ticks} controller ticks after its frame"


# --- a bus that does not exist ------------------------------------------------------------------------

def test_missing_interface_is_a_one_line_error(vcan_channel: str) -> None:
    with pytest.raises(OSError):
        socket.if_nametoindex("nonexistent0")
    r = subprocess.run(holocart_cmd() + ["controller", str(CONFIG), "--bus", "socketcan:nonexistent0"],
                       stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("holocart: ") and "nonexistent0" in lines[0], lines[0]
    assert "Traceback" not in r.stderr and r.stdout == ""
