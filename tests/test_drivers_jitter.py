"""`holocart drivers` under a jittery host: the drivers sample the plant at the instant they run.

A loaded host wakes the drivers' process late and preempts it between tasks. The schedule
(sim/bench/nodes.py DriversSide) must keep each driver's time and the plant's time one and the
same, or every driver attributes encoder counts of an earlier instant to its own later one and the
wheels drift apart. Tested through the clock: a simulated clock whose every wake-up is late by a
seeded random stall plays the loaded host, deterministically and whatever this machine's speed.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import can
import pytest

from holocart.bus.codec import protocol
from holocart.firmware.config import load_robot
from holocart.sim.bench.nodes import ControllerSide, DriversSide
from fakes import StallClock

ROOT = Path(__file__).resolve().parents[1]
#: the robot of the vcan tests (tests/test_nodes_vcan.py): 100 Hz loops, coarse encoders
SETS = ["controller.loop_rate_hz=100", "drivers.loop_rate_hz=100", "drivers.feedback_rate_hz=100",
        "controller.odometry_rate_hz=50", "controller.state_rate_hz=50", "plant.step_s=0.005",
        "controller.feedback_timeout_s=0.2", "drivers.watchdog_timeout_s=0.3", "motor.encoder_cpr=512"]
CFG = load_robot(ROOT / "configs" / "mecanum4.yaml", SETS)
P = protocol()
_CHANNELS = itertools.count()


def drive(seed: int, vx: float, vy: float, p: float = 0.3, max_s: float = 0.018):
    """The drivers' schedule, with the controller and a host (ENABLE at 0.3 s, a twist at 20 Hz
    from 0.5 s to 2.5 s) on the same stalling clock; the plant's wheel angles from 1.2 s (settled)
    to 2.5 s. Returns (truth at the end, mean true wheel speeds over the window, the clock)."""
    ch = f"jitter{next(_CHANNELS)}"
    buses: list[can.BusABC] = []

    def open_bus() -> can.BusABC:
        buses.append(can.Bus(interface="virtual", channel=ch, receive_own_messages=False))
        return buses[-1]

    try:
        drivers = DriversSide.build(CFG, open_bus, [])
        controller = ControllerSide.build(CFG, open_bus())
        host = open_bus()
        clock = StallClock(seed, p, max_s)
        sched = drivers.schedule(clock)
        sched.add_node(controller.node, 1.0 / CFG.controller.loop_rate_hz)
        seq = itertools.count(1)
        enabled = []

        def host_tick(now: float) -> None:
            if now >= 0.3 and not enabled:
                enabled.append(now)
                host.send(P["ControllerCommand"].message({"command": P.value("ControllerCommand", "command",
                                                                              "ENABLE")}))
            if 0.5 <= now < 2.5:
                host.send(P["TwistCommand"].message({"vx": vx, "vy": vy, "wz": 0.0, "frame": 0,
                                                     "seq": next(seq) & 0xFF}))

        window: dict[str, tuple[float, tuple[float, ...]]] = {}

        def probe(now: float) -> None:
            if 1.2 <= now < 2.5:
                t = drivers.plant.truth()
                window.setdefault("first", (t.time, t.wheel_angles))
                window["last"] = (t.time, t.wheel_angles)

        sched.add("host", 0.05, host_tick)
        sched.add("probe", 0.01, probe)
        sched.run_until(2.6)
        (ta, a), (tb, b) = window["first"], window["last"]
        return drivers.plant.truth(), [(y - x) / (tb - ta) for x, y in zip(a, b)], clock, drivers
    finally:
        for bus in buses:
            bus.shutdown()


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("vx, vy", [(0.3, 0.0), (0.0, 0.2)], ids=["forward", "sideways"])
def test_wheels_track_together_on_a_host_that_stalls_every_third_wakeup(seed: int, vx: float, vy: float) -> None:
    truth, speeds, clock, drivers = drive(seed, vx, vy)
    assert clock.stalls > 100                          # the host really was jittery
    want = CFG.kinematics().ik(vx, vy, 0.0)
    for slot, (got, w) in enumerate(zip(speeds, want)):
        assert abs(got - w) <= 0.01 * abs(w), f"wheel {slot}: {got:.3f} rad/s on average, setpoint {w:.3f}"
    # the wheels agree with each other: the robot keeps its heading and does not crab
    assert abs(truth.heading) <= 0.002, truth.heading
    across = truth.y if vx else truth.x
    assert abs(across) <= 0.002, (truth.x, truth.y)
    assert not drivers.errors


def test_quiet_host_is_the_reference() -> None:
    """Without stalls the same run is the reference the bounds above are set against (measured:
    0.001 % quiet, <= 0.04 % stalled; the drivers as separate tasks: up to 50 %, heading 0.24 rad)."""
    truth, speeds, clock, _ = drive(1, 0.3, 0.0, p=0.0)
    assert clock.stalls == 0
    want = CFG.kinematics().ik(0.3, 0.0, 0.0)
    assert all(abs(got - w) <= 0.001 * abs(w) for got, w in zip(speeds, want)), speeds
    assert abs(truth.heading) <= 1e-3
