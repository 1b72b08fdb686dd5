"""The SocketCAN process rig: the nodes as `holocart` processes on vcan0, read back from `candump -L`.

`VcanRig` starts `candump -L` and the `holocart drivers` / `holocart controller` processes with the
UML overrides below, runs host tools (`rig.cli("twist", ...)`), stops processes by signal and
fails the test when one of them dies unasked; `Capture` reads the candump output incrementally
and decodes it with the DBC, with the kernel timestamps. No fixed sleeps: every wait polls the
capture against a deadline (generous: everything is slow inside UML). The fixture `vcan_rig`
(tests/conftest.py) closes whatever is still running on teardown.

It is a module of its own, not part of tests/rigs.py: its robot is the reference robot with the
UML overrides (100 Hz loops, longer supervision timeouts), not rigs.CFG, and it drives processes
through a real kernel interface, where the in-process rigs drive nodes under a simulated clock.

UML: syscalls are slow (~270 us per python-can frame) and one CPU is shared by all processes,
so the nodes run at 100 Hz (see OVERRIDES) with plain sleeps (``--spin-us 0``), and the
supervision timeouts that a scheduling hiccup of a starting process could trip are raised
(feedback timeout 0.2 s, driver watchdog 0.3 s); the feedback-timeout test checks the FAULT
against the configured value.
"""

from __future__ import annotations

import bisect
import math
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from vcan_tools import CANDUMP_LINE, can_utils

from holocart.bus.codec import protocol
from holocart.firmware.config import load_robot

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "mecanum4.yaml"

#: config overrides for UML: 100 Hz loops, a plant step to match, robust supervision timeouts
OVERRIDES = {
    "controller.loop_rate_hz": 100,
    "drivers.loop_rate_hz": 100,
    "drivers.feedback_rate_hz": 100,
    "controller.odometry_rate_hz": 50,
    "controller.state_rate_hz": 50,
    "plant.step_s": 0.005,
    "controller.feedback_timeout_s": 0.2,
    "drivers.watchdog_timeout_s": 0.3,
    # a coarser encoder: a driver's 16-bit counter then bridges the 50-200 ms stalls a loaded UML
    # makes (drivers.py loop overrun: at 4096 counts per motor turn only 54 ms can be unwrapped)
    "motor.encoder_cpr": 512,
}
SETS = [f"{k}={v}" for k, v in OVERRIDES.items()]
#: both nodes pause over host stalls longer than 2 loop periods (`--max-gap-ms`; the drivers'
#: default): a loaded host stalls all of UML at once, and a world that runs its physics through
#: the stall on stale currents (or a controller that sees its feedback stop) is the host's doing
NODE_ARGS = [a for s in SETS for a in ("--set", s)] + ["--spin-us", "0", "--max-gap-ms", "20"]

DEADLINE_S = 30.0           # any single wait (node start-up inside UML takes a few seconds)
POLL_S = 0.05               # capture polling interval

P = protocol()
CFG = load_robot(CONFIG, SETS)
NODE_IDS = [w.node_id for w in CFG.wheels]
FEEDBACK = [P.node("DriverFeedback", i).name for i in NODE_IDS]
#: the packed setpoint frames the controller of this robot sends, and the wheel slots in each
SETPOINT_FRAMES = {
    c.name: sorted(int(s.rpartition("_")[2]) for s in c.signal_names if s.startswith("speed_"))
    for c in P.kind("WheelSetpoints")
    if any(int(s.rpartition("_")[2]) < len(CFG.wheels) for s in c.signal_names if s.startswith("speed_"))
}
ST = P["ControllerState"]
ST_STATE = {name: v for v, name in P.choices("ControllerState", "state").items()}
FAULT_BIT = P.flags(ST.name, "fault")
FB_STATE = {name: v for v, name in P.choices(FEEDBACK[0], "state").items()}
DRV_ERR = P.flags(FEEDBACK[0], "error")

LOOP_S = 1.0 / CFG.controller.loop_rate_hz
STATE_S = 1.0 / CFG.controller.state_rate_hz
FB_TIMEOUT_S = CFG.controller.feedback_timeout_s
#: how many controller ticks (counted on the wire, see controller_ticks) may pass from the tick
#: that detects a fault to the ControllerState frame that shows it: one state period in ticks,
#: plus one for the order of the frames within a tick
REPORT_TICKS = round(STATE_S / LOOP_S) + 1
#: DriverCommand.node value addressing every driver, from the DBC comment
ALL_NODES = P.names("DriverCommand", "node")["ALL"]


def holocart_cmd() -> list[str]:
    """The `holocart` console script next to this interpreter (or on PATH), else `python -m` its module."""
    here = Path(sys.executable).with_name("holocart")
    if here.exists():
        return [str(here)]
    found = shutil.which("holocart")
    return [found] if found else [sys.executable, "-m", "holocart.sim.cli.main"]


# --- the capture -----------------------------------------------------------------------------------

