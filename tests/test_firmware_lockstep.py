"""Controller + one MotorDriver per wheel + first-order motors, end to end on one CAN bus.

The rig is tests/rigs.py's LockstepRobot. It runs on the lockstep bus (simulated wire time,
arbitration) and, as a cross-check, on python-can's `virtual` bus; both under a SimClock and the
one Scheduler, in the order the bench uses: motors (the plant) first, then the drivers, then the
controller, then the host.
"""

from __future__ import annotations

import math

import pytest

from rigs import LockstepRobot


@pytest.fixture(params=["lockstep", "virtual"])
def robot(request):
    r = LockstepRobot(request.param)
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
        r = LockstepRobot("lockstep")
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
        r = LockstepRobot("lockstep")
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
