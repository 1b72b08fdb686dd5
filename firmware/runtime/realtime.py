"""Running a firmware loop on a Linux host the way an MCU runs it: not preempted, not paged, no GC pauses.

On a microcontroller nothing else runs, memory never pages out and there is no garbage
collector. On a Linux host each of those shows up as a missed deadline. `policy(...)` applies the
usual remedies for the length of a run and undoes them afterwards:

- SCHED_FIFO at a priority (cyclictest `-p`; ros2_control's controller manager asks for 50): no
  ordinary process preempts the loop. Needs root or an rtprio limit (`ulimit -r`).
- CPU affinity (cyclictest `-a`, ros2_control `cpu_affinity`): the loop stays on one core with
  warm caches instead of migrating.
- Locked memory (`mlockall`, cyclictest `-m`, ros2_control `lock_memory`): no page fault waits
  for the disk.
- A CPU idle-latency request (a PM QoS request on /dev/cpu_dma_latency, held open for the run:
  what cyclictest asks for by default and tuned's real-time profiles set): no CPU enters an idle
  state slower to leave than `cpu_latency_us`; at 0 the idle loop polls instead of halting. A loop
  that sleeps to its next deadline then wakes on time with warm caches; on a virtual machine a
  halted vCPU goes back to the hypervisor and comes back late and cold (measured in the README:
  the same robot's work took twice as long after a sleep). The request holds for the whole
  machine while it is open (idle CPUs spin), so only the whole-robot commands make it by default.
  The device is root's.
- Python's cyclic garbage collector kept off the deadline: `gc.freeze()` after setup moves every
  object made so far (configs, DBC, libraries) out of the collector's reach, so a collection only
  walks what the loop made since (a frozen object is still freed when its last reference goes).
  A run that keeps what it makes until its end anyway (the bench's log and telemetry) can switch
  the collector off for the run (`collect=False`): the loops make no cyclic garbage (measured: 0
  unreachable objects after 5 s of the demo), so there is nothing for it to find until then.

Polling (`RealClock(spin_s=math.inf)`, `--poll`) is the clock's business, not the policy's: the
loop never sleeps, so no wake-up is late, at the price of a whole core. On a virtual machine a
sleeping vCPU is descheduled by the hypervisor and wakes late, so polling is what keeps deadlines
there (README, Performance). Polling under SCHED_FIFO is a trap the policy warns about: the
kernel's real-time throttling (`sched_rt_runtime_us`, 95 % by default) stops a task that never
sleeps for the rest of every throttling period.

What cannot be applied (no permission, no such CPU on this machine's allowed set) is reported as
a one-line warning and the run goes on without it; an impossible value is a ValueError.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["RealtimeOptions", "Applied", "policy", "parse_cpus"]

_MCL_CURRENT, _MCL_FUTURE = 1, 2  # <sys/mman.h> on Linux
#: the PM QoS device of the CPUs' idle latency: write a 32-bit µs value, keep it open
CPU_LATENCY_DEVICE = Path("/dev/cpu_dma_latency")
#: the largest request the kernel takes (PM_QOS_DEFAULT_VALUE, 2000 s: no constraint)
MAX_CPU_LATENCY_US = 2_000_000_000


@dataclass(frozen=True)
class RealtimeOptions:
    """What to ask of the host for a real-time run (the defaults change nothing but the GC)."""

    priority: int = 0               # SCHED_FIFO priority 1..99; 0 keeps the normal scheduler
    cpus: tuple[int, ...] = ()      # run only on these CPUs; () leaves the affinity alone
    lock_memory: bool = False       # mlockall(MCL_CURRENT | MCL_FUTURE)
    freeze_gc: bool = True          # gc.freeze() after setup
    collect: bool = True            # False: no cyclic collection until the end of the run
    poll: bool = False              # the loop busy-waits instead of sleeping (for a warning only)
    cpu_latency_us: int | None = None   # hold the CPUs' idle latency at most this (0: idle polls)

    def __post_init__(self):
        if not 0 <= self.priority <= 99:
            raise ValueError(f"real-time priority must be 0 (off) or 1..99, got {self.priority}")
        if self.cpu_latency_us is not None and not 0 <= self.cpu_latency_us <= MAX_CPU_LATENCY_US:
            raise ValueError(f"CPU idle latency must be 0..{MAX_CPU_LATENCY_US} us, got {self.cpu_latency_us}")
        if any(c < 0 for c in self.cpus):
            raise ValueError(f"CPU numbers must be >= 0, got {list(self.cpus)}")


@dataclass
class Applied:
    """What a policy actually got: for the run's report, and warnings for what it did not."""

    scheduler: str = "SCHED_OTHER"
    priority: int = 0
    cpus: tuple[int, ...] = ()
    memory_locked: bool = False
    gc_frozen: bool = False
    gc_off: bool = False
    polling: bool = False
    cpu_latency_us: int | None = None   # the idle-latency request held, if any
    warnings: list[str] = field(default_factory=list)

    def describe(self) -> str:
        parts = [f"{self.scheduler} {self.priority}" if self.priority else "normal scheduler",
                 "polling" if self.polling else "sleep and spin",
                 f"CPU {','.join(map(str, self.cpus))}" if self.cpus else "any CPU"]
        parts.append("memory locked" if self.memory_locked else "memory not locked")
        if self.cpu_latency_us is not None:
            parts.append(f"CPU idle latency <= {self.cpu_latency_us} us"
                         + (" (idle polls)" if self.cpu_latency_us == 0 else ""))
        parts.append("GC frozen" if self.gc_frozen else "GC as usual")
        if self.gc_off:
            parts.append("no collections during the run")
        return ", ".join(parts)

    def as_dict(self) -> dict:
        return {"scheduler": self.scheduler, "priority": self.priority, "cpus": list(self.cpus),
                "memory_locked": self.memory_locked, "cpu_latency_us": self.cpu_latency_us,
                "gc_frozen": self.gc_frozen, "gc_off": self.gc_off, "polling": self.polling,
                "warnings": list(self.warnings)}


