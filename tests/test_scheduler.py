"""Clocks and the fixed-rate scheduler: ordering, exact grids, overruns, stats, both clocks."""

from __future__ import annotations

import json
import math
import time

import pytest

from holocart.firmware.runtime.clock import DEFAULT_SPIN_S, RealClock, SimClock, measure_lateness, to_ns
from holocart.firmware.runtime.scheduler import Scheduler


# --- clocks ----------------------------------------------------------------------------------------

def test_sim_clock_moves_only_forward_and_only_when_told():
    c = SimClock()
    assert c.now() == 0.0 and c.now_ns() == 0 and c.simulated
    c.advance_to(0.25)
    assert c.now() == 0.25 and c.now_ns() == 250_000_000
    c.advance(0.001)
    assert c.now_ns() == 251_000_000
    c.sleep_until(0.1)  # a deadline in the past returns at once, time does not go back
    assert c.now() == 0.251
    c.sleep_until(1.0)
    assert c.now() == 1.0
    with pytest.raises(ValueError):
        c.advance_to(0.5)
    with pytest.raises(ValueError):
        c.advance(-1e-3)


def test_real_clock_starts_at_zero_and_never_wakes_early():
    for spin in (0.0, DEFAULT_SPIN_S):
        m0 = time.monotonic_ns()
        c = RealClock(spin_s=spin)
        t0_ns = c.now_ns()
        m1 = time.monotonic_ns()
        assert 0 <= t0_ns <= m1 - m0 and not c.simulated     # zero at construction
        t0 = t0_ns / 1e9
        for k in range(1, 6):
            deadline = t0 + 0.002 * k
            c.sleep_until(deadline)
            assert c.now_ns() >= to_ns(deadline)
    with pytest.raises(ValueError):
        RealClock(spin_s=-1.0)


def test_measure_lateness_reports_percentiles_and_cpu():
    r = measure_lateness(DEFAULT_SPIN_S, period_s=1e-3, samples=50)
    assert set(r) >= {"p50_us", "p99_us", "p999_us", "max_us", "cpu_pct", "skipped"}
    assert 0.0 <= r["p50_us"] <= r["p99_us"] <= r["max_us"]


# --- ordering and grids ----------------------------------------------------------------------------

def test_tasks_due_at_the_same_instant_run_in_registration_order():
    clock = SimClock()
    s = Scheduler(clock)
    log = []
    s.add("plant", 0.0005, lambda now: log.append(("plant", now)))
    s.add("driver", 0.001, lambda now: log.append(("driver", now)))
    s.add("controller", 0.001, lambda now: log.append(("controller", now)))
    s.run_until(0.002)
    assert log == [("plant", 0.0), ("driver", 0.0), ("controller", 0.0),
                   ("plant", 0.0005),
                   ("plant", 0.001), ("driver", 0.001), ("controller", 0.001),
                   ("plant", 0.0015),
                   ("plant", 0.002), ("driver", 0.002), ("controller", 0.002)]
    assert clock.now() == 0.002


def test_grids_of_different_rates_meet_exactly_without_drift():
    clock = SimClock()
    s = Scheduler(clock, samples=16)
    meets = []
    seen = {}

    def mark(name):
        def fn(now):
            seen.setdefault(now, []).append(name)
        return fn

    s.add("a", 1 / 1000, mark("a"))
    s.add("b", 1 / 500, mark("b"))
    s.add("c", 1 / 3000, mark("c"))
    s.run_until(10.0)
    st = s.stats()["tasks"]
    assert st["a"]["ticks"] == 10_001 and st["b"]["ticks"] == 5_001
    # 1/3000 s is 333_333 ns on the grid (documented rounding): 10 s holds 30_000 such slots
    assert st["c"]["ticks"] == 10_000_000_000 // 333_333 + 1
    for now, names in seen.items():
        if "b" in names:
            meets.append(now)
            assert names[:2] == ["a", "b"]  # every b instant is an a instant, in order
    assert len(meets) == 5_001
    assert clock.now() == 10.0


