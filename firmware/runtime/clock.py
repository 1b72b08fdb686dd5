"""The two clocks the firmware runs under: simulated (lockstep) and real (monotonic, real time).

The same scheduler and nodes run under either. Time is kept in integer nanoseconds so that
deadlines of tasks with different periods meet exactly (1 kHz and 500 Hz share every other
instant, with no floating-point drift after hours of simulated time); `now()` gives seconds as a
float for the nodes.

- `SimClock`: time moves only when told (`advance_to`, or `sleep_until`, which *is* an advance).
  Deterministic and as fast as the CPU allows. Its `now` can be handed to the lockstep bus as
  its clock, so frame timestamps and node time are one time base.
- `RealClock(spin_s=..., max_gap_s=...)`: `time.monotonic_ns()` from 0 at construction.
  `sleep_until(t)` sleeps with `time.sleep` until `spin_s` before the deadline and then
  busy-waits the rest. With `max_gap_s`, a host stall pauses the clock: two readings are never
  more than `max_gap_s` apart, the excess is dropped and counted (`pauses`, `paused_s`), so an
  emulated world (plant and drivers in one process) stops with the host instead of running its
  physics through the stall on the commands of before it.
  `spin_s=0` is a plain sleep. Measured with `python3 -m firmware.clock` (1 ms period, 5000 wakes
  per row, a 2-CPU VM shared with other jobs at load ~1.2-1.4; two runs, ranges):

      spin_s     p50 late    p90 late    p99 late     <=10 us    CPU of one core
      0 (sleep)    98 us     141-146 us  220-300 us     0 %         3.5 %
      100 us      0.8-10 us   45-48 us   120-190 us    50-72 %      4.2 %
      150 us      0.5-1.3 us  4-25 us    110-280 us    87-91 %      8 %
      200 us      0.7-1.0 us   2.0 us     35-400 us    97-98.5 %   12.5-13 %
      300 us      0.6-1.2 us   2.0 us      8-130 us    98-99 %     22.5-23 %

  Plain sleep wakes ~100 us late at the median here (a tenth of a 1 kHz period). 200 us is the
  default (`DEFAULT_SPIN_S`): the smallest spin that covers the sleep overshoot on ~98 % of the
  wakes, at an eighth of a core; 300 us buys one more percent for another tenth of a core. The
  p99.9 / max tails (1-60 ms) are preemptions by other processes on this shared machine and no
  spin setting removes them; the scheduler counts them as lateness and overruns. Measure again
  on the target machine; laptops on battery or busy CI runners may prefer `spin_s=0`.
"""

from __future__ import annotations

import math
import time
from typing import Protocol

__all__ = ["Clock", "SimClock", "RealClock", "DEFAULT_SPIN_S", "measure_lateness", "to_ns"]

#: Busy-wait this long before each deadline by default (see the table above).
DEFAULT_SPIN_S = 200e-6

_NS = 1_000_000_000
_NEVER_SLEEP_NS = 1 << 62    # a spin longer than any wait: RealClock(spin_s=math.inf) polls


def to_ns(t_s: float) -> int:
    """Seconds -> integer nanoseconds (rounded to nearest)."""
    return int(round(t_s * _NS))


class Clock(Protocol):
    """What the scheduler needs from a clock."""

    simulated: bool

    def now(self) -> float:
        """Seconds since the clock's epoch (0 at construction)."""

    def now_ns(self) -> int:
        """Integer nanoseconds since the clock's epoch."""

    def sleep_until_ns(self, t_ns: int) -> None:
        """Return at (simulated: jump to; real: not before) t_ns."""

    def sleep_until(self, t_s: float) -> None:
        """sleep_until_ns in seconds."""

    # optional: wait_ns(t_ns) -> int, sleep_until_ns(t_ns) then now_ns() in one call (the
    # scheduler uses it when the clock has it)


