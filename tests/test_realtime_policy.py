"""The host's real-time policy: SCHED_FIFO, CPU affinity, locked memory, the CPU idle latency, frozen GC;
applied, reported, undone."""

from __future__ import annotations

import gc
import json
import os
from pathlib import Path

import pytest

from holocart.firmware.runtime.realtime import RealtimeOptions, parse_cpus, policy
from holocart.sim.cli.main import main

ROOT = Path(__file__).resolve().parent.parent
MECANUM = str(ROOT / "configs" / "mecanum4.yaml")
IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


def _vm_locked_kb() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmLck:"):
            return int(line.split()[1])
    raise AssertionError("no VmLck in /proc/self/status")


@pytest.mark.parametrize("text, cpus", [("1", (1,)), ("0,2", (0, 2)), ("2-4", (2, 3, 4)), ("3, 1,3", (3, 1))])
def test_cpu_lists_parse_like_taskset(text, cpus):
    assert parse_cpus(text) == cpus


@pytest.mark.parametrize("text", ["", "a", "3-1", "1,,2", "-1"])
def test_a_bad_cpu_list_names_what_is_wrong(text):
    with pytest.raises(ValueError, match="CPU"):
        parse_cpus(text)


def test_impossible_options_are_refused():
    with pytest.raises(ValueError, match="priority"):
        RealtimeOptions(priority=100)
    with pytest.raises(ValueError, match="CPU"):
        RealtimeOptions(cpus=(-1,))


def test_the_gc_is_frozen_for_the_run_and_thawed_after():
    before = gc.get_freeze_count()
    junk = [[i] for i in range(1000)]
    with policy(RealtimeOptions()) as got:
        assert got.gc_frozen and not got.gc_off and gc.isenabled()
        assert gc.get_freeze_count() >= before + len(junk)   # setup is out of the collector's reach
    assert gc.get_freeze_count() == 0
    with policy(RealtimeOptions(freeze_gc=False)) as got:
        assert not got.gc_frozen and gc.get_freeze_count() == 0