def test_a_cyclic_task_runs_its_rows_when_and_in_the_order_tasks_of_their_own_would():
    rates = [("fast", 0.001), ("half", 0.002), ("fast2", 0.001), ("fifth", 0.005), ("tenth", 0.01)]

    def record(log):
        return [(name, p, (lambda now, name=name: log.append((round(now * 1e6), name)))) for name, p in rates]
    alone, grouped = [], []
    s = Scheduler(SimClock())
    for name, p, fn in record(alone):
        s.add(name, p, fn)
    s.run_until(0.05)
    g = Scheduler(SimClock())
    task = g.add_cyclic("group", record(grouped))
    g.run_until(0.05)
    assert grouped == alone and len(alone) == 51 + 26 + 51 + 11 + 6
    assert [t.name for t in g.tasks] == ["group"] and task.period_ns == 1_000_000 and task.ticks == 51
    with pytest.raises(ValueError, match="0.0015|1500000 ns"):
        Scheduler(SimClock()).add_cyclic("odd", [("a", 0.001, print), ("b", 0.0015, print)])
    with pytest.raises(ValueError):
        Scheduler(SimClock()).add_cyclic("empty", [])


def test_a_cyclic_task_keeps_its_rows_on_the_grid_across_skipped_slots():
    clock = SimClock()
    seen = []

    def slow(now):                  # the 1 ms row overruns at 3 ms by 1.5 ms: slot 4 is skipped
        seen.append(("fast", round(now * 1e3, 3)))
        if abs(now - 0.003) < 1e-9:
            clock.advance(0.0015)
    s = Scheduler(clock)
    s.add_cyclic("g", [("fast", 0.001, slow), ("even", 0.002, lambda now: seen.append(("even", round(now * 1e3, 3))))])
    s.run_until(0.008)
    evens = [t for name, t in seen if name == "even"]
    assert evens == [0.0, 2.0, 6.0, 8.0]          # on the 2 ms grid, never at an odd slot (5 ms)
    assert s.task("g").skipped == 1


def test_phase_offsets_the_grid():
    clock = SimClock()
    s = Scheduler(clock)
    times = []
    s.add("t", 0.01, times.append, phase_s=0.003)
    s.run_until(0.035)
    assert times == pytest.approx([0.003, 0.013, 0.023, 0.033], abs=1e-12)


def test_run_until_includes_a_deadline_at_t_end_and_run_for_composes():
    clock = SimClock()
    s = Scheduler(clock)
    times = []
    s.add("t", 0.1, times.append)
    s.run_until(0.2)
    assert times == [0.0, 0.1, 0.2]
    s.run_for(0.15)
    assert times == [0.0, 0.1, 0.2, 0.3]
    assert clock.now() == pytest.approx(0.35)
    s.run_for(0.05)
    assert times[-1] == pytest.approx(0.4)


def test_task_registered_late_starts_at_the_next_grid_point():
    clock = SimClock(start_s=0.0105)
    s = Scheduler(clock)
    times = []
    s.add("t", 0.01, times.append)
    s.run_until(0.05)
    assert times == pytest.approx([0.02, 0.03, 0.04, 0.05])


def test_bad_registrations_raise():
    s = Scheduler(SimClock())
    s.add("x", 0.001, lambda now: None)
    with pytest.raises(ValueError):
        s.add("x", 0.001, lambda now: None)
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError):
            s.add(f"p{bad}", bad, lambda now: None)
    with pytest.raises(ValueError):
        s.add("ph", 0.001, lambda now: None, phase_s=-1.0)
    with pytest.raises(TypeError):
        s.add("nc", 0.001, 42)
    with pytest.raises(ValueError):
        Scheduler(SimClock()).run_until(math.inf)


# --- overruns ----------------------------------------------------------------------------------------

def _slow_run():
    """A 1 ms task that models 2.5 ms of execution every 10th tick, next to a 1 ms bystander."""
    clock = SimClock()
    s = Scheduler(clock)
    n = {"k": 0}
    bystander_times = []

    def slow(now):
        n["k"] += 1
        if n["k"] % 10 == 0:
            clock.advance(0.0025)

    s.add("slow", 0.001, slow)
    s.add("bystander", 0.001, bystander_times.append)
    s.run_until(0.1)
    return s, bystander_times


