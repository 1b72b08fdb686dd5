"""Live status of long work: `holocart run` progress on a terminal only; node loops that cannot keep
their rate say so while they run, at most once a second (checked through a clock the test drives)."""

from __future__ import annotations

import io
import os
import pty
import subprocess
import sys
from pathlib import Path

import pytest

from holocart.firmware.runtime.clock import SimClock
from holocart.firmware.runtime.scheduler import Scheduler
from holocart.sim.cli.main import main
from holocart.sim.bench.progress import LoopWatch, RunProgress

ROOT = Path(__file__).resolve().parent.parent
MECANUM = str(ROOT / "configs" / "mecanum4.yaml")
PHASES = [("forward", 0.0, 1.0), ("strafe", 1.0, 2.5)]


class Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_shows_simulated_time_phase_and_real_time_factor():
    wall = iter([0.0, 0.05, 0.5, 0.6, 0.7])
    out = Tty()
    p = RunProgress(out, PHASES, min_interval_s=0.2, wall=lambda: next(wall))
    p(0.0, 2.5)          # wall 0.0: the first call always writes
    p(0.1, 2.5)          # wall 0.05: too soon, nothing
    p(1.5, 2.5)          # wall 0.5: 1.5 simulated s in 0.5 wall s
    p.close(2.5, 2.5)    # wall 0.6: the end, always written
    lines = out.getvalue().split("\r")[1:]
    assert len(lines) == 3 and p.writes == 3
    assert "0.00/2.50 s" in lines[0] and "forward" in lines[0]
    assert "1.50/2.50 s" in lines[1] and "strafe" in lines[1] and "3.0× real time" in lines[1]
    assert lines[2].startswith("[########################]") and "2.50/2.50 s" in lines[2]
    assert out.getvalue().endswith("\n")


def test_no_progress_when_the_stream_is_not_a_terminal():
    assert RunProgress.for_stream(io.StringIO(), PHASES) is None
    assert isinstance(RunProgress.for_stream(Tty(), PHASES), RunProgress)


SHORT = "name: p\nphases:\n  - {name: forward, for_s: 0.3, twist: [0.2, 0, 0]}\n  - {name: left, for_s: 0.3, twist: [0, 0.2, 0]}\n"


def _run_on_a_pty(argv) -> tuple[int, str]:
    """Run holocart with stderr on a pseudo-terminal; returns (exit code, what the terminal got)."""
    master, slave = pty.openpty()
    p = subprocess.Popen([sys.executable, "-m", "holocart.sim.cli.main", *argv], cwd=ROOT, stdin=subprocess.DEVNULL,
                         stdout=subprocess.DEVNULL, stderr=slave)
    os.close(slave)
    got = b""
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:     # the child closed its end
            break
        if not chunk:
            break
        got += chunk
    os.close(master)
    return p.wait(timeout=120), got.decode(errors="replace")


@pytest.mark.parametrize("mode", [[], ["--realtime"]], ids=["lockstep", "realtime"])
def test_run_shows_progress_on_a_terminal_and_nothing_extra_when_piped(tmp_path, mode):
    scen = tmp_path / "p.yaml"
    scen.write_text(SHORT)
    argv = ["run", MECANUM, "--scenario", str(scen), "--no-plot", *mode]
    code, tty = _run_on_a_pty(argv + ["--out", str(tmp_path / "a")])
    assert code == 0
    assert "\r[" in tty and "0.60/0.60 s" in tty and "left" in tty and "× real time" in tty
    piped = subprocess.run([sys.executable, "-m", "holocart.sim.cli.main", *argv, "--out", str(tmp_path / "b")], cwd=ROOT,
                           capture_output=True, text=True, timeout=120)
    assert piped.returncode == 0
    # (a real-time run on a busy machine may log a FAULT there: that is the firmware's, not progress)
    assert "\r" not in piped.stderr + piped.stdout and "× real time" not in piped.stderr


# --- a loop that cannot keep its rate ------------------------------------------------------------

def _slow_loop(slow_from: float, slow_to: float, watch_period: float = 1.0, until: float = 4.0):
    """A 1 kHz task whose ticks in (slow_from, slow_to) take 1.5 ms of the clock."""
    clock = SimClock()
    s = Scheduler(clock)

    def loop(now):
        if slow_from < now < slow_to:
            clock.advance(0.0015)
    s.add("loop", 0.001, loop)
    said = []
    watch = LoopWatch(s, lambda line: said.append((clock.now(), line)), every_s=1.0, name="the test loop")
    s.add("watch", watch_period, watch)
    s.run_until(until)
    return s, said


def test_a_loop_that_falls_behind_is_reported_once_with_the_counts():
    s, said = _slow_loop(1.0, 2.0)
    # ticks at 1.001, 1.003, ..., 1.999 each take 1.5 ms: each overruns and skips the next slot
    t = s.task("loop")
    assert (t.overruns, t.skipped) == (500, 500)
    assert len(said) == 1
    when, line = said[0]
    assert when == pytest.approx(2.0005)      # by the watch's slot at 2 s, not at the end
    assert line == ("the test loop cannot keep its rate: loop at 1000 Hz overran 500 ticks and skipped "
                    "500 slots in the last 1.0 s (t=2.0 s; 500 overruns, 500 skipped ticks in all so far)")


def test_a_loop_that_stays_behind_is_reported_at_most_once_a_second():
    s, said = _slow_loop(0.5, 3.6, watch_period=0.25, until=5.0)
    times = [t for t, _ in said]
    assert len(said) >= 3
    assert all(b - a >= 1.0 - 1e-9 for a, b in zip(times, times[1:]))
    assert all(0.5 < t < 4.0 for t in times)   # while it is behind; silent once it keeps up


def test_a_loop_that_keeps_its_rate_says_nothing():
    s, said = _slow_loop(9.0, 9.0)
    assert said == [] and s.task("loop").ticks == 4001


class _Clock(SimClock):
    def restart(self):   # the node commands restart their clock before the loop; sim time is at 0
        pass


def test_the_controller_command_warns_live_when_its_loop_falls_behind(monkeypatch, capsys):
    import holocart.sim.cli.nodes as nodes
    from holocart.firmware.controller.node import MotionController

    clock = _Clock()
    monkeypatch.setattr(nodes, "_clock", lambda args: clock)
    tick = MotionController.tick

    def slow(self, now):   # this machine: every tick from t = 1 s takes 1.2 ms
        tick(self, now)
        if now >= 1.0:
            clock.advance(0.0012)
    monkeypatch.setattr(MotionController, "tick", slow)
    assert main(["controller", MECANUM, "--bus", "virtual:watch", "--duration", "3.5"]) == 0
    warnings = [l for l in capsys.readouterr().err.splitlines() if "cannot keep its rate" in l]
    assert len(warnings) == 3                         # at t = 1 s (just), 2 s and 3 s
    assert all(l.startswith("holocart controller: warning: the controller loop cannot keep its rate: "
                            "controller at 1000 Hz overran ") for l in warnings)
    assert "(t=2.0 s;" in warnings[1]
