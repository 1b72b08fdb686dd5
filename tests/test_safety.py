"""What the nodes promise when things go wrong: e-stop latches that no command before them can undo,
faults that brake, id clashes that are seen, loop stalls that never corrupt the encoder count,
and the documented recovery (RESET + ENABLE back to back) that really recovers.

Controller tests use tests/rigs.py's ControllerRig (FakeDrivers on a RecordingBus under a
SimClock); driver tests its DriverRig (a first-order motor on a fake port; fixture `make_rig`);
whole robot tests the bench in lockstep through `holocart run`.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from holocart.bus.codec import protocol
from holocart.firmware.driver.node import STOP_SETTLE_S
from holocart.sim.cli.main import main
from rigs import CFG, D, DT, ControllerRig, DriverRig, close_buses, with_controller, with_drivers

PROTO = protocol()
ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "configs" / "scenarios"
MECANUM = str(ROOT / "configs" / "mecanum4.yaml")
DCMD = {v: k for k, v in PROTO.choices("DriverCommand", "command").items()}
DCMD_NAME = PROTO.choices("DriverCommand", "command")


def driver_commands(rig: ControllerRig) -> list[str]:
    return [DCMD_NAME[d["command"]] for d in rig.drv.decoded("DriverCommand")]


# ==================================================== 1. an e-stop wins over what came before it
def test_an_estop_after_reset_and_enable_in_the_same_poll_keeps_the_robot_latched():
    r = ControllerRig()
    r.command("ENABLE")
    r.stream(0.5, 0.0, 0.0)
    r.run(0.3)
    r.estop()
    r.run(0.001)
    assert r.state == "FAULT"
    before = len(driver_commands(r))
    # RESET, ENABLE and an e-stop arrive together, in this order, within one poll
    r.command("RESET")
    r.command("ENABLE")
    r.estop()
    r.run(0.8)                                   # twists keep streaming
    assert r.state == "FAULT" and "estop" in r.ctl.faults
    assert r.ctl.commands_overridden == 2
    # nothing the voided commands would have sent reached the drivers (no CLEAR_ERRORS, no ENABLE)
    assert driver_commands(r)[before:] == []
    for _t, sp, tq in r.drv.setpoints()[-790:]:
        assert sp == [0.0] * 4 and tq == [0.0] * 4


def test_commands_after_the_estop_in_the_same_poll_still_apply_in_order():
    r = ControllerRig()
    r.command("ENABLE")
    r.run(0.1)
    r.estop()
    r.command("RESET")
    r.command("ENABLE")
    r.run(0.1)
    assert r.state == "ACTIVE" and r.ctl.faults == ()


@pytest.mark.parametrize("order, final", [(("TWIST", "DISABLE"), "INACTIVE"), (("DISABLE", "TWIST"), "ACTIVE")])
def test_auto_enable_applies_a_twist_where_it_arrived_among_the_commands(order, final):
    r = ControllerRig(with_controller(CFG, auto_enable=True))
    r.run(0.05)
    for item in order:
        r.send_twist(0.3, 0.0, 0.0) if item == "TWIST" else r.command(item)
    r.run(0.001)
    assert r.state == final


def test_a_twist_before_a_reset_in_one_poll_does_not_reactivate_a_faulted_auto_enable_robot():
    r = ControllerRig(with_controller(CFG, auto_enable=True))
    r.stream(0.3, 0.0, 0.0)
    r.run(0.2)
    r.estop()
    r.run(0.01)
    r.stop_stream()
    assert r.state == "FAULT"
    refused = r.ctl.refused_commands
    r.send_twist(0.3, 0.0, 0.0)                  # received in FAULT: refused ...
    r.command("RESET")                           # ... then the reset: INACTIVE, not ACTIVE
    r.run(0.001)
    assert r.state == "INACTIVE" and r.ctl.refused_commands == refused + 1


def test_an_id_clash_after_a_reset_in_the_same_poll_keeps_the_latch():
    r = ControllerRig()
    r.command("ENABLE")
    r.run(0.1)
    r.bus.inject(PROTO["WheelSetpoints_0"].message({"speed_0": 1.0, "speed_1": 1.0}))
    r.run(0.01)
    assert r.state == "FAULT" and r.ctl.faults == ("id_clash",)
    r.command("RESET")
    r.bus.inject(PROTO["WheelSetpoints_0"].message({"speed_0": 1.0, "speed_1": 1.0}))
    r.run(0.01)
    assert r.state == "FAULT" and r.ctl.faults == ("id_clash",) and r.ctl.commands_overridden == 1


_ITEMS = ("ESTOP", "RESET", "ENABLE", "DISABLE", "TWIST")


class ControllerPollOrder(RuleBasedStateMachine):
    """Frames in one poll act as if applied one by one in arrival order, except that an e-stop
    voids every lifecycle command before it (they never reach the drivers).

    The model is the transition table of holocart.firmware.controller.lifecycle, applied in
    order, with the DriverCommand side effects of each transition."""

    @initialize()
    def boot(self):
        self.rig = ControllerRig()
        self.rig.stream(0.3, 0.0, 0.1)
        self.rig.run(0.05)
        self.state = "INACTIVE"
        self.seen = 0

    def teardown(self):
        close_buses()

    @rule(batch=st.lists(st.sampled_from(_ITEMS), min_size=1, max_size=7))
    def one_poll(self, batch):
        r = self.rig
        for item in batch:
            if item == "ESTOP":
                r.estop()
            elif item == "TWIST":
                r.send_twist(0.3, 0.0, 0.1)
            else:
                r.command(item)
        r.run(0.001)                              # exactly one poll and one tick
        state, sent = self.state, []
        for item in batch:
            if item == "ESTOP":
                state, sent = "FAULT", []         # the latch voids what came before it
            elif item == "ENABLE":
                if state == "INACTIVE":
                    state = "ACTIVE"
                if state == "ACTIVE":
                    sent.append("ENABLE")
            elif item == "DISABLE":
                sent.append("DISABLE")
                if state == "ACTIVE":
                    state = "INACTIVE"
            elif item == "RESET":
                if state == "FAULT":
                    state = "INACTIVE"
                    sent += ["CLEAR_ERRORS", "DISABLE"]
                elif state == "INACTIVE":
                    sent.append("CLEAR_ERRORS")
        self.state = state
        got = driver_commands(r)
        assert got[self.seen:] == sent, batch
        self.seen = len(got)

    @rule(ms=st.integers(1, 120))
    def wait(self, ms):
        self.rig.run(ms / 1000.0)
        self.seen = len(driver_commands(self.rig))

    @invariant()
    def matches_the_model(self):
        if not hasattr(self, "rig"):
            return
        c = self.rig.ctl
        assert c.state_name == self.state
        assert ("estop" in c.faults) == (self.state == "FAULT")   # (the only fault this rig makes)
        if self.state != "ACTIVE":
            assert c.wheel_setpoints == (0.0,) * c.n and c.cmd_twist == (0.0, 0.0, 0.0)


ControllerPollOrder.TestCase.settings = settings(max_examples=80, stateful_step_count=20, deadline=None,
                                                 suppress_health_check=[HealthCheck.too_slow])
test_controller_applies_one_poll_in_arrival_order_and_the_estop_wins = ControllerPollOrder.TestCase


class DriverPollOrder(RuleBasedStateMachine):
    """A driver applies the frames of one poll in arrival order (its handlers act at once): an
    e-stop after CLEAR_ERRORS / ENABLE in the same poll leaves it latched."""

    @initialize()
    def boot(self):
        self.rig = DriverRig()
        self.state = "DISABLED"
        self.errors: set[str] = set()

    def teardown(self):
        close_buses()

    @rule(batch=st.lists(st.sampled_from(("ESTOP", "CLEAR_ERRORS", "ENABLE", "DISABLE", "SETPOINT")),
                         min_size=1, max_size=7))
    def one_poll(self, batch):
        r = self.rig
        for item in batch:
            if item == "ESTOP":
                r.estop()
            elif item == "SETPOINT":
                r.setpoint(2.0)
            else:
                r.command(item)
        r.step()
        for item in batch:
            if item == "ESTOP":
                self.state = "FAULT"
                self.errors.add("estop")
            elif item == "CLEAR_ERRORS":
                self.errors.clear()
                if self.state == "FAULT":
                    self.state = "DISABLED"
            elif item == "ENABLE" and self.state != "FAULT":
                self.state = "ENABLED"
                self.errors.discard("watchdog")
            elif item == "DISABLE" and self.state == "ENABLED":
                self.state = "DISABLED"

    @invariant()
    def matches_the_model(self):
        if not hasattr(self, "rig"):
            return
        assert self.rig.drv.state_name == self.state
        assert set(self.rig.drv.errors) == self.errors


DriverPollOrder.TestCase.settings = settings(max_examples=60, stateful_step_count=15, deadline=None,
                                             suppress_health_check=[HealthCheck.too_slow])
test_driver_applies_one_poll_in_arrival_order = DriverPollOrder.TestCase


# ============================================ 2. a fault that is not a hardware failure brakes
def _run(scenario: str, tmp_path, *extra: str) -> tuple[int, dict]:
    out = tmp_path / "run"
    rc = main(["run", MECANUM, "--scenario", str(SCENARIOS / scenario), "--no-plot", "--out", str(out), *extra])
    return rc, json.loads((out / "summary.json").read_text())


def test_one_rogue_out_of_range_setpoint_brakes_the_robot_instead_of_letting_it_roll(tmp_path, capsys):
    rc, s = _run("rogue_setpoint.yaml", tmp_path)
    assert rc == 0, [c for c in s["expectations"]["checks"] if not c["passed"]]
    assert all(n["range_faults"] == 1 for k, n in s["nodes"].items() if k.startswith("driver"))
    # coasting is still available (as on ODrive), and the same scenario then fails: it rolls on
    rc, s = _run("rogue_setpoint.yaml", tmp_path, "--set", "drivers.stop_mode.command=coast")
    assert rc == 1
    pose = next(c for c in s["expectations"]["checks"] if "pose" in c["kind"])
    assert not pose["passed"]


def test_hardware_faults_always_coast():
    with pytest.raises(Exception, match="stop_mode.hardware"):
        from holocart.firmware.config import validate, RobotConfig
        data = CFG.model_dump()
        data["drivers"]["stop_mode"]["hardware"] = "ramp"
        validate(RobotConfig, data, "robot.yaml")


def test_a_watchdog_stop_can_coast_when_configured(make_rig):
    rig = make_rig(with_drivers(CFG, stop_mode=D.stop_mode.model_copy(update={"watchdog": "coast"})))
    rig.enable(10.0, settle_s=0.3)
    rig.run(D.watchdog_timeout_s + 2 * DT)       # silence: the watchdog expires
    assert rig.drv.state_name == "DISABLED" and rig.drv.errors == ("watchdog",)
    assert rig.motor.commanded_a == 0.0 and abs(rig.motor.speed_rad_s) > 5.0   # rolling on


def test_a_latched_fault_braking_along_the_ramp_still_cuts_torque_on_a_hardware_fault(make_rig):
    rig = make_rig(with_drivers(CFG, stop_ramp_rad_s2=20.0, overcurrent_time_s=0.05))   # a long, gentle stop
    rig.enable(10.0, settle_s=0.3)
    rig.estop()
    rig.step()
    assert rig.drv.quick_stopping and rig.motor.commanded_a != 0.0
    rig.motor.stalled = True                     # the motor path fails mid-stop
    rig.run(0.1)
    assert "overcurrent" in rig.drv.errors and not rig.drv.quick_stopping
    assert rig.motor.commanded_a == 0.0


# =============================================================== 3. id clashes, limits, frames
def test_a_frame_with_the_controllers_own_id_from_another_node_faults_it_and_quick_stops_the_drivers():
    r = ControllerRig()
    r.command("ENABLE")
    r.stream(0.4, 0.0, 0.0)
    r.run(0.5)
    spoof = PROTO["WheelSetpoints_0"].message({"speed_0": 10.0, "speed_1": 10.0})
    for _ in range(3):
        r.bus.inject(spoof)
        r.run(0.01)
    assert r.state == "FAULT" and r.ctl.faults == ("id_clash",)
    assert r.ctl.id_clashes == 3 and r.ctl.rejected_total == 0
    assert driver_commands(r)[-1] == "QUICK_STOP" and driver_commands(r).count("QUICK_STOP") == 1
    r.run(0.1)
    state = r.drv.decoded("ControllerState")[-1]
    assert state["id_clashes"] == 3 and state["fault"] == r.ctl.fault_masks["id_clash"]
    r.command("RESET")
    r.run(0.2)
    assert r.state == "INACTIVE" and r.drv.decoded("ControllerState")[-1]["id_clashes"] == 0


def test_a_driver_that_hears_its_own_ids_from_elsewhere_latches_an_id_clash(make_rig):
    rig = make_rig()
    rig.enable(8.0, settle_s=0.2)
    twin = rig.fb.message({"position": 0, "speed": 0.0, "current": 0.0, "state": 1, "error": 0})
    rig.bus.inject(twin)
    rig.step(speed=8.0)
    assert rig.drv.errors == ("id_clash",) and rig.drv.quick_stopping   # a command-class fault
    rig.run(0.3, speed=8.0)
    assert abs(rig.motor.speed_rad_s) < 0.1 and rig.motor.commanded_a == 0.0
    assert rig.heartbeats()[-1]["id_clashes"] == 1
    rig.command("CLEAR_ERRORS")
    rig.run(0.2)
    assert rig.drv.state_name == "DISABLED" and rig.heartbeats()[-1]["id_clashes"] == 0


def test_quick_stop_brakes_ignores_setpoints_then_disables(make_rig):
    rig = make_rig()
    rig.enable(10.0, settle_s=0.3)
    rig.command("QUICK_STOP")
    rig.step(speed=10.0)
    assert rig.drv.stopping and rig.drv.error == 0
    rig.run(10.0 / D.stop_ramp_rad_s2 + STOP_SETTLE_S + 0.05, speed=10.0)   # a spoofer keeps asking
    assert rig.drv.state_name == "DISABLED" and rig.drv.error == 0
    assert abs(rig.motor.speed_rad_s) < 0.1
    rig.run(0.2, speed=10.0)                      # setpoints do not re-enable it
    assert rig.drv.state_name == "DISABLED"
    rig.enable(5.0, settle_s=0.3)                 # ENABLE does
    assert rig.motor.speed_rad_s == pytest.approx(5.0, abs=0.2)


def test_spoofed_in_range_setpoints_stop_the_whole_robot(tmp_path, capsys):
    rc, s = _run("spoofed_setpoints.yaml", tmp_path)
    assert rc == 0, [c for c in s["expectations"]["checks"] if not c["passed"]]
    assert s["nodes"]["controller"]["id_clashes"] == 150


def test_fd_frames_are_refused_even_with_a_valid_payload():
    r = ControllerRig()
    r.bus.inject(can.Message(arbitration_id=PROTO["ControllerCommand"].frame_id, data=b"\x01",
                             is_extended_id=False, is_fd=True))
    r.run(0.05)
    assert r.state == "INACTIVE" and r.ctl.rejected["fd"] == 1


def test_fd_frames_are_refused_by_the_driver(make_rig):
    rig = make_rig()
    rig.bus.inject(can.Message(arbitration_id=PROTO["DriverCommand"].frame_id, data=b"\x00\x01",
                               is_extended_id=False, is_fd=True))
    rig.step()
    assert rig.drv.state_name == "DISABLED" and rig.drv.rejected["fd"] == 1


# ========================================================= 4. a starved driver loop, the encoder
@pytest.mark.parametrize("speed", [15.0, -15.0])
def test_a_tick_gap_the_counter_cannot_bridge_faults_and_never_integrates_an_aliased_count(make_rig, speed):
    rig = make_rig()
    c0 = rig.motor.true_count                    # the driver counts from here (slot 0: not inverted)
    rig.enable(speed, settle_s=0.4)
    assert rig.drv.speed_rad_s == pytest.approx(speed, abs=0.5)
    gap = 0.2                                    # 3 rad at 15 rad/s: more than half the counter
    assert gap > rig.drv.max_gap_s
    n = round(gap / DT)
    for _ in range(n):                           # the motor runs on, the driver does not tick
        rig.motor.step(DT)
        rig.k += 1
    rig.setpoint(speed)
    rig.drv.poll(rig.t)
    rig.drv.tick(rig.t)
    assert rig.drv.errors == ("loop_overrun",) and rig.drv.loop_overruns == 1
    assert rig.drv.speed_rad_s == pytest.approx(speed, rel=0.1)     # not the aliased -11 rad/s
    # re-synchronised on the speed estimate: the count is the true one, not 2^16 counts off
    assert abs(rig.drv.position_counts - (rig.motor.true_count - c0)) <= 2
    # and the wheel is stopped under control (stop_mode.loop: ramp)
    assert rig.drv.quick_stopping
    rig.run(0.4)
    assert abs(rig.motor.speed_rad_s) < 0.1 and rig.motor.commanded_a == 0.0


def test_a_driver_without_torque_resynchronises_after_a_long_gap_without_faulting(make_rig):
    rig = make_rig()
    c0 = rig.motor.true_count
    rig.motor.spin(15.0)                          # pushed by hand, the driver DISABLED
    rig.run(0.2)
    assert rig.drv.speed_rad_s == pytest.approx(15.0, abs=0.5) and rig.drv.state_name == "DISABLED"
    for _ in range(round(0.2 / DT)):
        rig.motor.spin(15.0)
        rig.motor.step(DT)
        rig.k += 1
    rig.step()
    assert rig.drv.loop_overruns == 1 and rig.drv.error == 0 and rig.drv.state_name == "DISABLED"
    assert abs(rig.drv.position_counts - (rig.motor.true_count - c0)) <= 2


def test_a_gap_shorter_than_the_limit_is_only_a_late_tick(make_rig):
    rig = make_rig()
    rig.enable(15.0, settle_s=0.4)
    n = int(0.8 * rig.drv.max_gap_s / DT)
    for _ in range(n):
        rig.motor.step(DT)
        rig.k += 1
    rig.step(speed=15.0)
    assert rig.drv.error == 0 and rig.drv.enabled
    assert rig.drv.speed_rad_s == pytest.approx(15.0, rel=0.1)


def test_the_gap_limit_follows_the_counter_width_and_the_top_speed():
    from holocart.firmware.driver.node import GAP_SPEED_MARGIN

    rig = DriverRig()
    m = CFG.wheel_motor(0)
    half_turn_rad = (1 << (rig.motor.counter_bits - 1)) * 2 * math.pi / m.counts_per_wheel_rev
    top = GAP_SPEED_MARGIN * max(m.free_speed_rad_s, rig.drv.max_speed_rad_s)
    assert rig.drv.max_gap_s == pytest.approx(half_turn_rad / top)
    rig.bus.shutdown()


# ================================================ the documented recovery: reset --enable works
def test_reset_and_enable_back_to_back_bring_the_robot_back_after_an_estop(tmp_path, capsys):
    rc, s = _run("estop_recover.yaml", tmp_path)
    assert rc == 0, [c for c in s["expectations"]["checks"] if not c["passed"]]
    assert s["final_state"] == "ACTIVE"


def test_a_driver_error_that_persists_after_the_activation_still_faults_the_controller():
    r = ControllerRig()
    r.command("ENABLE")
    r.run(0.1)
    r.estop()
    r.run(0.01)
    r.drv.error = [16] * 4                         # the drivers stay latched: CLEAR_ERRORS lost
    r.drv.state = [r.drv.states["FAULT"]] * 4
    r.drv._consume = lambda: r.drv.frames.extend(r.bus.take())   # and ignore every command now
    r.command("RESET")
    r.command("ENABLE")
    r.run(0.03)
    assert r.state == "ACTIVE"                     # within the grace: may be stale feedback
    r.run(CFG.controller.feedback_timeout_s)
    assert r.state == "FAULT" and "driver_error" in r.ctl.faults


def test_once_a_stop_ramp_holds_zero_the_integrator_lets_go(make_rig):
    """Wound up while each wheel ramped from its own speed, a held integrator would keep torques
    that kick the robot when the drivers let go one by one (hex6 after an e-stop)."""
    from holocart.firmware.driver.node import INTEGRATOR_BLEED_S

    rig = make_rig()
    rig.motor.load_nm = 0.3                      # a steady load: the integrator carries it
    rig.enable(8.0, settle_s=0.5)
    assert rig.drv._integ > 0.1
    rig.estop()
    rig.motor.load_nm = 0.0                      # the torque it held is now against nothing
    zero_at = rig.run_until(lambda r: r.drv.target_speed_rad_s == 0.0, 0.2)
    held = rig.drv._integ
    rig.run(3 * INTEGRATOR_BLEED_S)
    assert rig.drv.quick_stopping and abs(rig.drv._integ) < abs(held) * 0.1 + 1e-6
    assert zero_at < 0.6