class SimClock:
    """Simulated time: moves only forward, only when told. Hand `clock.now` to the lockstep bus."""

    simulated = True

    __slots__ = ("_ns", "_s")

    def __init__(self, start_s: float = 0.0):
        if start_s < 0.0:
            raise ValueError(f"SimClock start must be >= 0 s, got {start_s}")
        self._ns = to_ns(start_s)
        self._s = self._ns / _NS

    def now(self) -> float:
        return self._s

    def now_ns(self) -> int:
        return self._ns

    def advance_to_ns(self, t_ns: int) -> None:
        """Jump to t_ns; a time in the past is a programming error (time never runs backwards)."""
        if t_ns < self._ns:
            raise ValueError(f"SimClock cannot go back from {self._ns} ns to {t_ns} ns")
        if t_ns != self._ns:
            self._ns = t_ns
            self._s = t_ns / _NS

    def advance_to(self, t_s: float) -> None:
        """Jump to t_s (seconds)."""
        self.advance_to_ns(to_ns(t_s))

    def advance(self, dt_s: float) -> None:
        """Let dt_s pass (e.g. a test task that models its own execution time)."""
        if dt_s < 0.0:
            raise ValueError(f"SimClock cannot advance by a negative {dt_s} s")
        self.advance_to_ns(self._ns + to_ns(dt_s))

    def sleep_until_ns(self, t_ns: int) -> None:
        """Waiting in simulated time is jumping; a deadline already past returns at once."""
        if t_ns > self._ns:
            self._ns = t_ns
            self._s = t_ns / _NS

    def sleep_until(self, t_s: float) -> None:
        self.sleep_until_ns(to_ns(t_s))

    def wait_ns(self, t_ns: int) -> int:
        """sleep_until_ns(t_ns), then now_ns(), in one call (the scheduler's per-tick wait)."""
        if t_ns > self._ns:
            self._ns = t_ns
            self._s = t_ns / _NS
        return self._ns

    def __repr__(self) -> str:
        return f"SimClock(now={self._s:.9f})"


class RealClock:
    """Monotonic wall time from 0 at construction; sleeps, then spins the last `spin_s`."""

    simulated = False

    __slots__ = ("spin_s", "_spin_ns", "_t0", "max_gap_s", "_gap_ns", "_last", "pauses", "_paused_ns")

    def __init__(self, spin_s: float = DEFAULT_SPIN_S, max_gap_s: float | None = None):
        """spin_s: busy-wait this long before each deadline; 0 only sleeps; `math.inf` never
        sleeps (poll: a whole core, but no wake-up latency, which on a virtual machine whose idle
        vCPU the hypervisor deschedules is what makes a loop late).

        max_gap_s: pause over host stalls (see the module docstring); None follows the wall
        clock strictly, as firmware under test must."""
        if not spin_s >= 0.0:
            raise ValueError(f"spin_s must be >= 0, got {spin_s}")
        if max_gap_s is not None and not (max_gap_s > 0.0 and math.isfinite(max_gap_s)):
            raise ValueError(f"max_gap_s must be a finite number > 0, got {max_gap_s}")
        self.spin_s = float(spin_s)
        self._spin_ns = _NEVER_SLEEP_NS if math.isinf(spin_s) else to_ns(spin_s)
        self.max_gap_s = max_gap_s
        self._gap_ns = 0 if max_gap_s is None else to_ns(max_gap_s)
        self._t0 = time.monotonic_ns()
        self._last = self._t0
        self.pauses = 0
        self._paused_ns = 0

    def _read(self) -> int:
        m = time.monotonic_ns()
        if self._gap_ns:
            d = m - self._last
            if d > self._gap_ns:   # the host stalled: the world waits for it
                self._t0 += d - self._gap_ns
                self._paused_ns += d - self._gap_ns
                self.pauses += 1
            self._last = m
        return m - self._t0

    def now_ns(self) -> int:
        return self._read()

    def now(self) -> float:
        return self._read() / _NS

    @property
    def paused_s(self) -> float:
        """Wall time dropped over host stalls (with max_gap_s)."""
        return self._paused_ns / _NS

    def restart(self) -> None:
        """Make now 0 again: a run's time starts when its tasks do, not when setup began."""
        self._t0 = self._last = time.monotonic_ns()

    def sleep_until_ns(self, t_ns: int) -> None:
        mono = time.monotonic_ns
        deadline = t_ns + self._t0
        remaining = deadline - mono()
        if remaining <= 0:
            return
        coarse = remaining - self._spin_ns
        if coarse > 0:
            time.sleep(coarse / _NS)
        if self._spin_ns:
            while mono() < deadline:
                pass
        else:  # plain sleep: time.sleep may (rarely) return early; finish the wait
            while True:
                remaining = deadline - mono()
                if remaining <= 0:
                    return
                time.sleep(remaining / _NS)

    def sleep_until(self, t_s: float) -> None:
        self.sleep_until_ns(to_ns(t_s))

    def wait_ns(self, t_ns: int) -> int:
        """sleep_until_ns(t_ns), then now_ns()."""
        self.sleep_until_ns(t_ns)
        return self._read()

    def __repr__(self) -> str:
        return f"RealClock(spin_s={self.spin_s:g}, max_gap_s={self.max_gap_s}, now={self.now():.6f})"