def test_a_run_that_keeps_everything_can_go_without_collections():
    with policy(RealtimeOptions(collect=False)) as got:
        assert got.gc_off and not gc.isenabled()
        assert "no collections during the run" in got.describe()
    assert gc.isenabled()


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this OS")
def test_the_process_is_pinned_for_the_run_and_released_after():
    allowed = os.sched_getaffinity(0)
    cpu = max(allowed)
    with policy(RealtimeOptions(cpus=(cpu,))) as got:
        assert os.sched_getaffinity(0) == {cpu} and got.cpus == (cpu,) and not got.warnings
    assert os.sched_getaffinity(0) == allowed
    with policy(RealtimeOptions(cpus=(4096,))) as got:   # not on this machine: said, not fatal
        assert got.cpus == () and os.sched_getaffinity(0) == allowed
        assert len(got.warnings) == 1 and "CPU 4096 not available" in got.warnings[0]


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="no SCHED_FIFO on this OS")
def test_sched_fifo_when_permitted_and_a_warning_when_not(monkeypatch):
    if IS_ROOT:
        with policy(RealtimeOptions(priority=1)) as got:
            assert os.sched_getscheduler(0) == os.SCHED_FIFO and os.sched_getparam(0).sched_priority == 1
            assert (got.scheduler, got.priority, got.warnings) == ("SCHED_FIFO", 1, [])
        assert os.sched_getscheduler(0) == os.SCHED_OTHER

    def refuse(*a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with policy(RealtimeOptions(priority=50)) as got:
        assert got.scheduler == "SCHED_OTHER" and got.priority == 0
        assert len(got.warnings) == 1 and "SCHED_FIFO 50 not permitted" in got.warnings[0]
    assert "normal scheduler" in got.describe()


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs Linux /proc")
def _open_on(path: Path) -> int:
    """How many of this process's file descriptors are open on `path`."""
    fds = Path("/proc/self/fd")
    return sum(1 for fd in fds.iterdir() if os.path.realpath(fd) == str(path.resolve()))


def test_the_cpu_idle_latency_is_requested_for_the_run_and_released_after(monkeypatch, tmp_path):
    import struct

    from holocart.firmware.runtime import realtime

    device = tmp_path / "cpu_dma_latency"      # stands in for /dev/cpu_dma_latency (root's)
    device.write_bytes(b"")
    monkeypatch.setattr(realtime, "CPU_LATENCY_DEVICE", device)
    with policy(RealtimeOptions(cpu_latency_us=0)) as got:
        assert got.cpu_latency_us == 0 and not got.warnings
        assert device.read_bytes() == struct.pack("i", 0)            # the request: 0 us, 32-bit
        assert _open_on(device) == 1                                  # held while the run lasts
        assert "CPU idle latency <= 0 us (idle polls)" in got.describe()
        assert got.as_dict()["cpu_latency_us"] == 0
    assert _open_on(device) == 0                                      # closed: the request is gone
    with policy(RealtimeOptions()) as got:                            # not asked: not touched
        assert got.cpu_latency_us is None and _open_on(device) == 0


def test_an_idle_latency_that_cannot_be_held_is_one_warning_and_the_run_goes_on(monkeypatch, tmp_path):
    from holocart.firmware.runtime import realtime

    monkeypatch.setattr(realtime, "CPU_LATENCY_DEVICE", tmp_path / "missing")
    with policy(RealtimeOptions(cpu_latency_us=20)) as got:
        assert got.cpu_latency_us is None and len(got.warnings) == 1
        assert "could not hold the CPU idle latency at 20 us" in got.warnings[0] and "missing" in got.warnings[0]
    with pytest.raises(ValueError, match="CPU idle latency"):
        RealtimeOptions(cpu_latency_us=-1)


@pytest.mark.parametrize("value, message", [("abc", "expected 'off' or microseconds"), ("-3", "0..2000000000")])
def test_a_bad_idle_latency_is_one_line_and_exit_2(value, message, capsys):
    with pytest.raises(SystemExit) as exit_:      # (argparse's refusal, before anything runs)
        main(["run", MECANUM, "--realtime", "--cpu-latency-us", value])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--cpu-latency-us" in err[0] and message in err[0]


def test_memory_is_locked_when_permitted_and_unlocked_after():
    with policy(RealtimeOptions(lock_memory=True)) as got:
        if got.memory_locked:
            assert _vm_locked_kb() > 0
        else:                                           # e.g. a RLIMIT_MEMLOCK too small
            assert not IS_ROOT and "could not lock memory" in got.warnings[0]
    assert _vm_locked_kb() == 0


def test_a_realtime_bench_run_reports_its_policy_and_runs_without_collections(monkeypatch):
    from holocart.firmware.config import load_robot
    from holocart.sim.bench.bench import Bench
    from holocart.sim.bench.scenario import Scenario

    cfg = load_robot(MECANUM)
    sc = Scenario.model_validate({"name": "rt", "phases": [{"name": "idle", "for_s": 0.35}]})
    from holocart.firmware.runtime.scheduler import Scheduler

    seen, during = [], {}
    run_until = Scheduler.run_until

    def watched(self, t):   # the collections that happen while the run's loop runs
        n = len(seen)
        during["enabled"] = gc.isenabled()
        run_until(self, t)
        during["collections"] = seen[n:]

    monkeypatch.setattr(Scheduler, "run_until", watched)
    gc.callbacks.append(cb := lambda phase, info: seen.append(phase))
    try:
        r = Bench(cfg, sc, realtime=True).run()
    finally:
        gc.callbacks.remove(cb)
    assert r.realtime_policy["gc_frozen"] and r.realtime_policy["gc_off"] and r.realtime_policy["priority"] == 0
    assert during == {"enabled": False, "collections": []}
    assert gc.get_freeze_count() == 0 and gc.isenabled()               # all undone after the run


@pytest.mark.parametrize("argv, message", [
    (["--rt-priority", "120"], "--rt-priority: must be 0 (off) or 1..99, got 120"),
    (["--cpu", "3-1"], "--cpu: expected CPU numbers"),
    (["--spin-us", "-5"], "--spin-us: must be >= 0"),
])
@pytest.mark.parametrize("command", ["controller", "drivers"])
def test_bad_real_time_options_are_one_line_before_any_bus_opens(command, argv, message, capsys):
    assert main([command, MECANUM, "--bus", "socketcan:no-such-can9", *argv, "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err and "no-such-can9" not in err


def test_run_and_perf_refuse_bad_real_time_options(capsys):
    assert main(["run", MECANUM, "--realtime", "--rt-priority", "-1"]) == 2
    assert main(["perf", "--cpu", "x", "--rt-seconds", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "--rt-priority" in err[0] and "--cpu" in err[1]


def test_a_node_reports_the_policy_it_got_in_its_stats(capsys):
    cpu = max(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    argv = ["controller", MECANUM, "--bus", "virtual:rt-stats", "--duration", "0.2", "--stats"]
    if cpu is not None:
        argv += ["--cpu", str(cpu)]
    assert main(argv) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["realtime"]["gc_frozen"] is True
    assert s["realtime"]["cpus"] == ([cpu] if cpu is not None else [])
    c = s["scheduler"]["tasks"]["controller"]
    # every 1 ms slot of the 0.2 s, from t = 0 (slots 0..200), run or skipped: the setup before the
    # loop started is not run time (was: its slots were neither run nor skipped)
    assert c["ticks"] > 0 and c["ticks"] + c["skipped"] >= 201


def test_a_polling_clock_never_sleeps_and_still_keeps_the_grid(monkeypatch):
    import math
    import time as _time

    from holocart.firmware.runtime.clock import RealClock

    slept = []
    monkeypatch.setattr(_time, "sleep", lambda s: slept.append(s))
    clock = RealClock(spin_s=math.inf)
    for k in range(1, 21):
        clock.sleep_until_ns(k * 500_000)
        assert clock.now_ns() >= k * 500_000
    assert slept == []
    RealClock(spin_s=100e-6).sleep_until_ns(5_000_000)      # a finite spin does sleep first
    assert slept and 0 < slept[0] <= 5e-3


def test_sched_fifo_with_polling_warns_about_rt_throttling(monkeypatch):
    import holocart.firmware.runtime.realtime as rt

    calls = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda *a: calls.append(a), raising=False)
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: 0, raising=False)
    monkeypatch.setattr(os, "sched_getparam", lambda pid: os.sched_param(0), raising=False)
    monkeypatch.setattr(rt, "_rt_throttle", lambda: (950000, 1000000))
    with policy(RealtimeOptions(priority=50, poll=True)) as got:
        assert got.scheduler == "SCHED_FIFO" and got.polling
        assert len(got.warnings) == 1 and "sched_rt_runtime_us" in got.warnings[0]
    assert len(calls) == 2                                   # set, then restored
    with policy(RealtimeOptions(priority=50)) as got:         # sleeping between deadlines: fine
        assert got.warnings == []
    monkeypatch.setattr(rt, "_rt_throttle", lambda: None)     # throttling switched off
    with policy(RealtimeOptions(priority=50, poll=True)) as got:
        assert got.warnings == []


def test_poll_is_on_the_command_line_and_spin_us_overrides_it():
    import argparse
    import math

    from holocart.sim.cli import rt_args

    p = argparse.ArgumentParser()
    rt_args.add_arguments(p, poll_default=True)
    a = p.parse_args([])
    assert rt_args.spin_s(a) == math.inf and rt_args.options(a).poll
    a = p.parse_args(["--spin-us", "150"])
    assert rt_args.spin_s(a) == pytest.approx(150e-6) and not rt_args.options(a).poll
    a = p.parse_args(["--no-poll"])
    assert rt_args.spin_s(a) is None and not rt_args.options(a).poll


@pytest.mark.parametrize("command, robot", [("run", True), ("perf", True), ("controller", False), ("drivers", False)])
def test_the_whole_robot_in_one_process_defaults_to_the_measured_best_policy(command, robot):
    import math

    from holocart.sim.cli import rt_args
    from holocart.sim.cli.main import build_parser

    argv = [command] if command == "perf" else [command, MECANUM]
    a = build_parser().parse_args(argv)
    opts, spin = rt_args.options(a), rt_args.spin_s(a)
    last = max(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") and len(os.sched_getaffinity(0)) > 1 else None
    if robot:   # run --realtime and perf: SCHED_FIFO 50, the last CPU, memory locked, idle polls, a 100 us spin
        assert (opts.priority, opts.lock_memory, opts.poll, opts.cpu_latency_us) == (50, True, False, 0)
        assert opts.cpus == ((last,) if last is not None else ())
        assert spin == pytest.approx(100e-6)
    else:       # a node process keeps the normal scheduler, the machine's idle states and the default spin
        assert (opts.priority, opts.lock_memory, opts.cpus, opts.cpu_latency_us) == (0, False, (), None)
        assert spin is None
    given = build_parser().parse_args([*argv, "--rt-priority", "0", "--cpu", "0", "--no-lock-memory", "--poll",
                                       "--cpu-latency-us", "off"])
    opts = rt_args.options(given)
    assert (opts.priority, opts.cpus, opts.lock_memory, rt_args.spin_s(given)) == (0, (0,), False, math.inf)
    assert opts.cpu_latency_us is None
    assert rt_args.options(build_parser().parse_args([*argv, "--cpu-latency-us", "15"])).cpu_latency_us == 15


def test_real_time_runs_the_robot_on_the_lockstep_bus_unless_told_otherwise():
    from holocart.bus.lockstep import LockstepBus
    from holocart.firmware.config import load_robot
    from holocart.firmware.runtime.clock import SimClock
    from holocart.sim.bench.bench import Bench
    from holocart.sim.bench.scenario import Scenario

    cfg = load_robot(MECANUM)
    sc = Scenario.model_validate({"name": "rt", "phases": [{"name": "idle", "for_s": 0.05}]})
    b = Bench(cfg, sc, realtime=True, clock=SimClock())
    assert all(isinstance(bus, LockstepBus) for bus in b._buses)
    r = b.run()
    assert r.channel == b.channel and len(r.wire) > 0   # the wire modelled, on its clock (the config's
    assert b.channel.startswith(cfg.bus.channel)          # channel, or a free one like it)
    v = Bench(cfg, sc, realtime=True, clock=SimClock(), bus_spec="virtual:rt-given")
    assert not any(isinstance(bus, LockstepBus) for bus in v._buses)
    v.shutdown()
