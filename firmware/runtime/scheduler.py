"""One fixed-rate scheduler for every task of a run: nodes, periodic work, the plant.

Deadlines are an integer-nanosecond grid per task, `phase + k * period`, so they never drift and
tasks whose grids meet (1 kHz and 500 Hz every 2 ms) are due at *exactly* the same instant.

Order. Tasks due at the same instant run in registration order. That is the hook for the bench:
it registers the plant step first, then the drivers, then the controller, so at every instant
physics advances, the drivers read encoders and send feedback, and the controller sees that
feedback in the same instant (a frame sent earlier in an instant is received by a node that
polls later in it).

Clocks. Under a `SimClock` the scheduler jumps the clock to each next deadline (lockstep, as fast
as the CPU allows, deterministic). Under a `RealClock` it sleeps/spins to the deadline.

Overruns, one definition for both clocks: a tick is an overrun when the clock, read after the
tick, is past the task's next deadline. Under a RealClock that is a tick that ran too long (or
was preempted). Under a SimClock time stands still during a tick, so overruns happen only when a
task models its own execution time by advancing the clock (`SimClock.advance`); lockstep runs
are therefore deterministic. The missed slots are skipped (no burst of catch-up ticks) and
counted in `skipped`. Separately, `cpu_overruns` counts ticks whose measured execution time
(wall time spent inside the task, `perf_counter_ns`) exceeded the period: informational, machine
dependent, never changes the schedule; it is how a lockstep run tells you that the same firmware
would not keep up in real time.

Periods are rounded to whole nanoseconds (1/3000 s runs at 333_333 ns: 0.33 ns/tick slow, 1 ms per
~3000 s); every rate whose period is a whole number of ns (any rate dividing 1 GHz) is exact.

Lateness = clock at tick start - deadline (0 in lockstep unless a task advanced the clock); the
last `samples` values per task are kept for p50/p99/p99.9; max and totals cover the whole run.
"""

from __future__ import annotations

import heapq
import logging
import math
import time
from array import array
from typing import Callable

from holocart.firmware.runtime.clock import Clock, to_ns

log = logging.getLogger(__name__)

__all__ = ["Scheduler", "Task"]

_NS = 1_000_000_000


class Task:
    """One scheduled task and its statistics."""

    __slots__ = ("name", "period_ns", "phase_ns", "fn", "index", "k", "deadline_ns", "enabled",
                 "on_overrun", "ticks", "overruns", "skipped", "cpu_overruns", "errors",
                 "exec_ns_total", "exec_ns_max", "late_ns_max", "_late", "_late_n",
                 "cpu_ns_total", "cpu_ns_max", "cpu_measured", "_late_cap")

    def __init__(self, name: str, period_ns: int, phase_ns: int, fn: Callable[[float], object],
                 index: int, on_overrun: Callable[[int], None] | None, samples: int):
        self.name = name
        self.period_ns = period_ns
        self.phase_ns = phase_ns
        self.fn = fn
        self.index = index
        self.k = 0
        self.deadline_ns = phase_ns
        self.enabled = True
        self.on_overrun = on_overrun
        self.ticks = 0
        self.overruns = 0
        self.skipped = 0
        self.cpu_overruns = 0
        self.errors = 0
        self.exec_ns_total = 0
        self.exec_ns_max = 0
        self.late_ns_max = 0
        self.cpu_ns_total = 0
        self.cpu_ns_max = 0
        self.cpu_measured = False
        self._late = array("q", bytes(8 * samples))  # ring of the last `samples` lateness values
        self._late_cap = samples
        self._late_n = 0

    @property
    def period_s(self) -> float:
        return self.period_ns / _NS

    def lateness_us(self) -> list[float]:
        """The kept lateness samples (us), oldest first."""
        n = len(self._late)
        if self._late_n <= n:
            vals = self._late[: self._late_n]
        else:
            i = self._late_n % n
            vals = self._late[i:] + self._late[:i]
        return [v / 1000.0 for v in vals]

    def stats(self) -> dict:
        lat = sorted(self.lateness_us())

        def q(p: float) -> float:
            if not lat:
                return 0.0
            return lat[min(len(lat) - 1, int(math.floor(p * len(lat))))]

        ticks = self.ticks
        return {
            "period_s": self.period_s,
            "ticks": ticks,
            "overruns": self.overruns,
            "skipped": self.skipped,
            "cpu_overruns": self.cpu_overruns,
            "errors": self.errors,
            "exec_us_mean": self.exec_ns_total / ticks / 1000.0 if ticks else 0.0,
            "exec_us_max": self.exec_ns_max / 1000.0,
            "exec_us_total": self.exec_ns_total / 1000.0,
            # thread CPU time (Scheduler(cpu_time=True) only; None otherwise)
            "cpu_us_mean": (self.cpu_ns_total / ticks / 1000.0 if ticks else 0.0) if self.cpu_measured else None,
            "cpu_us_max": self.cpu_ns_max / 1000.0 if self.cpu_measured else None,
            "late_us_p50": q(0.5),
            "late_us_p99": q(0.99),
            "late_us_p999": q(0.999),
            "late_us_max": self.late_ns_max / 1000.0,
            "late_samples": len(lat),
        }