def test_slow_task_overruns_are_counted_and_missed_slots_skipped():
    s, bystander = _slow_run()
    st = s.stats()["tasks"]
    slow = st["slow"]
    # every 10th tick ends 2.5 ms after its start: past its next deadline (overrun), and the
    # slots it covered are skipped, not run in a burst
    assert slow["overruns"] > 0
    assert slow["skipped"] == 2 * slow["overruns"]
    assert slow["ticks"] + slow["skipped"] <= 101
    # the bystander runs late after each overrun, and that lateness is measured
    assert st["bystander"]["late_us_max"] == pytest.approx(2500.0)
    assert st["bystander"]["overruns"] > 0  # it too ended after its next deadline those times
    assert bystander == sorted(bystander)


def test_lockstep_overrun_stats_are_deterministic():
    a, ta = _slow_run()
    b, tb = _slow_run()
    keys = ("ticks", "overruns", "skipped", "late_us_p50", "late_us_p99", "late_us_max")
    for name in ("slow", "bystander"):
        sa, sb = a.stats()["tasks"][name], b.stats()["tasks"][name]
        assert {k: sa[k] for k in keys} == {k: sb[k] for k in keys}
    assert ta == tb


def test_overrun_callback_and_add_node_poll_then_tick():
    clock = SimClock()
    s = Scheduler(clock)

    class SlowNode:
        name = "node"

        def __init__(self):
            self.calls = []
            self.overruns = 0

        def poll(self, now):
            self.calls.append(("poll", now))

        def tick(self, now):
            self.calls.append(("tick", now))
            if len(self.calls) == 6:
                clock.advance(0.0015)

        def note_overrun(self, n=1):
            self.overruns += n

    node = SlowNode()
    s.add_node(node, 0.001)
    s.run_until(0.005)
    assert node.calls[:4] == [("poll", 0.0), ("tick", 0.0), ("poll", 0.001), ("tick", 0.001)]
    assert node.overruns == 1 == s.stats()["tasks"]["node"]["overruns"]


def test_cpu_overruns_count_measured_execution_time_without_changing_the_schedule():
    clock = SimClock()
    s = Scheduler(clock)

    def busy(now):
        t = time.perf_counter_ns()
        while time.perf_counter_ns() - t < 200_000:  # 0.2 ms of real work in a 0.1 ms period
            pass

    s.add("busy", 0.0001, busy)
    s.run_until(0.001)
    st = s.stats()["tasks"]["busy"]
    assert st["ticks"] == 11 and st["overruns"] == 0 and st["skipped"] == 0
    assert st["cpu_overruns"] == 11
    assert st["exec_us_max"] >= 200.0


# --- control -------------------------------------------------------------------------------------------

def test_stop_from_a_task_returns_after_that_tick():
    clock = SimClock()
    s = Scheduler(clock)
    times = []

    def fn(now):
        times.append(now)
        if len(times) == 3:
            s.stop()

    s.add("t", 0.01, fn)
    s.run_until(1.0)
    assert times == pytest.approx([0.0, 0.01, 0.02])
    assert clock.now() == pytest.approx(0.02)
    s.run_until(0.04)  # runs again after a stop
    assert times == pytest.approx([0.0, 0.01, 0.02, 0.03, 0.04])


def test_paused_task_keeps_its_grid_and_counts_nothing():
    clock = SimClock()
    s = Scheduler(clock)
    times = []
    s.add("t", 0.01, times.append)
    s.run_until(0.02)
    s.set_enabled("t", False)
    s.run_until(0.05)
    s.set_enabled("t", True)
    s.run_until(0.07)
    assert times == pytest.approx([0.0, 0.01, 0.02, 0.06, 0.07])
    st = s.stats()["tasks"]["t"]
    assert st["ticks"] == 5 and st["overruns"] == 0 and st["skipped"] == 0


def test_task_exceptions_propagate_or_are_counted():
    def boom(now):
        raise RuntimeError("bug")

    s = Scheduler(SimClock())
    s.add("boom", 0.001, boom)
    with pytest.raises(RuntimeError):
        s.run_until(0.01)
    assert s.next_deadline() == 0.001  # still scheduled: a caller may handle it and go on
    s2 = Scheduler(SimClock(), catch_exceptions=True)
    s2.add("boom", 0.001, boom)
    s2.run_until(0.0095)
    assert s2.stats()["tasks"]["boom"]["errors"] == 10