def parse_cpus(text: str) -> tuple[int, ...]:
    """'1' / '0,2' / '2-3' -> CPU numbers; a ValueError names what is wrong."""
    cpus: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                cpus.extend(range(lo, hi + 1))
            else:
                cpus.append(int(part))
        except ValueError:
            raise ValueError(f"expected CPU numbers like 1, 0,2 or 2-3, got {text!r}") from None
    if any(c < 0 for c in cpus):
        raise ValueError(f"CPU numbers must be >= 0, got {text!r}")
    return tuple(dict.fromkeys(cpus))


def _rt_throttle() -> tuple[int, int] | None:
    """(runtime, period) in us of the kernel's real-time throttling, None when it is off."""
    try:
        runtime = int(Path("/proc/sys/kernel/sched_rt_runtime_us").read_text())
        period = int(Path("/proc/sys/kernel/sched_rt_period_us").read_text())
    except (OSError, ValueError):
        return None
    return None if runtime < 0 or runtime >= period else (runtime, period)


def _mlockall() -> str | None:
    """Lock current and future pages; None on success, else why not."""
    libc_name = ctypes.util.find_library("c")
    if libc_name is None:
        return "no C library found"
    libc = ctypes.CDLL(libc_name, use_errno=True)
    if not hasattr(libc, "mlockall"):
        return "mlockall is not available here"
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        return os.strerror(ctypes.get_errno())
    return None


def _hold_cpu_latency(us: int) -> tuple[int | None, str | None]:
    """Open the PM QoS device and request `us`; (the descriptor to keep open, None) or (None, why
    not). The request lasts until the descriptor is closed."""
    try:
        fd = os.open(CPU_LATENCY_DEVICE, os.O_WRONLY)
    except OSError as exc:
        return None, exc.strerror or str(exc)
    try:
        os.write(fd, struct.pack("i", us))
    except OSError as exc:
        os.close(fd)
        return None, exc.strerror or str(exc)
    return fd, None


def _munlockall() -> None:
    libc_name = ctypes.util.find_library("c")
    if libc_name is not None:
        with contextlib.suppress(AttributeError, OSError):
            ctypes.CDLL(libc_name).munlockall()


@contextlib.contextmanager
def policy(opts: RealtimeOptions):
    """Apply `opts` to this process for the `with` block; yields an `Applied`, restores on exit.

    Enter it before registering the run's tasks: the GC's collect-then-freeze takes a while, and
    a task registered before it would start late.
    """
    applied = Applied(polling=opts.poll)
    restore: list = []
    try:
        if opts.cpus:
            if not hasattr(os, "sched_setaffinity"):
                applied.warnings.append("CPU affinity is not supported on this system; running on any CPU")
            else:
                allowed = os.sched_getaffinity(0)
                missing = [c for c in opts.cpus if c not in allowed]
                if missing:
                    applied.warnings.append(f"CPU {','.join(map(str, missing))} not available "
                                            f"(allowed: {','.join(map(str, sorted(allowed)))}); affinity unchanged")
                else:
                    os.sched_setaffinity(0, set(opts.cpus))
                    restore.append(lambda: os.sched_setaffinity(0, allowed))
                    applied.cpus = tuple(opts.cpus)
        if opts.priority:
            if not hasattr(os, "sched_setscheduler"):
                applied.warnings.append("SCHED_FIFO is not supported on this system; normal scheduler")
            else:
                old_policy = os.sched_getscheduler(0)
                old_param = os.sched_getparam(0)
                try:
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(opts.priority))
                except PermissionError:
                    applied.warnings.append(f"SCHED_FIFO {opts.priority} not permitted (needs root or an "
                                            "rtprio limit, see `ulimit -r`); normal scheduler")
                else:
                    restore.append(lambda: os.sched_setscheduler(0, old_policy, old_param))
                    applied.scheduler, applied.priority = "SCHED_FIFO", opts.priority
                    throttle = _rt_throttle()
                    if opts.poll and throttle:
                        runtime, period = throttle
                        applied.warnings.append(
                            f"SCHED_FIFO and polling: the kernel runs real-time tasks {runtime} us of every "
                            f"{period} us (sched_rt_runtime_us), so a loop that never sleeps stalls "
                            f"{(period - runtime) / 1000:g} ms of every {period / 1e6:g} s; poll under the "
                            "normal scheduler instead")
        if opts.lock_memory:
            why = _mlockall()
            if why is None:
                restore.append(_munlockall)
                applied.memory_locked = True
            else:
                applied.warnings.append(f"could not lock memory ({why}); pages may be swapped out")
        if opts.cpu_latency_us is not None:
            fd, why = _hold_cpu_latency(opts.cpu_latency_us)
            if fd is not None:
                restore.append(lambda: os.close(fd))
                applied.cpu_latency_us = opts.cpu_latency_us
            else:
                applied.warnings.append(f"could not hold the CPU idle latency at {opts.cpu_latency_us} us "
                                        f"({CPU_LATENCY_DEVICE}: {why}); idle CPUs may sleep deeply")
        if opts.freeze_gc:
            gc.collect()
            gc.freeze()
            restore.append(gc.unfreeze)
            applied.gc_frozen = True
        if not opts.collect and gc.isenabled():
            gc.disable()
            restore.append(gc.enable)
            applied.gc_off = True
        yield applied
    finally:
        for undo in reversed(restore):
            with contextlib.suppress(OSError):
                undo()
