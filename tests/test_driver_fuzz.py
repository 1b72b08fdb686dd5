"""The motor driver under hostile and random input: a frame fuzzer and a state-machine model.

1. 100,000 random frames (random ids including the driver's own, random DLC 0-8, random data,
   remote, error and extended frames, plus a share of well-formed commands and setpoints so the
   state machine really moves) into a driver that ticks between frames. Nothing may escape, the
   invariants hold after every frame, and every reject is counted under the reason the codec
   gives for it.
2. A hypothesis rule-based test: random sequences of commands, setpoints, e-stops and waits,
   against a ten-line model of the lifecycle.
"""

from __future__ import annotations

import math
import random
from collections import Counter

import can
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from holocart.bus.codec import protocol
from fakes import FirstOrderMotor
from rigs import BROADCAST, CFG, DT, DriverRig, close_buses, with_drivers

P = protocol()
N_FRAMES = 100_000


def _check_invariants(drv, motor, limit: float, known_bits: int) -> None:
    s = drv.state
    assert s in (drv.DISABLED, drv.ENABLED, drv.FAULT)
    assert drv.error & ~known_bits == 0
    if drv.error & drv.latched_mask:
        assert s == drv.FAULT
    if drv.quick_stopping:  # braking after a ramp-mode fault: FAULT, no hardware bit latched
        assert s == drv.FAULT and not set(drv.errors) & {"overcurrent", "encoder_loss"}
    elif s != drv.ENABLED:
        assert motor.commanded_a == 0.0 and drv.current_command_a == 0.0
    assert abs(motor.commanded_a) <= limit * (1 + 1e-12)
    assert math.isfinite(drv.speed_rad_s) and math.isfinite(drv.current_command_a)


@pytest.mark.parametrize("auto_enable", [False, True])
def test_random_frames_into_a_running_driver_are_counted_and_never_break_it(auto_enable):
    rng = random.Random(0x401C + auto_enable)
    cfg = with_drivers(CFG, auto_enable=auto_enable)
    motor = FirstOrderMotor.from_motor(cfg.wheel_motor(0), max_substep_s=DT)
    rig = DriverRig(cfg, slot=0, motor=motor)
    rig.bus.sent = type(rig.bus.sent)(maxlen=64)       # bounded recording for a long run
    drv = rig.drv
    limit = cfg.wheel_motor(0).current_limit_a
    known_bits = sum(drv.error_bits.values())
    cmd = P["DriverCommand"]
    ours = [rig.sp_packed.frame_id, rig.sp_wheel.frame_id, cmd.frame_id, P["EStop"].frame_id, *sorted(drv.tx_ids)]
    all_ids = [c.frame_id for c in P]
    commands = [P.value(cmd.name, "command", n) for n in ("ENABLE", "DISABLE", "CLEAR_ERRORS", "QUICK_STOP")]
    expected = Counter()
    ignored = 0
    clashes = 0
    visits = Counter()
    transitions = 0
    prev_state = drv.state
    try:
        for _ in range(N_FRAMES):
            r = rng.random()
            if r < 0.15:       # well-formed traffic for this driver, to move the state machine
                k = rng.random()
                if k < 0.5:
                    v = rng.uniform(-40.0, 40.0) if rng.random() < 0.1 else rng.uniform(-20.0, 20.0)
                    msg = rig.sp_packed.message({f"speed_{rig.slot}": v, f"torque_{rig.slot}": rng.uniform(-1, 1)})
                elif k < 0.98:
                    node = rng.choice([BROADCAST, rig.node_id, rig.node_id, rig.node_id + 1])
                    c = rng.choice(commands) if rng.random() < 0.9 else rng.randrange(256)
                    msg = cmd.message({"node": node, "command": c})
                else:
                    msg = P["EStop"].message({"source": rng.randrange(256)})
            else:
                if r < 0.45:
                    fid = rng.choice(ours)
                elif r < 0.7:
                    fid = rng.choice(all_ids)
                else:
                    fid = rng.randrange(0x800)
                ext = rng.random() < 0.03
                if ext:
                    fid = rng.randrange(1 << 29)
                kind = rng.random()
                if kind < 0.04:
                    msg = can.Message(is_error_frame=True, arbitration_id=fid, is_extended_id=ext,
                                      data=rng.randbytes(rng.randrange(9)))
                elif kind < 0.08:
                    msg = can.Message(arbitration_id=fid, is_extended_id=ext, is_remote_frame=True,
                                      dlc=rng.randrange(9))
                else:
                    c = P.by_id(fid)
                    n = c.length if (c is not None and rng.random() < 0.6) else rng.randrange(9)
                    msg = can.Message(arbitration_id=fid, is_extended_id=ext, data=rng.randbytes(n))
            reason = P.classify(msg)
            if (msg.arbitration_id in drv.tx_ids and not msg.is_extended_id and not msg.is_remote_frame
                    and not msg.is_error_frame):
                clashes += 1          # the driver's own id from elsewhere: a clash, not a reject
            elif reason is not None:
                expected[reason] += 1
            else:
                c = P.by_id(msg.arbitration_id)
                if c.frame_id not in drv.handlers:
                    ignored += 1
                elif c is cmd:
                    node, value = c.decode_seq(msg.data)
                    if node not in (rig.node_id, BROADCAST):
                        ignored += 1
                    elif value not in commands:
                        expected["bad_command"] += 1
            rig.bus.inject(msg)
            rig.step()
            _check_invariants(drv, motor, limit, known_bits)
            visits[drv.state] += 1
            if drv.state != prev_state:
                transitions += 1
                prev_state = drv.state
    finally:
        rig.bus.shutdown()
    assert drv.rx_frames == N_FRAMES
    assert dict(drv.rejected) == dict(expected)
    assert drv.rx_ignored == ignored
    assert drv.id_clashes == clashes > 0
    assert "handler_error" not in drv.rejected
    assert set(visits) == {drv.DISABLED, drv.ENABLED, drv.FAULT}
    assert transitions > 100
    for reason in ("unknown_id", "bad_dlc", "remote", "error_frame", "extended", "bad_command"):
        assert expected[reason] > 100, reason


