"""The real-time options every wall-clock command shares (run --realtime, controller, drivers, perf)."""

from __future__ import annotations

import argparse
import math
import os

from holocart.firmware.errors import UsageError
from holocart.firmware.runtime.realtime import MAX_CPU_LATENCY_US, RealtimeOptions, parse_cpus

#: The whole robot in one process (`run --realtime`, `perf`): the host policy measured best for it
#: on a shared 2-CPU VM (README, Performance): SCHED_FIFO 50 where granted, the last CPU, memory
#: locked, the CPUs' idle latency held at 0 (the idle loop polls: a sleeping vCPU no longer goes
#: back to the hypervisor, and wakes on time with warm caches), sleeping until 100 us before each
#: deadline. It stays at the machine's own floor whatever else runs, within a third of a core
#: (polling met every deadline on a quiet VM with a whole core, and missed a third of them beside
#: another job; the idle-latency request took p99 from 100-500 us to 3-45 us and the robot's
#: share of a core from 39-48 % to 25-35 %).
ROBOT_PRIORITY = 50
ROBOT_SPIN_US = 100.0
ROBOT_CPU_LATENCY_US = 0


def _latency(text: str) -> int | None:
    """--cpu-latency-us: 'off' or a whole number of microseconds >= 0."""
    if text.strip().lower() == "off":
        return None
    try:
        us = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'off' or microseconds >= 0, got {text!r}") from None
    if not 0 <= us <= MAX_CPU_LATENCY_US:
        raise argparse.ArgumentTypeError(f"expected 'off' or 0..{MAX_CPU_LATENCY_US} microseconds, got {us}")
    return us


def add_arguments(p, *, priority_default: int = 0, lock_default: bool = False, poll_default: bool = False,
                  cpu_help: str = "", stall_option: bool = True, spin_default_us: float | None = None,
                  last_cpu_default: bool = False, cpu_latency_default_us: int | None = None) -> None:
    """The real-time host options; the defaults given are the command's policy (spin_default_us
    None: the clock's DEFAULT_SPIN_S; last_cpu_default: pin to the last CPU this process may use
    unless --cpu says otherwise; cpu_latency_default_us None: no idle-latency request)."""
    p.set_defaults(rt_spin_default_us=spin_default_us, rt_last_cpu=last_cpu_default)
    g = p.add_argument_group("real-time host options (Linux)")
    spin = "the measured setting" if spin_default_us is None else f"{spin_default_us:g}"
    g.add_argument("--spin-us", type=float, help=f"busy-wait this long before each deadline "
                                                  f"(default: {spin}, 0 = plain sleep)")
    g.add_argument("--poll", action=argparse.BooleanOptionalAction, default=poll_default,
                   help="never sleep: busy-wait to every deadline (a whole core; best on a virtual "
                        "machine, whose sleeping vCPU wakes late; --spin-us overrides it; "
                        f"default {'on' if poll_default else 'off'})")
    g.add_argument("--rt-priority", type=int, default=priority_default, metavar="N",
                   help=f"run under SCHED_FIFO at priority N, 1..99 (needs root or `ulimit -r`; "
                        f"0 = normal scheduler; default {priority_default})")
    g.add_argument("--cpu", metavar="LIST", help="pin the process to these CPUs, e.g. 1 or 2-3" + cpu_help)
    g.add_argument("--lock-memory", action=argparse.BooleanOptionalAction, default=lock_default,
                   help="mlockall: never page the process out")
    latency = "off" if cpu_latency_default_us is None else f"{cpu_latency_default_us}"
    g.add_argument("--cpu-latency-us", type=_latency, default=cpu_latency_default_us, metavar="N|off",
                   help="hold the CPUs' idle latency at most N us for the run (/dev/cpu_dma_latency, as "
                        "cyclictest does; 0: idle CPUs poll instead of halting, so a sleeping loop wakes "
                        f"on time; the whole machine's, root only; default {latency})")
    if not stall_option:
        return
    g.add_argument("--max-gap-ms", type=float, metavar="MS",
                   help="pause the clock over host stalls: two wake-ups never more than MS apart, the "
                        "excess is dropped and counted (0 = follow the wall clock strictly; default: "
                        "5 driver periods for `holocart drivers`, the emulated world; 0 elsewhere)")


MAX_SECONDS = 1e6   # ~11.6 days: longer runs omit --duration and stop with Ctrl-C


def check_seconds(value: float | None, flag: str, *, zero: bool = False, most: float = MAX_SECONDS) -> None:
    """A length of time from the command line: finite, > 0 (or >= 0 with `zero`), at most `most`;
    else a one-line ConfigError naming the option."""
    if value is None:
        return
    low_ok = value >= 0 if zero else value > 0
    if not (low_ok and value <= most):
        raise UsageError(f"{flag}: must be {'>=' if zero else '>'} 0 and at most {most:g} s, got {value:g}")


def options(args, *, collect: bool = True) -> RealtimeOptions:
    """RealtimeOptions from the parsed arguments; a bad value is a one-line ConfigError."""
    if not 0 <= args.rt_priority <= 99:
        raise UsageError(f"--rt-priority: must be 0 (off) or 1..99, got {args.rt_priority}")
    try:
        cpus = parse_cpus(args.cpu) if args.cpu else ()
    except ValueError as e:
        raise UsageError(f"--cpu: {e}") from None
    if not cpus and getattr(args, "rt_last_cpu", False) and hasattr(os, "sched_getaffinity"):
        allowed = sorted(os.sched_getaffinity(0))
        if len(allowed) > 1:     # (one CPU: nothing to choose)
            cpus = (allowed[-1],)
    return RealtimeOptions(priority=args.rt_priority, cpus=cpus, lock_memory=args.lock_memory,
                           collect=collect, poll=spin_s(args) == math.inf,
                           cpu_latency_us=getattr(args, "cpu_latency_us", None))


def max_gap_s(args, default: float | None) -> float | None:
    """--max-gap-ms in seconds (None: follow the wall clock), or `default` when not given."""
    ms = getattr(args, "max_gap_ms", None)
    if ms is None:
        return default
    if not (ms >= 0 and math.isfinite(ms) and ms <= MAX_SECONDS * 1e3):
        raise UsageError(f"--max-gap-ms: must be >= 0 (0 = off) and finite, got {ms:g}")
    return ms * 1e-3 if ms > 0 else None


def spin_s(args) -> float | None:
    """--spin-us in seconds, inf with --poll (None: the clock's default)."""
    if args.spin_us is None:
        default = getattr(args, "rt_spin_default_us", None)
        return math.inf if args.poll else None if default is None else default * 1e-6
    if not (args.spin_us >= 0 and math.isfinite(args.spin_us)):
        raise UsageError(f"--spin-us: must be >= 0, got {args.spin_us}")
    return args.spin_us * 1e-6
