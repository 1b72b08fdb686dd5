"""Live status lines for long work: a run's progress bar, and a real-time loop that falls behind.

Both write to a text stream the CLI hands them (stderr); neither prints anything by itself.

- `RunProgress`: one line, rewritten in place (carriage return), with the simulated time, the
  phase running and the real-time factor so far. Only for a terminal: `for_stream` returns None
  when the stream is not a tty, so piped output carries nothing extra.
- `LoopWatch`: a scheduler task that, at most once per `every_s` of the scheduler's clock, says
  in one line how many ticks overran and how many slots were skipped since it last looked, when
  any were: the loop could not keep its rate. Counts come from the scheduler's statistics, so it
  is tested through the clock it is given (a SimClock with tasks that advance it).
"""

from __future__ import annotations

import time
from typing import Callable, TextIO


class RunProgress:
    """`progress(now, total)` for Bench.run: a bar, simulated time, phase and real-time factor.

    Rewrites its line at most every `min_interval_s` of wall time (the first call and `close()`
    always write), so a lockstep run many times faster than real time does not flood the tty.
    """

    def __init__(self, stream: TextIO, phases: list[tuple[str, float, float]], *,
                 min_interval_s: float = 0.2, wall: Callable[[], float] = time.perf_counter,
                 width: int = 24):
        self.stream = stream
        self.phases = phases          # (name, start_s, end_s)
        self.min_interval_s = min_interval_s
        self.wall = wall
        self.width = width
        self._t0: float | None = None
        self._last_write = -float("inf")
        self._last: tuple[float, float] | None = None
        self._shown = 0
        self.writes = 0

    @classmethod
    def for_stream(cls, stream: TextIO, phases, **kw) -> "RunProgress | None":
        """A progress line on `stream` if it is a terminal, else None (nothing extra when piped)."""
        isatty = getattr(stream, "isatty", None)
        try:
            tty = bool(isatty()) if isatty else False
        except (OSError, ValueError):
            tty = False
        return cls(stream, phases, **kw) if tty else None

    def phase_at(self, now: float) -> str:
        for name, start, end in self.phases:
            if start - 1e-12 <= now < end - 1e-12:
                return name
        return self.phases[-1][0] if self.phases and now >= self.phases[-1][2] - 1e-12 else ""

    def line(self, now: float, total: float, wall_s: float) -> str:
        frac = min(1.0, now / total) if total > 0 else 1.0
        n = int(round(frac * self.width))
        rtf = f"{now / wall_s:.1f}× real time" if wall_s > 0 else "—× real time"
        return (f"[{'#' * n}{'.' * (self.width - n)}] {now:7.2f}/{total:.2f} s  "
                f"{self.phase_at(now):<14} {rtf}")

    def __call__(self, now: float, total: float) -> None:
        w = self.wall()
        if self._t0 is None:
            self._t0 = w
        self._last = (now, total)
        if w - self._last_write < self.min_interval_s and self.writes:
            return
        self._write(self.line(now, total, w - self._t0))
        self._last_write = w

    def _write(self, text: str) -> None:
        pad = max(0, self._shown - len(text))
        self.stream.write("\r" + text + " " * pad)
        self.stream.flush()
        self._shown = len(text)
        self.writes += 1

    def close(self, now: float | None = None, total: float | None = None) -> None:
        """Write the final state (the run's end) and end the line."""
        if now is None and self._last is not None:
            now, total = self._last
        if now is not None and total is not None:
            t0 = self._t0 if self._t0 is not None else self.wall()
            self._write(self.line(now, total, self.wall() - t0))
        if self.writes:
            self.stream.write("\n")
            self.stream.flush()


class LoopWatch:
    """A scheduler task: one line when the loop could not keep its rate, at most every `every_s`.

    Add it to the scheduler it watches (`sched.add("watch", every_s, watch)`); each call compares
    the tasks' overrun and skip counts with the previous call's and, if they grew, calls
    `warn(line)` once, naming the worst task and the totals so far.
    """

    def __init__(self, sched, warn: Callable[[str], None], every_s: float = 1.0, name: str = "loop"):
        self.sched = sched
        self.warn = warn
        self.every_s = every_s
        self.name = name
        self._seen: dict[str, tuple[int, int]] = {}
        self._last_t: float | None = None
        self._last_warn = -float("inf")
        self.warnings = 0

    def __call__(self, now: float) -> None:
        grew = []
        total_o = total_s = 0
        for t in self.sched.tasks:
            if t.fn is self:
                continue
            o0, s0 = self._seen.get(t.name, (0, 0))
            if t.overruns > o0 or t.skipped > s0:
                grew.append((t.skipped - s0, t.overruns - o0, t))
            self._seen[t.name] = (t.overruns, t.skipped)
            total_o += t.overruns
            total_s += t.skipped
        since = self._last_t
        self._last_t = now
        if not grew or now - self._last_warn < self.every_s - 1e-9:
            return
        self._last_warn = now
        skipped, overruns, worst = max(grew, key=lambda g: (g[0], g[1]))
        span = f"in the last {now - since:.1f} s" if since is not None else f"in the first {now:.1f} s"
        self.warnings += 1
        self.warn(f"{self.name} cannot keep its rate: {worst.name} at {1.0 / worst.period_s:g} Hz overran "
                  f"{overruns} ticks and skipped {skipped} slots {span} (t={now:.1f} s; "
                  f"{total_o} overruns, {total_s} skipped ticks in all so far)")