def measure_lateness(spin_s: float, period_s: float = 1e-3, samples: int = 2000) -> dict:
    """Wake on a fixed grid with RealClock(spin_s) and report lateness (us) and CPU share.

    Returns {'spin_s', 'p50_us', 'p90_us', 'p99_us', 'p999_us', 'max_us', 'within_10us_pct',
    'cpu_pct', 'skipped'}: cpu_pct is
    the process CPU time over the wall time of the run (100 = one core busy); a wake-up later than
    a whole period skips the missed slots (as the scheduler does), counted in 'skipped', so one
    long preemption is one late sample, not a run of them.
    """
    clock = RealClock(spin_s)
    late = []
    t_ns = clock.now_ns()
    period_ns = to_ns(period_s)
    cpu0 = time.process_time()
    wall0 = time.perf_counter()
    skipped = 0
    for _ in range(samples):
        t_ns += period_ns
        clock.sleep_until_ns(t_ns)
        now = clock.now_ns()
        late.append(now - t_ns)
        if now - t_ns >= period_ns:  # like the scheduler: skip missed slots, do not burst
            k = (now - t_ns) // period_ns
            skipped += k
            t_ns += k * period_ns
    cpu = time.process_time() - cpu0
    wall = time.perf_counter() - wall0
    late.sort()

    def q(p: float) -> float:
        return late[min(len(late) - 1, int(p * len(late)))] / 1000.0

    within = sum(1 for v in late if v <= 10_000)
    return {"spin_s": spin_s, "p50_us": q(0.5), "p90_us": q(0.9), "p99_us": q(0.99),
            "p999_us": q(0.999), "max_us": late[-1] / 1000.0,
            "within_10us_pct": 100.0 * within / len(late),
            "cpu_pct": 100.0 * cpu / wall if wall > 0 else 0.0, "skipped": skipped}


if __name__ == "__main__":  # python3 -m firmware.clock: measure this machine
    import os

    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; 1 ms period, 5000 wakes each")
    for s in (0.0, 50e-6, 100e-6, 150e-6, 200e-6, 300e-6):
        r = measure_lateness(s, samples=5000)
        print(f"spin_s={s * 1e6:4.0f} us  p50 {r['p50_us']:7.1f}  p90 {r['p90_us']:7.1f}  "
              f"p99 {r['p99_us']:8.1f}  p99.9 {r['p999_us']:8.1f}  max {r['max_us']:8.1f} us  "
              f"<=10us {r['within_10us_pct']:5.1f} %  cpu {r['cpu_pct']:5.1f} %  skipped {r['skipped']}")
