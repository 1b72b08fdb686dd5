"""The progress line of a sweep on a terminal: runs done of all, failed, errors, rate, ETA.

Like the run's progress bar (sim/bench/progress.py): one line rewritten in place, only when the
stream is a terminal (`for_stream` returns None otherwise, so piped output carries nothing extra),
at most every `min_interval_s` of wall time; the wall clock is given (tests drive it).
"""

from __future__ import annotations

import time
from typing import Callable, TextIO


def _clock_text(s: float) -> str:
    s = max(0, int(round(s)))
    h, rest = divmod(s, 3600)
    m, sec = divmod(rest, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


class SweepProgress:
    """`update(record)` per finished run; `close()` writes the last state and ends the line."""

    def __init__(self, stream: TextIO, total: int, already: int = 0, *, min_interval_s: float = 0.5,
                 wall: Callable[[], float] = time.monotonic, width: int = 24):
        self.stream = stream
        self.total = total
        self.done = already          # runs recorded before this sweep started (--resume)
        self.already = already
        self.failed = 0
        self.errors = 0
        self.min_interval_s = min_interval_s
        self.wall = wall
        self.width = width
        self._t0 = wall()
        self._last_write = -float("inf")
        self._shown = 0
        self.writes = 0

    @classmethod
    def for_stream(cls, stream: TextIO, total: int, already: int = 0, **kw) -> "SweepProgress | None":
        isatty = getattr(stream, "isatty", None)
        try:
            tty = bool(isatty()) if isatty else False
        except (OSError, ValueError):
            tty = False
        return cls(stream, total, already, **kw) if tty else None

    def line(self, now: float) -> str:
        frac = self.done / self.total if self.total else 1.0
        n = int(round(frac * self.width))
        elapsed = now - self._t0
        ran = self.done - self.already
        if ran > 0 and elapsed > 0:
            rate = ran / elapsed
            eta = f"ETA {_clock_text((self.total - self.done) / rate)}" if self.done < self.total else "done"
            speed = f"{rate:.2f} runs/s" if rate < 10 else f"{rate:.0f} runs/s"
        else:
            eta, speed = "ETA —", "— runs/s"
        return (f"[{'#' * n}{'.' * (self.width - n)}] {self.done}/{self.total} runs  {self.failed} failed  "
                f"{self.errors} errors  {speed}  {eta}  ({_clock_text(elapsed)} so far)")

    def update(self, rec: dict) -> None:
        self.done += 1
        if rec.get("status") == "fail":
            self.failed += 1
        elif rec.get("status") in ("error", "lost"):
            self.errors += 1
        w = self.wall()
        if w - self._last_write < self.min_interval_s and self.writes and self.done < self.total:
            return
        self._write(self.line(w))
        self._last_write = w

    def _write(self, text: str) -> None:
        self._shown_done = self.done
        pad = max(0, self._shown - len(text))
        self.stream.write("\r" + text + " " * pad)
        self.stream.flush()
        self._shown = len(text)
        self.writes += 1

    def close(self) -> None:
        """Write the last state (unless the line shows it already) and end the line."""
        if getattr(self, "_shown_done", None) != self.done:
            self._write(self.line(self.wall()))
        self.stream.write("\n")
        self.stream.flush()