class Scheduler:
    """Runs fixed-rate tasks under one clock (SimClock: lockstep; RealClock: real time).

    Tasks are `fn(now)` callables; `now` is the clock reading at the tick start, in seconds.
    """

    def __init__(self, clock: Clock, samples: int = 65536, catch_exceptions: bool = False,
                 cpu_time: bool = False):
        """samples: lateness values kept per task for the percentiles.

        cpu_time: also measure each tick's thread CPU time (time.thread_time_ns, ~0.3 us per
        read here) next to its wall-clock execution time; in real time the difference is time
        spent preempted.

        catch_exceptions: False (default) lets an exception from a task propagate out of
        run_until (a bug in a test or the bench should fail loudly). True counts it in the task's
        `errors` and keeps running, as a long real-time run may prefer. Firmware nodes never
        raise from tick by design either way.
        """
        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        self.clock = clock
        self.samples = samples
        self.catch_exceptions = catch_exceptions
        self.cpu_time = bool(cpu_time)
        self.tasks: list[Task] = []
        self._by_name: dict[str, Task] = {}
        self._heap: list[tuple[int, int, Task]] = []
        self._stop = False
        self._running = False
        self._start_ns = clock.now_ns()

    # --- registration -----------------------------------------------------------------------------
    def add(self, name: str, period_s: float, fn: Callable[[float], object], phase_s: float = 0.0,
            on_overrun: Callable[[int], None] | None = None) -> Task:
        """Run fn(now) every period_s from the first grid point phase_s + k*period_s >= now.

        phase_s is measured from the clock's epoch (0), so two tasks with the same phase meet
        whatever the time of registration. on_overrun(n) is called after a tick that overran
        (n = 1 per overrun) so a node can report its own overruns on the bus.
        """
        if name in self._by_name:
            raise ValueError(f"task name {name!r} is already registered")
        if not (period_s > 0.0 and math.isfinite(period_s)):
            raise ValueError(f"task {name!r}: period_s must be a finite number > 0, got {period_s}")
        period_ns = to_ns(period_s)
        if period_ns < 1:
            raise ValueError(f"task {name!r}: period_s {period_s} is below 1 ns")
        if not (phase_s >= 0.0 and math.isfinite(phase_s)):
            raise ValueError(f"task {name!r}: phase_s must be a finite number >= 0, got {phase_s}")
        if not callable(fn):
            raise TypeError(f"task {name!r}: fn must be callable, got {type(fn).__name__}")
        task = Task(name, period_ns, to_ns(phase_s), fn, len(self.tasks), on_overrun, self.samples)
        task.cpu_measured = self.cpu_time
        now = self.clock.now_ns()
        if now > task.phase_ns:  # registered late: start at the first grid point not in the past
            task.k = -(-(now - task.phase_ns) // period_ns)
            task.deadline_ns = task.phase_ns + task.k * period_ns
        self.tasks.append(task)
        self._by_name[name] = task
        heapq.heappush(self._heap, (task.deadline_ns, task.index, task))
        return task

    def add_node(self, node, period_s: float, phase_s: float = 0.0, name: str | None = None) -> Task:
        """A firmware node: each tick is node.poll(now) then node.tick(now).

        If the node has `note_overrun(n)`, it is told about its overruns (the controller reports
        them in ControllerState).
        """
        poll = node.poll
        tick = node.tick

        def run(now: float) -> None:
            poll(now)
            tick(now)

        return self.add(name or node.name, period_s, run, phase_s,
                        on_overrun=getattr(node, "note_overrun", None))

    def add_cyclic(self, name: str, rows: list[tuple[str, float, Callable[[float], object]]],
                   on_overrun: Callable[[int], None] | None = None) -> Task:
        """Rows (name, period_s, fn) whose periods are whole multiples of the shortest, as one task
        of that period: a cyclic executive. At each slot the rows due run in the order given, at
        the grid points (phase 0) tasks of their own would have, in the order tasks registered in
        that order would run; one dispatch per slot instead of one per row. Raises ValueError
        when a period is not a whole multiple of the shortest (then register them as tasks)."""
        if not rows:
            raise ValueError(f"cyclic task {name!r}: no rows")
        periods = [to_ns(p) for _, p, _ in rows]
        base = min(periods)
        if base < 1:
            raise ValueError(f"cyclic task {name!r}: a period below 1 ns")
        for (row, _, _), p in zip(rows, periods):
            if p % base:
                raise ValueError(f"cyclic task {name!r}: {row}'s period {p} ns is not a whole multiple "
                                 f"of the shortest, {base} ns")
        every = tuple(p // base for p in periods)
        fns = tuple(fn for _, _, fn in rows)
        if all(k == 1 for k in every):
            def run(now: float) -> None:
                for fn in fns:
                    fn(now)
        else:
            plan = tuple(zip(every, fns))

            def run(now: float) -> None:
                k = task.k                  # this slot's index on the grid (skipped slots count)
                for div, fn in plan:
                    if div == 1 or k % div == 0:
                        fn(now)
        task = self.add(name, base / _NS, run, on_overrun=on_overrun)
        return task

    def task(self, name: str) -> Task:
        return self._by_name[name]

    def start_over(self, at_s: float = 0.0) -> None:
        """Put every task back on its first grid point at or after `at_s` (default 0: the epoch of
        a clock just restarted).

        For a clock restarted after the tasks were registered (a real-time run's t = 0 is when its
        loop starts, not when setup began): without this, tasks registered during setup keep the
        first grid point after their registration time, and the slots of the setup time are
        neither run nor skipped. Only before the first run."""
        if self._running or any(t.ticks or t.skipped for t in self.tasks):
            raise RuntimeError("Scheduler.start_over is for a schedule that has not run yet")
        at = to_ns(at_s)
        for task in self.tasks:
            task.k = -(-(at - task.phase_ns) // task.period_ns) if at > task.phase_ns else 0
            task.deadline_ns = task.phase_ns + task.k * task.period_ns
        self._heap = [(t.deadline_ns, t.index, t) for t in self.tasks]
        heapq.heapify(self._heap)

    def set_enabled(self, name: str, enabled: bool) -> None:
        """Pause or resume a task (its slots keep passing while paused; e.g. a driver going
        silent in a test). Paused slots are not ticks, overruns or skips."""
        self._by_name[name].enabled = bool(enabled)

    # --- running ----------------------------------------------------------------------------------
    def now(self) -> float:
        return self.clock.now()

    def stop(self) -> None:
        """Make run_until return after the tick in progress (callable from a task or a signal
        handler)."""
        self._stop = True

    def next_deadline(self) -> float:
        """Seconds of the earliest pending deadline (inf with no tasks)."""
        return self._heap[0][0] / _NS if self._heap else math.inf

    def run_for(self, dt_s: float) -> None:
        """run_until(now + dt_s)."""
        self.run_until(self.clock.now() + dt_s)

    def run_until(self, t_end_s: float) -> None:
        """Run every tick with a deadline <= t_end_s, then wait (sim: jump) to t_end_s.

        Returns early after stop(). t_end_s = inf runs until stop().
        """
        if self._running:
            raise RuntimeError("Scheduler.run_until is not reentrant")
        end_ns = None if math.isinf(t_end_s) else to_ns(t_end_s)
        if end_ns is None and not self.tasks:
            raise ValueError("run_until(inf) with no tasks would never return")
        self._stop = False
        self._running = True
        heap = self._heap
        # the hot loop: everything it touches per tick is a local name
        limit = math.inf if end_ns is None else end_ns
        now_ns = self.clock.now_ns
        wait_ns = getattr(self.clock, "wait_ns", None)
        if wait_ns is None:  # a clock without the combined call
            sleep_until_ns = self.clock.sleep_until_ns

            def wait_ns(t_ns: int) -> int:
                sleep_until_ns(t_ns)
                return now_ns()
        heappop, heappush = heapq.heappop, heapq.heappush
        perf = time.perf_counter_ns
        cpu = time.thread_time_ns if self.cpu_time else None
        catch = self.catch_exceptions
        try:
            while heap and not self._stop:
                deadline, index, task = heap[0]
                if deadline > limit:
                    break
                start = wait_ns(deadline)
                heappop(heap)
                if not task.enabled:
                    self._pass_paused(task, start)
                    continue
                late = start - deadline
                task._late[task._late_n % task._late_cap] = late
                task._late_n += 1
                if late > task.late_ns_max:
                    task.late_ns_max = late
                if cpu is not None:
                    u0 = cpu()
                c0 = perf()
                if catch:
                    try:
                        task.fn(start / _NS)
                    except Exception:
                        task.errors += 1
                        log.exception("task %s raised", task.name)
                else:
                    try:
                        task.fn(start / _NS)
                    except BaseException:  # keep the task on its grid, then let it propagate
                        task.k += 1
                        task.deadline_ns = task.phase_ns + task.k * task.period_ns
                        heappush(heap, (task.deadline_ns, index, task))
                        raise
                c1 = perf()
                if cpu is not None:
                    u = cpu() - u0
                    task.cpu_ns_total += u
                    if u > task.cpu_ns_max:
                        task.cpu_ns_max = u
                end = now_ns()
                ex = c1 - c0
                task.ticks += 1
                task.exec_ns_total += ex
                if ex > task.exec_ns_max:
                    task.exec_ns_max = ex
                period = task.period_ns
                if ex > period:
                    task.cpu_overruns += 1
                task.k += 1
                nxt = deadline + period  # == phase_ns + k * period_ns
                if end > nxt:  # overran its next deadline: count it, skip the missed slots
                    task.overruns += 1
                    missed = -(-(end - nxt) // period)  # slots with deadline < end
                    task.skipped += missed
                    task.k += missed
                    nxt = task.phase_ns + task.k * period
                    if task.on_overrun is not None:
                        task.on_overrun(1)
                task.deadline_ns = nxt
                heappush(heap, (nxt, index, task))
            if end_ns is not None and not self._stop:
                self.clock.sleep_until_ns(end_ns)
        finally:
            self._running = False

    def _pass_paused(self, task: Task, now: int) -> None:
        """A paused task's slot passes: keep it on the grid, never in the past; back on the heap."""
        task.k += 1
        nxt = task.phase_ns + task.k * task.period_ns
        if now > nxt:
            task.k += -(-(now - nxt) // task.period_ns)
            nxt = task.phase_ns + task.k * task.period_ns
        task.deadline_ns = nxt
        heapq.heappush(self._heap, (nxt, task.index, task))

    # --- statistics -------------------------------------------------------------------------------
    def stats(self) -> dict:
        """Plain dict: clock kind, elapsed time and per-task statistics (see Task.stats)."""
        return {
            "clock": "sim" if self.clock.simulated else "real",
            "now_s": self.clock.now(),
            "tasks": {t.name: t.stats() for t in self.tasks},
        }
