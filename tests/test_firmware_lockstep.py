"""Controller + one MotorDriver per wheel + first-order motors, end to end on one CAN bus.

Runs on the lockstep bus (simulated wire time, arbitration) and, as a cross-check, on
python-can's `virtual` bus; both under a SimClock and the one Scheduler, in the order the bench
uses: motors (the plant) first, then the drivers, then the controller, then the host.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import can
import pytest

from holocart.bus.codec import protocol
from holocart.firmware.runtime.clock import SimClock
from holocart.firmware.config import load_robot
from holocart.firmware.controller.node import MotionController
from holocart.firmware.driver.node import MotorDriver
from holocart.firmware.model.kinematics import integrate_pose
from holocart.firmware.runtime.scheduler import Scheduler
from fakes import FirstOrderMotor

PROTO = protocol()
CFG = load_robot(Path(__file__).resolve().parents[1] / "configs" / "mecanum4.yaml")
_ids = itertools.count()


class Robot:
    """The firmware of one robot on one bus, with first-order motors as the plant."""

    def __init__(self, backend: str, cfg=CFG):
        self.cfg = cfg
        self.clock = SimClock()
        self.channel = f"fw-e2e-{next(_ids)}"
        self.backend = backend
        self.buses: list[can.BusABC] = []
        n = len(cfg.wheels)
        self.motors = [FirstOrderMotor.from_motor(cfg.wheel_motor(i)) for i in range(n)]
        self.drivers = [MotorDriver(cfg, i, self._bus(), self.motors[i]) for i in range(n)]
        self.ctl = MotionController(cfg, self._bus())
        self.host = self._bus()
        self.sched = Scheduler(self.clock)
        self._last_plant = 0.0
        self.sched.add("plant", cfg.plant.step_s, self._plant)
        for i, d in enumerate(self.drivers):
            self.sched.add_node(d, 1.0 / cfg.drivers.loop_rate_hz, name=f"driver{i}")
        self.sched.add_node(self.ctl, 1.0 / cfg.controller.loop_rate_hz)
        self.sched.add("host", 1.0 / cfg.bus.protocol.command_rate_hz, self._host)
        self.sched.add("truth", 1.0 / cfg.controller.loop_rate_hz, self._truth)
        self.twist = None
        self.seq = 0
        # "truth": the pose the wheels' true angles give, integrated every ms
        self.true_pose = (0.0, 0.0, 0.0)
        self._true_angles = None
        self.cmd_pose = (0.0, 0.0, 0.0)
        self.kin = cfg.kinematics()

    def _bus(self) -> can.BusABC:
        if self.backend == "lockstep":
            b = can.Bus(interface="lockstep", channel=self.channel, clock=self.clock.now,
                        bitrate=self.cfg.bus.bitrate)
        else:
            b = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self.buses.append(b)
        return b

    def shutdown(self):
        for b in self.buses:
            b.shutdown()

    def _plant(self, now):
        dt = now - self._last_plant
        self._last_plant = now
        if dt > 0.0:
            for m in self.motors:
                m.step(dt)

    def wheel_angles(self):
        """True wheel angles in the wheel convention (the driver applies `inverted` at the port)."""
        return [m.angle_rad * (-1.0 if w.inverted else 1.0) for m, w in zip(self.motors, self.cfg.wheels)]

    def _truth(self, now):
        a = self.wheel_angles()
        if self._true_angles is not None:
            d = [x - y for x, y in zip(a, self._true_angles)]
            self.true_pose = integrate_pose(*self.true_pose, *self.kin.fk(d), 1.0)
        self._true_angles = a
        self.cmd_pose = integrate_pose(*self.cmd_pose, *self.ctl.cmd_twist, 1.0 / self.cfg.controller.loop_rate_hz)

    def _host(self, now):
        if self.twist is not None:
            self.seq = (self.seq + 1) % 256
            vx, vy, wz = self.twist
            self.host.send(PROTO["TwistCommand"].message({"vx": vx, "vy": vy, "wz": wz, "seq": self.seq}))

    def command(self, name):
        self.host.send(PROTO["ControllerCommand"].message({"command": name}))

    def estop(self):
        self.host.send(PROTO["EStop"].message({"source": 0}))

    def run(self, dt):
        self.sched.run_for(dt)


@pytest.fixture(params=["lockstep", "virtual"])
def robot(request):
    r = Robot(request.param)
    yield r
    r.shutdown()


def test_step_in_twist_settles_to_the_ik_wheel_speeds_and_odometry_follows(robot):
    r = robot
    twist = (0.4, 0.2, 0.5)
    want = r.kin.ik(*twist)
    r.run(0.05)
    r.command("ENABLE")
    r.twist = twist
    r.run(2.0)
    assert r.ctl.state_name == "ACTIVE" and all(d.state_name == "ENABLED" for d in r.drivers)
    assert r.ctl.cmd_twist == pytest.approx(twist, abs=1e-12)
    # every wheel, measured by its driver and by the controller, at the IK speed
    for i, d in enumerate(r.drivers):
        assert d.speed_rad_s == pytest.approx(want[i], abs=0.02 * abs(want[i]) + 0.1), i
        true = r.motors[i].speed_rad_s * (-1 if r.cfg.wheels[i].inverted else 1)
        assert true == pytest.approx(want[i], abs=0.01 * abs(want[i]) + 0.02), i
    assert r.ctl.wheel_speeds == pytest.approx(want, abs=0.15)
    assert r.ctl.odom_twist == pytest.approx(twist, abs=0.01)
    # odometry = the pose the true wheel angles give (encoder quantization only) ...
    x, y, psi = r.ctl.odom_pose
    tx, ty, tpsi = r.true_pose
    assert math.hypot(x - tx, y - ty) < 3e-3 and abs(psi - tpsi) < 3e-3
    # ... and it follows the commanded trajectory (lag of the wheel loops only)
    cx, cy, cpsi = r.cmd_pose
    assert math.hypot(x - cx, y - cy) < 0.03 and abs(psi - cpsi) < 0.03
    assert math.hypot(x, y) > 0.5
    assert r.ctl.drivers_ok == 0b1111 and r.ctl.faults == ()
    assert r.ctl.rejected_total == 0
    assert all(d.rejected == {} for d in r.drivers)


def test_when_the_host_stops_every_wheel_stops(robot):
    r = robot
    cc = r.cfg.controller
    twist = (0.5, -0.3, 0.8)
    r.command("ENABLE")
    r.twist = twist
    r.run(1.5)
    r.twist = None
    decel = max(math.hypot(*twist[:2]) / cc.stop_linear_decel_m_s2, abs(twist[2]) / cc.stop_angular_decel_rad_s2)
    r.run(cc.command_timeout_s + decel + 0.02)
    assert r.ctl.wheel_setpoints == (0.0,) * 4
    r.run(0.3)  # the wheel loops settle
    for i, m in enumerate(r.motors):
        assert abs(m.speed_rad_s) < 0.05, i
    assert r.ctl.state_name == "ACTIVE" and r.ctl.cmd_timeout
    assert all(d.state_name == "ENABLED" for d in r.drivers)  # their watchdogs stay fed


def test_a_silent_driver_faults_the_controller_and_the_others_brake_to_zero(robot):
    r = robot
    r.command("ENABLE")
    r.twist = (0.5, 0.0, 0.0)
    r.run(1.0)
    r.sched.set_enabled("driver2", False)
    r.run(r.cfg.controller.feedback_timeout_s + 0.01)
    assert r.ctl.state_name == "FAULT" and "feedback_timeout" in r.ctl.faults
    assert r.ctl.wheel_setpoints == (0.0,) * 4
    r.run(0.5)
    for i in (0, 1, 3):
        assert abs(r.motors[i].speed_rad_s) < 0.1, i
        assert r.drivers[i].state_name == "ENABLED"  # braking, not free-wheeling
    r.sched.set_enabled("driver2", True)
    r.command("RESET")
    r.run(0.01)
    assert r.ctl.state_name == "INACTIVE"
    assert all(d.state_name == "DISABLED" for d in r.drivers)  # INACTIVE: drivers disabled


def test_estop_latches_everything_and_reset_then_enable_recovers(robot):
    r = robot
    r.command("ENABLE")
    r.twist = (0.3, 0.0, 0.0)
    r.run(0.5)
    r.estop()
    r.run(0.01)
    assert r.ctl.state_name == "FAULT" and r.ctl.faults == ("estop",)
    assert all(d.state_name == "FAULT" for d in r.drivers)
    r.run(0.2)
    assert r.ctl.state_name == "FAULT"
    r.command("RESET")
    r.run(0.01)
    assert r.ctl.state_name == "INACTIVE"
    assert all(d.state_name == "DISABLED" and d.error == 0 for d in r.drivers)
    r.command("ENABLE")
    r.run(1.0)
    assert r.ctl.state_name == "ACTIVE" and r.ctl.cmd_twist == pytest.approx((0.3, 0.0, 0.0))


def test_lockstep_runs_are_deterministic():
    def run():
        r = Robot("lockstep")
        try:
            r.command("ENABLE")
            r.twist = (0.4, 0.1, -0.6)
            r.run(1.0)
            r.twist = None
            r.run(0.5)
            return r.ctl.odom_pose, r.ctl.counters(), [d.position_counts for d in r.drivers]
        finally:
            r.shutdown()

    assert run() == run()


def test_acceptance_filters_let_each_node_see_only_its_frames_with_the_same_result():
    def run(filtered: bool):
        r = Robot("lockstep")
        try:
            if filtered:
                for node in [r.ctl] + r.drivers:
                    node.bus.set_filters(node.acceptance_filters())
            r.command("ENABLE")
            r.twist = (0.3, -0.2, 0.4)
            r.run(0.5)
            return r
        finally:
            r.shutdown()

    plain, filtered = run(False), run(True)
    assert filtered.ctl.odom_pose == plain.ctl.odom_pose
    assert [d.position_counts for d in filtered.drivers] == [d.position_counts for d in plain.drivers]
    for d, p in zip(filtered.drivers, plain.drivers):
        assert {f["can_id"] for f in d.acceptance_filters()} == set(d.handlers) | d.tx_ids
        assert d.rx_ignored == 0 < p.rx_ignored and not d.rejected
        assert d.rx_frames == p.rx_frames - p.rx_ignored  # exactly the frames addressed to it
