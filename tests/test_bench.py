"""The bench's own wiring: bounded queues, the host's view of the controller, the real-time schedule."""

from __future__ import annotations

from pathlib import Path

import pytest

from holocart.firmware.runtime.clock import SimClock
from holocart.firmware.config import load_robot
from holocart.sim.bench.bench import Bench
from holocart.sim.bench.scenario import Scenario
from holocart.sim.plant.plant import with_plant
from fakes import StallClock

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def cfg():
    return load_robot(ROOT / "configs" / "mecanum4.yaml")


def _queued(bus) -> int:
    """Frames waiting in a bus object's receive queue (lockstep deque or virtual queue)."""
    inner = getattr(bus, "inner", bus)
    return len(inner._rx) if hasattr(inner, "_rx") else inner.queue.qsize()


SHORT = Scenario.model_validate({"name": "short", "phases": [{"name": "fwd", "for_s": 0.4, "twist": [0.3, 0, 0]}]})
FAULTY = Scenario.model_validate({"name": "faulty", "phases": [{"name": "fwd", "for_s": 0.4, "twist": [0.3, 0, 0]}],
                                  "events": [{"at_s": 0.1, "do": "drop", "ids": [0x300], "probability": 0.2}]})


@pytest.mark.parametrize("scenario", [SHORT, FAULTY], ids=["plain", "behind-fault-injectors"])
@pytest.mark.parametrize("realtime", [False, True], ids=["lockstep", "realtime-virtual"])
def test_no_receive_queue_grows_and_the_host_sees_the_controller_state(cfg, realtime, scenario):
    # the real-time schedule on python-can's virtual bus, on a clock this test controls (a machine
    # that takes no time), so that the counts are the schedule's, not this machine's speed
    b = Bench(cfg, scenario, realtime=realtime, clock=SimClock() if realtime else None)
    r = b.run()
    assert len(r.frames) > 1000
    assert _queued(b.host.sender.bus) == 0           # was: every frame of the run, never read
    for node in [b.controller, *b.drivers]:
        assert _queued(node.bus) <= 8                # what arrived after a node's last poll
    assert b.host.controller_state == "ACTIVE"
    assert b.host.rx_frames >= 3                    # ControllerState at 10 Hz for 0.4 s


def test_the_lockstep_host_is_only_delivered_what_it_reads(cfg):
    b = Bench(cfg, SHORT)
    r = b.run()
    states = sum(1 for m in r.frames if m.arbitration_id == 0x300)
    assert b.host.rx_frames == states                # its acceptance filter: ControllerState only


#: the controller owns the deadline; the plant and every driver share one task (one instant)
RT_TASKS = ["controller", "drivers"]


def test_real_time_runs_the_controller_first_and_wakes_once_per_period(cfg):
    b = Bench(cfg, SHORT, realtime=True, clock=SimClock())
    r = b.run()
    names = [t.name for t in b.sched.tasks]
    assert names[:2] == RT_TASKS                     # the controller owns the deadline: first
    tasks = r.scheduler_stats["tasks"]
    assert tasks["drivers"]["period_s"] == pytest.approx(1e-3)   # the plant steps up to each wake-up
    for name in RT_TASKS:                            # every 1 ms slot of the 0.4 s run, from t = 0
        assert tasks[name]["ticks"] == 401 and tasks[name]["skipped"] == 0, name
    assert b.plant.time == pytest.approx(0.4, abs=1e-12)


def test_real_time_on_a_slow_machine_accounts_for_every_slot(cfg):
    # a machine that stalls for 3.5 ms inside the plant step at t = 0.1 s, and runs every tick of
    # the controller 0.3 ms long after t = 0.3 s: overruns and skipped slots, all accounted for
    clock = SimClock()
    b = Bench(cfg, SHORT, realtime=True, clock=clock)
    advance = b.plant.advance

    def slow_plant(now):
        advance(now)
        if abs(now - 0.1) < 1e-9:
            clock.advance(0.0035)
    b.plant.advance = slow_plant
    tick = b.controller.tick

    def slow_controller(now):
        tick(now)
        if now >= 0.3:
            clock.advance(0.0012)                    # longer than its 1 ms period
    b.controller.tick = slow_controller
    r = b.run()
    tasks = r.scheduler_stats["tasks"]
    for name in RT_TASKS:
        t = tasks[name]
        assert t["ticks"] + t["skipped"] == b.sched.task(name).k, name
        assert t["ticks"] + t["skipped"] >= 401, name           # nothing lost, from t = 0
        assert t["skipped"] > 0 and t["overruns"] > 0, name
    c = tasks["controller"]
    # from t = 0.3 s every controller tick overruns (1.2 ms > 1 ms) and skips the next slot
    assert c["overruns"] >= 50 and c["late_us_max"] > 0
    # the plant catches up in its fixed steps, whatever the wake-ups were
    steps = b.plant.time / cfg.plant.step_s
    assert steps == pytest.approx(round(steps), abs=1e-6) and b.plant.time >= 0.4 - 1e-9