# ================================================================ lifecycle against a small model
class DriverLifecycle(RuleBasedStateMachine):
    """The driver's state and error bits follow this model for any sequence of the rules below."""

    @initialize(auto=st.booleans(), slot=st.sampled_from([0, 1]))
    def boot(self, auto, slot):
        cfg = with_drivers(CFG, auto_enable=auto)
        self.rig = DriverRig(cfg, slot=slot, motor=FirstOrderMotor.from_motor(cfg.wheel_motor(slot), max_substep_s=DT))
        self.drv = self.rig.drv
        self.auto = self.armed = auto
        self.state = "DISABLED"
        self.errors: set[str] = set()
        self.speed = 0.0
        self.limit = self.drv.max_speed_rad_s

    def teardown(self):
        close_buses()

    # -- rules ---------------------------------------------------------------------------------
    @rule(node=st.sampled_from(["mine", "all", "other"]))
    def enable(self, node):
        self.rig.command("ENABLE", node=self._node(node))
        self.rig.step()
        if node != "other":
            self.armed = self.auto
            if self.state != "FAULT":
                self.state = "ENABLED"
                self.errors.discard("watchdog")

    @rule(node=st.sampled_from(["mine", "all", "other"]))
    def disable(self, node):
        self.rig.command("DISABLE", node=self._node(node))
        self.rig.step()
        if node != "other":
            self.armed = False
            if self.state == "ENABLED":
                self.state = "DISABLED"

    @rule(node=st.sampled_from(["mine", "all", "other"]))
    def clear_errors(self, node):
        self.rig.command("CLEAR_ERRORS", node=self._node(node))
        self.rig.step()
        if node != "other":
            self.errors.clear()
            if self.state == "FAULT":
                self.state = "DISABLED"

    @rule(node=st.sampled_from(["mine", "all", "other"]))
    def quick_stop(self, node):
        """QUICK_STOP, then long enough for the controlled stop to end (the wheel is at rest)."""
        self.rig.command("QUICK_STOP", node=self._node(node))
        self.rig.run(0.5)
        if node != "other":
            self.armed = False
        if self.state == "ENABLED":   # (silence disables it anyway when not quick-stopped)
            self.state = "DISABLED"
            if node == "other":
                self.errors.add("watchdog")

    @rule()
    def estop(self):
        self.rig.estop()
        self.rig.step()
        self._fault("estop")

    @rule(speed=st.floats(-25.0, 25.0) | st.sampled_from([-40.0, 34.0, 60.0]), ticks=st.integers(1, 40))
    def stream_setpoints(self, speed, ticks):
        self.rig.step(ticks, speed=speed)
        if abs(speed) > self.limit:
            self._fault("command_range")
        elif self.state == "DISABLED" and self.armed:
            self.state = "ENABLED"
            self.errors.discard("watchdog")

    @rule()
    def go_silent(self):
        """No frames for long enough to expire the watchdog and finish any ramp."""
        self.rig.run(0.5)
        if self.state == "ENABLED":
            self.state = "DISABLED"
            self.errors.add("watchdog")

    # -- checks --------------------------------------------------------------------------------
    @invariant()
    def matches_the_model(self):
        if not hasattr(self, "rig"):
            return
        assert self.drv.state_name == self.state
        assert set(self.drv.errors) == self.errors
        if self.drv.quick_stopping:  # braking after a ramp-mode fault (e-stop, range): torque may flow
            assert self.state == "FAULT" and not self.errors & {"overcurrent", "encoder_loss"}
        elif self.state != "ENABLED":
            assert self.rig.motor.commanded_a == 0.0

    def _node(self, which: str) -> int:
        return {"mine": self.rig.node_id, "all": BROADCAST, "other": self.rig.node_id + 1}[which]

    def _fault(self, name: str) -> None:
        self.state = "FAULT"
        self.errors.add(name)


DriverLifecycle.TestCase.settings = settings(max_examples=60, stateful_step_count=25, deadline=None,
                                             suppress_health_check=[HealthCheck.too_slow])
test_driver_lifecycle_follows_the_model = DriverLifecycle.TestCase
