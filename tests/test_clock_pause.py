"""RealClock(max_gap_s): a host stall pauses the clock instead of letting an emulated world run its
physics through the stall. Tested through a monotonic clock the test moves by hand."""

from __future__ import annotations

import pytest

import holocart.firmware.runtime.clock as clock_mod
from holocart.firmware.runtime.clock import RealClock
from holocart.firmware.runtime.scheduler import Scheduler


class FakeMonotonic:
    def __init__(self):
        self.ns = 10_000_000_000
        self.slept: list[float] = []

    def __call__(self) -> int:
        return self.ns

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.ns += int(round(s * 1e9))


@pytest.fixture
def mono(monkeypatch):
    m = FakeMonotonic()
    monkeypatch.setattr(clock_mod.time, "monotonic_ns", m)
    monkeypatch.setattr(clock_mod.time, "sleep", m.sleep)
    return m


def test_a_stall_longer_than_the_gap_is_dropped_and_counted(mono):
    c = RealClock(spin_s=0.0, max_gap_s=0.005)
    assert c.now() == 0.0
    mono.ns += 3_000_000                        # 3 ms: an ordinary wait, passes in full
    assert c.now_ns() == 3_000_000 and c.pauses == 0
    mono.ns += 300_000_000                      # a 300 ms stall: the clock moves 5 ms only
    assert c.now_ns() == 8_000_000
    assert c.pauses == 1 and c.paused_s == pytest.approx(0.295)
    mono.ns += 1_000_000                        # and runs on from there
    assert c.now_ns() == 9_000_000


def test_without_a_gap_the_clock_follows_the_wall_strictly(mono):
    c = RealClock(spin_s=0.0)
    mono.ns += 300_000_000
    assert c.now_ns() == 300_000_000 and c.pauses == 0 and c.max_gap_s is None


def test_sleeping_to_a_deadline_after_a_pause_waits_on_the_paused_time_base(mono):
    c = RealClock(spin_s=0.0, max_gap_s=0.005)
    mono.ns += 1_000_000_000
    assert c.now_ns() == 5_000_000
    c.sleep_until_ns(7_000_000)                 # 2 ms from the (paused) now
    assert sum(mono.slept) == pytest.approx(0.002) and c.now_ns() == 7_000_000


def test_a_scheduler_on_a_pausing_clock_sees_a_bounded_gap_after_a_stall(mono):
    c = RealClock(spin_s=0.0, max_gap_s=0.005)
    seen: list[float] = []
    sched = Scheduler(c)

    def task(now):
        seen.append(now)
        if len(seen) == 3:
            mono.ns += 250_000_000              # the host stalls 250 ms inside this tick
    sched.add("t", 0.001, task)
    sched.run_until(0.012)
    gaps = [b - a for a, b in zip(seen, seen[1:])]
    assert max(gaps) <= 0.005 + 1e-9            # the world never sees more than the gap
    assert c.pauses == 1 and c.paused_s == pytest.approx(0.245, abs=1e-3)
    ticks = sched.tasks[0]
    assert ticks.ticks + ticks.skipped == 13    # every slot of the paused time base accounted for


@pytest.mark.parametrize("bad", [0.0, -1.0, float("inf"), float("nan")])
def test_a_bad_gap_is_refused(bad):
    with pytest.raises(ValueError, match="max_gap_s"):
        RealClock(max_gap_s=bad)


def _stats(capsys, *extra):
    import json
    from pathlib import Path

    from holocart.sim.cli.main import main

    cfg = str(Path(__file__).resolve().parents[1] / "configs" / "mecanum4.yaml")
    assert main(["drivers", cfg, "--bus", "virtual:pause-test", "--duration", "0.05", "--stats", *extra]) == 0
    out = capsys.readouterr().out
    return json.loads(out[out.index("{"):])["clock"]


def test_holocart_drivers_pauses_over_stalls_of_five_driver_periods_by_default(capsys):
    assert _stats(capsys)["max_gap_s"] == pytest.approx(0.005)        # 5 periods at 1 kHz
    assert _stats(capsys, "--max-gap-ms", "0")["max_gap_s"] is None    # strictly the wall clock
    assert _stats(capsys, "--max-gap-ms", "20")["max_gap_s"] == pytest.approx(0.02)


def test_a_bad_max_gap_option_is_one_line(capsys):
    from pathlib import Path

    from holocart.sim.cli.main import main

    cfg = str(Path(__file__).resolve().parents[1] / "configs" / "mecanum4.yaml")
    assert main(["drivers", cfg, "--bus", "virtual:x", "--max-gap-ms", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["holocart: --max-gap-ms: must be >= 0 (0 = off) and finite, got -1"]