def test_real_time_on_the_wall_clock_starts_at_zero_and_runs_or_skips_every_slot(cfg):
    b = Bench(cfg, SHORT, realtime=True)            # this machine, at whatever speed it has now
    r = b.run()
    tasks = r.scheduler_stats["tasks"]
    for name in RT_TASKS:
        t = tasks[name]
        # every slot from t = 0 is run or skipped (was: the setup time's slots were neither)
        assert t["ticks"] > 0 and t["ticks"] + t["skipped"] == b.sched.task(name).k >= 401, name
    steps = b.plant.time / cfg.plant.step_s
    assert steps == pytest.approx(round(steps), abs=1e-6)     # fixed steps, never a partial one
    assert r.wall_s >= r.sim_s                                 # paced: never faster than the clock


def test_the_host_survives_a_broken_interface_and_bad_state_frames(cfg):
    import can

    from holocart.sim.bench.host import ScenarioHost

    class Flaky(can.BusABC):
        def __init__(self, frames):
            self.frames = list(frames)
            self.sent = []
            super().__init__(channel="flaky")

        def _recv_internal(self, timeout):
            if not self.frames:
                return None, False
            f = self.frames.pop(0)
            if isinstance(f, Exception):
                raise f
            return f, False

        def send(self, msg, timeout=None):
            self.sent.append(msg)

    state = lambda data, **kw: can.Message(arbitration_id=0x300, data=data, is_extended_id=False, **kw)  # noqa: E731
    good = bytes([1, 0, 0, 0, 0, 0, 0, 0])      # state ACTIVE
    bus = Flaky([state(good[:3]),                                          # wrong length
                 can.Message(arbitration_id=0x300, data=good, is_extended_id=True),
                 can.CanOperationError("interface down"),                  # ends this tick's poll
                 state(good)])
    host = ScenarioHost(SHORT, bus, cfg.bus.protocol.command_rate_hz)
    host.tick(0.0)
    assert host.rx_errors == 1 and host.rx_frames == 2 and host.controller_state is None
    assert bus.sent                                                        # ENABLE went out anyway
    host.tick(0.005)
    assert host.controller_state == "ACTIVE" and host.rx_frames == 3
    bus.shutdown()


def test_telemetry_at_a_lower_rate_is_every_kth_sample_and_the_wire_is_unchanged(cfg):
    full = Bench(cfg, SHORT).run()
    quarter = Bench(cfg, SHORT, telemetry_hz=cfg.controller.loop_rate_hz / 4).run()
    assert [(f[0], f[1], f[2]) for f in quarter.wire] == [(f[0], f[1], f[2]) for f in full.wire]
    t_full, t_q = full.telemetry["t"], quarter.telemetry["t"]
    assert len(t_full) == 401 and len(t_q) == 101          # 0 .. 0.4 s every 1 ms / every 4 ms
    for key, col in quarter.telemetry.items():
        assert (col == full.telemetry[key][::4]).all(), key


def test_lockstep_runs_a_rate_group_as_one_task_and_the_plant_in_its_own_steps(cfg):
    fine = with_plant(cfg, step_s=0.0005)       # two plant steps per driver tick
    b = Bench(fine, SHORT)
    b.run()
    assert [t.name for t in b.sched.tasks] == ["lockstep"]           # plant, drivers, ..., one task
    assert b.sched.task("lockstep").period_s == pytest.approx(1e-3)  # the plant read every 1 ms
    assert b.sched.task("lockstep").ticks == 401
    assert b.plant.time == pytest.approx(0.4, abs=1e-12) and b.plant._steps == 800
    odd = with_plant(cfg, step_s=0.0003)        # not a whole number of steps per read: its own task
    b = Bench(odd, SHORT)
    b.run()
    assert [t.name for t in b.sched.tasks] == ["plant", "drivers", "controller", "host", "observers"]
    assert b.sched.task("plant").period_s == pytest.approx(0.0003)


def test_a_lockstep_run_keeps_the_collector_off_and_restores_it(cfg):
    import gc

    b = Bench(cfg, SHORT)
    advance, seen = b.plant.advance, []

    def watched(now):
        seen.append(gc.isenabled())
        advance(now)
    b.plant.advance = watched
    assert gc.isenabled()
    r = b.run()
    assert len(seen) == 401 and not any(seen)      # off for every tick of the run
    assert gc.isenabled() and gc.get_freeze_count() == 0 and r.realtime_policy is None


SIDEWAYS = Scenario.model_validate({"name": "sideways", "phases": [{"name": "left", "for_s": 1.5, "twist": [0, 0.2, 0]}]})