def test_stats_are_a_plain_json_dict():
    s, _ = _slow_run()
    st = s.stats()
    json.dumps(st)
    assert st["clock"] == "sim"
    t = st["tasks"]["slow"]
    for key in ("ticks", "overruns", "skipped", "cpu_overruns", "exec_us_mean", "exec_us_max",
                "late_us_p50", "late_us_p99", "late_us_p999", "late_us_max", "period_s"):
        assert key in t


def test_optional_thread_cpu_time_per_tick():
    s = Scheduler(SimClock(), cpu_time=True)

    def busy(now):   # 0.1 ms of this thread's own CPU time, however long a busy machine makes it
        t = time.thread_time_ns()
        while time.thread_time_ns() - t < 100_000:
            pass

    s.add("busy", 0.001, busy)
    s.run_until(0.009)
    st = s.stats()["tasks"]["busy"]
    assert st["cpu_us_max"] >= st["cpu_us_mean"] >= 100.0
    assert Scheduler(SimClock()).stats()["tasks"] == {}
    s2 = Scheduler(SimClock())
    s2.add("x", 0.001, lambda now: None)
    s2.run_until(0.002)
    assert s2.stats()["tasks"]["x"]["cpu_us_mean"] is None


def test_lateness_ring_keeps_the_last_samples():
    clock = SimClock()
    s = Scheduler(clock, samples=8)
    s.add("t", 0.001, lambda now: None)
    s.run_until(0.1)
    task = s.task("t")
    assert len(task.lateness_us()) == 8
    assert task.stats()["ticks"] == 101


# --- real time ----------------------------------------------------------------------------------------

def test_real_time_run_keeps_the_rate_and_measures_lateness():
    clock = RealClock()
    s = Scheduler(clock)
    times = []
    phase = to_ns(clock.now() + 0.005) / 1e9
    task = s.add("t", 0.002, times.append, phase_s=phase)
    k0 = task.k     # 0, unless this machine took longer than 5 ms to get here: then later slots
    t_end = phase + 0.099  # slots phase + k * 2 ms, k = 0..49
    s.run_until(t_end)
    st = s.stats()
    assert st["clock"] == "real"
    t = st["tasks"]["t"]
    # every slot run or skipped (a last late tick may also skip slots past the end)
    assert t["ticks"] + t["skipped"] == task.k - k0 >= 50 - k0
    assert all(b > a for a, b in zip(times, times[1:]))
    assert all(tk >= phase + 0.002 * k0 - 1e-9 for tk in times)  # never before its slot
    assert clock.now() >= t_end
    assert t["late_samples"] == t["ticks"] and t["late_us_p50"] >= 0.0


def test_start_over_puts_every_task_on_its_first_slot_after_a_restart():
    clock = RealClock()
    s = Scheduler(clock)
    time.sleep(0.003)                              # setup takes a while after the clock started
    a = s.add("a", 0.001, lambda now: None)
    b = s.add("b", 0.002, lambda now: None, phase_s=0.0005)
    assert a.k >= 3 and b.k >= 2                   # registered late: the setup's slots are gone
    clock.restart()
    s.start_over()
    assert (a.k, a.deadline_ns, b.k, b.deadline_ns) == (0, 0, 0, 500_000)
    assert s.next_deadline() == 0.0
    s.run_until(0.01)
    st = s.stats()["tasks"]
    # every slot from 0 run or skipped: a (0..10 ms) and b (0.5..8.5 ms), and the slots a last
    # late tick skipped past the end
    assert st["a"]["ticks"] + st["a"]["skipped"] == a.k >= 11
    assert st["b"]["ticks"] + st["b"]["skipped"] == b.k >= 5
    with pytest.raises(RuntimeError):
        s.start_over()                             # only before the first run


def test_real_time_overrun_is_a_tick_that_ends_after_its_next_deadline():
    clock = RealClock()
    s = Scheduler(clock)
    n = {"k": 0}

    def fn(now):
        n["k"] += 1
        if n["k"] == 3:
            time.sleep(0.0065)  # 3+ periods

    s.add("t", 0.002, fn, phase_s=to_ns(clock.now() + 0.002) / 1e9)
    s.run_for(0.03)
    t = s.stats()["tasks"]["t"]
    assert t["overruns"] >= 1 and t["skipped"] >= 3