class Capture:
    """`candump -L` output (a file, read incrementally): frames as (kernel timestamp, id, data)."""

    def __init__(self, path: Path, alive: Callable[[], None]):
        self.path = path
        self.alive = alive          # raises (pytest.fail) if a process of the rig died
        self.count = 0
        self.by_id: dict[int, tuple[list[float], list[bytes]]] = {}   # id -> (timestamps, data)
        self.bad_lines: list[str] = []
        self._f = None
        self._buf = b""

    def update(self) -> None:
        if self._f is None:
            if not self.path.exists():
                return
            self._f = open(self.path, "rb")
        chunk = self._f.read()
        if not chunk:
            return
        lines = (self._buf + chunk).split(b"\n")
        self._buf = lines.pop()
        for raw in lines:
            line = raw.decode(errors="replace")
            m = CANDUMP_LINE.match(line)
            if m is None:
                if line.strip():
                    self.bad_lines.append(line)
                continue
            ts, data = self.by_id.setdefault(int(m.group(3), 16), ([], []))
            ts.append(float(m.group(1)))
            data.append(bytes.fromhex(m.group(4)))
            self.count += 1

    def close(self) -> None:
        if self._f is not None:
            self.update()
            self._f.close()
            self._f = None

    def decoded(self, name: str, after: float = -1.0, before: float = math.inf) -> list[tuple[float, dict]]:
        """(timestamp, {signal: value}) of every `name` frame with after < timestamp < before."""
        c = P[name]
        ts, data = self.by_id.get(c.frame_id, ((), ()))
        out = []
        for i in range(bisect.bisect_right(ts, after), bisect.bisect_left(ts, before)):
            assert len(data[i]) == c.length, f"{name} frame with {len(data[i])} bytes at {ts[i]}"
            out.append((ts[i], c.decode(data[i])))
        return out

    def wait_for(self, what: str, pred: Callable[[], object], timeout: float = DEADLINE_S):
        """Poll the capture until pred() is truthy; return its value; fail after timeout."""
        deadline = time.monotonic() + timeout
        while True:
            self.update()
            got = pred()
            if got:
                return got
            self.alive()
            if time.monotonic() > deadline:
                pytest.fail(f"timed out after {timeout} s waiting for {what} "
                            f"({self.count} frames captured)", pytrace=False)
            time.sleep(POLL_S)


def first_state(cap: Capture, after: float, pred: Callable[[dict], bool]):
    """First ControllerState frame after `after` that satisfies pred, or None."""
    return next(((t, v) for t, v in cap.decoded(ST.name, after=after) if pred(v)), None)


def last_frame_time(cap: Capture, name: str) -> float | None:
    got = cap.decoded(name)
    return got[-1][0] if got else None


# --- the rig: candump, drivers, controller, host tools ----------------------------------------------

class VcanRig:
    """candump, the node processes and the host tools on one SocketCAN channel, in `tmp` (logs,
    capture); `close()` ends whatever still runs."""

    def __init__(self, channel: str, tmp: Path):
        self.channel = channel
        self.bus = f"socketcan:{channel}"
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self.stopped: set[str] = set()   # processes the test ended on purpose
        self.cap = Capture(tmp / "capture.log", self.check_alive)

    def spawn(self, name: str, argv: list[str], stdout: Path | None = None) -> subprocess.Popen:
        log = self.tmp / f"{name}.log"
        self.logs[name] = log
        with open(stdout or log, "wb") as out, open(log, "ab") as err:
            p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out,
                                 stderr=subprocess.STDOUT if stdout is None else err, cwd=ROOT)
        self.procs[name] = p
        return p

    def output(self, name: str) -> str:
        try:
            return self.logs[name].read_text(errors="replace")
        except (KeyError, OSError):
            return ""

    def check_alive(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is not None and name not in self.stopped:
                pytest.fail(f"{name} exited with {p.returncode}:\n{self.output(name)[-3000:]}", pytrace=False)

    def start(self, drivers: bool = True, controller_sets: tuple[str, ...] = ()) -> None:
        """candump, then the nodes; returns once the capture shows each node's periodic frames.
        controller_sets: more `--set` overrides for the controller alone."""
        self.spawn("candump", [can_utils("candump"), "-L", self.channel], stdout=self.cap.path)
        if drivers:
            self.spawn("drivers", holocart_cmd() + ["drivers", str(CONFIG), "--bus", self.bus] + NODE_ARGS)
        extra = [a for s in controller_sets for a in ("--set", s)]
        self.spawn("controller", holocart_cmd() + ["controller", str(CONFIG), "--bus", self.bus] + NODE_ARGS + extra)
        need = [ST.name, *SETPOINT_FRAMES] + (FEEDBACK if drivers else [])
        ids = {P[n].frame_id for n in need}
        self.cap.wait_for(f"the nodes' frames {need}", lambda: ids <= self.cap.by_id.keys())

    def cli(self, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
        r = subprocess.run(holocart_cmd() + list(args), stdin=subprocess.DEVNULL, capture_output=True,
                           text=True, timeout=timeout, cwd=ROOT)
        assert r.returncode == 0, f"holocart {' '.join(args)} -> {r.returncode}:\n{r.stdout}\n{r.stderr}"
        assert "Traceback" not in r.stderr, r.stderr
        return r

    def stop(self, name: str, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int:
        """Signal one process and wait for it; returns its exit code."""
        p = self.procs[name]
        self.stopped.add(name)
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
                pytest.fail(f"{name} did not stop within {timeout} s of signal {sig}", pytrace=False)
        return p.returncode

    def stop_capture(self) -> None:
        if "candump" in self.procs:
            rc = self.stop("candump", signal.SIGINT)  # candump flushes its output on SIGINT
            assert rc == 0, f"candump exited with {rc}: {self.output('candump')}"
        self.cap.close()
        assert not self.cap.bad_lines, f"unparsed candump lines: {self.cap.bad_lines[:5]}"

    def close(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is None:
                p.send_signal(signal.SIGINT if name == "candump" else signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.cap.close()


def controller_ticks(cap: Capture, t0: float, t1: float) -> int:
    """Controller ticks in (t0, t1), counted on the wire: every tick sends one frame of each
    setpoint group. A late or stalled controller skips slots and sends fewer, so a bound on this
    count is a bound on the controller's own ticks, not on this machine's speed."""
    return len(cap.decoded(next(iter(SETPOINT_FRAMES)), t0, t1))