@pytest.mark.parametrize("seed", [1, 2])
def test_real_time_on_a_host_that_stalls_keeps_the_wheels_together(cfg, seed):
    """A third of the wake-ups late by up to 1.8 driver periods: the drivers still read the plant
    at the instant it was stepped to, so every wheel follows its setpoint and a sideways Mecanum
    robot keeps its heading (as separate tasks, reading later times than the plant's, the rear
    wheels ran 2 % fast: 0.08 rad/s over this bound)."""
    clock = StallClock(seed, p=0.3, max_s=0.0018)
    r = Bench(cfg, SIDEWAYS, realtime=True, clock=clock).run()
    assert clock.stalls > 300
    tel = r.telemetry
    settled = tel["t"] > 0.8
    true = tel["true_wheel_speeds"][settled].mean(axis=0)
    want = tel["setpoints"][settled].mean(axis=0)
    assert abs(true - want).max() <= 0.02 * abs(want).max(), (true, want)
    assert abs(tel["true_heading"]).max() <= 0.005


def test_lockstep_leaves_the_controller_stages_untimed_real_time_times_them(cfg):
    lockstep = Bench(cfg, SHORT)
    lockstep.run()
    assert lockstep.controller.ticks == 401
    assert all(s["count"] == 0 for s in lockstep.controller.stage_stats().values())
    realtime = Bench(cfg, SHORT, realtime=True, clock=SimClock())
    realtime.run()
    assert all(s["count"] == 401 for s in realtime.controller.stage_stats().values())


def test_the_last_telemetry_sample_is_the_plant_at_the_end_of_the_run(cfg):
    b = Bench(cfg, SHORT)
    tel = b.run().telemetry
    x, y, heading, vx, vy, wz, speeds, slip, currents = b.plant.sample()
    assert tel["t"][-1] == pytest.approx(0.4, abs=1e-12)
    assert [tel[k][-1] for k in ("true_x", "true_y", "true_heading", "true_vx", "true_vy", "true_wz")] == \
        [x, y, heading, vx, vy, wz]
    assert list(tel["true_wheel_speeds"][-1]) == list(speeds) and list(tel["wheel_slip"][-1]) == list(slip)
    assert list(tel["currents"][-1]) == list(currents) and vx > 0.2


def test_the_last_telemetry_sample_is_the_controller_at_the_end_of_the_run(cfg):
    """Every controller column of the last sample is what the controller holds after its last
    tick (a packed row in the wrong order, or a column cut at the wrong offset, fails here)."""
    b = Bench(cfg, SHORT)
    tel = b.run().telemetry
    c = b.controller
    got = [tel[k][-1] for k in ("odom_x", "odom_y", "odom_heading", "odom_vx", "odom_vy", "odom_wz",
                                "cmd_vx", "cmd_vy", "cmd_wz", "slip_residual", "state", "saturations")]
    assert got == [*c.odom_pose, *c.odom_twist, *c.cmd_twist, c.slip_residual, c.state, c.saturation_events]
    assert list(tel["setpoints"][-1]) == list(c.wheel_setpoints)
    assert list(tel["measured_wheel_speeds"][-1]) == list(c.wheel_speeds)
    assert c.odom_pose[0] > 0.05 and min(abs(s) for s in c.wheel_setpoints) > 1.0 and tel["state"].dtype == float


@pytest.mark.parametrize("telemetry_hz", [None, 250.0], ids=["every-tick", "every-4th-tick"])
def test_the_bus_load_column_is_the_window_of_the_frames_on_the_wire(cfg, telemetry_hz):
    """Worked out again from the frame log: each frame is booked at the first controller tick at
    or after its end of transmission, and a sample's load is the bits booked in (t - 0.1 s, t]."""
    import bisect

    import numpy as np

    from holocart.bus.bits import frame_bits
    from holocart.sim.bench.bench import LOAD_WINDOW_S

    r = Bench(cfg, SHORT, telemetry_hz=telemetry_hz).run()
    ticks = [k * 1_000_000 / 1e9 for k in range(401)]        # the scheduler's instants (ns / 1e9)
    booked = [0] * len(ticks)
    for end, aid, data, ext, rtr, dlc, _ in r.wire:
        booked[bisect.bisect_left(ticks, end)] += frame_bits(aid, data, ext, rtr, dlc)
    want = []
    for t in r.telemetry["t"]:
        k = ticks.index(t)
        first = bisect.bisect_right(ticks, t - LOAD_WINDOW_S)   # ticks after t - window
        want.append(100.0 * sum(booked[first:k + 1]) / (cfg.bus.bitrate * LOAD_WINDOW_S))
    got = r.telemetry["bus_load_pct"]
    assert len(got) == (401 if telemetry_hz is None else 101) and np.array_equal(got, want)
    assert r.bus_load_peak_pct == max(w for w, t in zip(want, r.telemetry["t"]) if t >= LOAD_WINDOW_S - 1e-9) > 20.0
    assert r.bus_bits == sum(booked)
